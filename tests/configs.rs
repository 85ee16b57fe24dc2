//! The shipped configs are the defaults: each file under `configs/` parses to its type's
//! `Default`, so the two cannot drift.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

fn same_as_default<T: DeserializeOwned + Serialize + Default>(file: &str) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let parsed: T = toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let a = serde_json::to_value(&parsed).unwrap();
    let b = serde_json::to_value(T::default()).unwrap();
    assert_eq!(a, b, "{} differs from the defaults", path.display());
}

#[test]
fn shipped_configs_equal_the_defaults() {
    same_as_default::<ipose::nets::train_coord::CoordConfig>("coordnet.toml");
    same_as_default::<ipose::data::synth::SynthConfig>("synth.toml");
    same_as_default::<ipose::nets::train_seg::SegConfig>("segnet.toml");
    same_as_default::<ipose::commands::ablate::AblateConfig>("ablate.toml");
}
