//! What the CLI runs: each subcommand is a function taking its own argument struct.

pub mod ablate;
pub mod cls;
pub mod demo;
pub mod eval;
pub mod occlusion_map;
pub mod predict;
pub mod progress;
pub mod render;
pub mod seg;
pub mod synth;
pub mod train;
pub mod train_set;

use std::path::Path;

/// Opens a BOP dataset split and prints, once per file, what its reader repaired (rotations
/// stored with few digits, re-orthonormalised), unless `quiet`.
pub fn open_dataset(
    root: &Path,
    split: &str,
    quiet: bool,
) -> Result<crate::data::bop::BopDataset, crate::data::bop::BopError> {
    let ds = crate::data::bop::BopDataset::open(root, split)?;
    if !quiet {
        for n in ds.notes() {
            eprintln!("note: {n}");
        }
    }
    Ok(ds)
}
