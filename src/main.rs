//! The `ipose` command line: parses arguments and dispatches to the library.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "ipose",
    version,
    about = "iPose: 6D pose estimation of partly occluded objects, on CPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole pipeline with no files: synthesise data, train, evaluate and ablate.
    Demo {
        /// BOP models folder (e.g. ../shared/lmo/models); default: the built-in objects.
        #[arg(long)]
        models: Option<PathBuf>,
        /// Background photos; default: procedural textures.
        #[arg(long)]
        backgrounds: Option<PathBuf>,
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Training steps per coordinate network.
        #[arg(long, default_value_t = 400)]
        steps: u64,
        /// Training steps of the segmentation network.
        #[arg(long, default_value_t = 1200)]
        seg_steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Render a mesh (built-in name or PLY/OBJ path) under a pose to colour/depth/mask/XYZ PNGs.
    Render {
        /// Built-in object (pebble, block, bottle, horn) or a mesh file.
        #[arg(long, default_value = "pebble")]
        object: String,
        /// Row-major rotation, 9 comma-separated values.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        rotation: Option<Vec<f64>>,
        /// Translation in mm, 3 comma-separated values.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        translation: Option<Vec<f64>>,
        /// Seed of the random pose used when no pose is given.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder.
        #[arg(long, default_value = "out/render")]
        out: PathBuf,
    },
    /// Generate a synthetic BOP dataset of cluttered tabletop scenes.
    Synth {
        /// Dataset root to write (models/, camera.json, SPLIT/).
        #[arg(long)]
        out: PathBuf,
        /// Split folder name.
        #[arg(long, default_value = "train")]
        split: String,
        /// BOP models folder (obj_XXXXXX.ply + models_info.json); default: built-in objects.
        #[arg(long)]
        models: Option<PathBuf>,
        /// Folder of background photos; default: procedural textures.
        #[arg(long)]
        backgrounds: Option<PathBuf>,
        /// Config (TOML); default: the built-in defaults (configs/synth.toml shows them).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        scenes: Option<usize>,
        /// Images per scene.
        #[arg(long)]
        images: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Train the object-coordinate network of one object (stage 2).
    Train(ipose::commands::train::TrainArgs),
    /// Train the instance segmentation network (stage 1).
    TrainSeg {
        /// Objects (names or ids, comma-separated); default: all models of the dataset.
        #[arg(long, value_delimiter = ',')]
        objects: Vec<String>,
        #[arg(long)]
        dataset: Option<PathBuf>,
        #[arg(long)]
        models: Option<PathBuf>,
        #[arg(long, default_value = "train")]
        split: String,
        /// Config (TOML); default: the built-in defaults (configs/segnet.toml shows them).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        resume: bool,
        #[arg(long, default_value = "checkpoints")]
        checkpoints: PathBuf,
    },
    /// Segment one image: a mask PNG per instance, an overlay PNG, instances as JSON.
    Segment {
        #[arg(long)]
        image: PathBuf,
        #[arg(long, default_value = "checkpoints")]
        checkpoints: PathBuf,
        #[arg(long, default_value = "out/segment")]
        out: PathBuf,
    },
    /// Evaluate one pipeline variant on a BOP split (results CSV, metrics, overlays, plot).
    Eval(ipose::commands::eval::EvalArgs),
    /// Run the ablation grid (segmentation × coordinates × pose stages) and print the table.
    Ablate(ipose::commands::ablate::AblateArgs),
    /// On-object occlusion histogram (20³ voxels) of one object, with and without augmentation.
    OcclusionMap {
        /// BOP dataset root.
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long, default_value = "train")]
        split: String,
        /// Object name or id.
        #[arg(long)]
        object: String,
        #[arg(long, default_value = "out/occlusion")]
        out: PathBuf,
        /// Skip the augmented histogram.
        #[arg(long)]
        no_augment: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo {
            models,
            backgrounds,
            out,
            steps,
            seg_steps,
            seed,
        } => ipose::commands::demo::run(&ipose::commands::demo::DemoArgs {
            models,
            backgrounds,
            out,
            steps,
            seg_steps,
            seed,
            ..Default::default()
        })
        .map(|t| println!("{t}")),
        Command::Render {
            object,
            rotation,
            translation,
            seed,
            out,
        } => ipose::commands::render::run(&ipose::commands::render::RenderArgs {
            object,
            rotation,
            translation,
            seed,
            distance: (500.0, 900.0),
            out,
        })
        .map(print_json),
        Command::Synth {
            out,
            split,
            models,
            backgrounds,
            config,
            scenes,
            images,
            seed,
        } => ipose::commands::synth::run(&ipose::commands::synth::SynthArgs {
            out,
            split,
            models,
            backgrounds,
            config,
            scenes,
            images,
            seed,
            quiet: false,
        })
        .map(print_json),
        Command::Train(args) => ipose::commands::train::run(&args).and_then(|r| {
            print_json(serde_json::to_value(r)?);
            Ok(())
        }),
        Command::TrainSeg {
            objects,
            dataset,
            models,
            split,
            config,
            steps,
            seed,
            resume,
            checkpoints,
        } => ipose::commands::seg::train(&ipose::commands::seg::TrainSegArgs {
            objects,
            dataset,
            models,
            split,
            config,
            steps,
            seed,
            resume,
            checkpoints,
            quiet: false,
        })
        .map(print_json),
        Command::Segment {
            image,
            checkpoints,
            out,
        } => ipose::commands::seg::segment(&image, &checkpoints, &out).map(print_json),
        Command::Eval(args) => ipose::commands::eval::run(&args).map(print_json),
        Command::Ablate(args) => {
            ipose::commands::ablate::run(&args).map(|t| println!("{}", t.markdown()))
        }
        Command::OcclusionMap {
            dataset,
            split,
            object,
            out,
            no_augment,
            seed,
        } => {
            ipose::commands::occlusion_map::run(&ipose::commands::occlusion_map::OcclusionMapArgs {
                dataset,
                split,
                object,
                out,
                augment: !no_augment,
                seed,
                quiet: false,
            })
            .map(print_json)
        }
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn print_json(v: serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
}
