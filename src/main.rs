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
        /// Config (TOML); default configs/synth.toml when present.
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
    Train {
        /// Object name or id.
        #[arg(long)]
        object: String,
        /// rgb or rgbd.
        #[arg(long, default_value = "rgb")]
        modality: String,
        /// Config (TOML); default configs/coordnet.toml when present.
        #[arg(long)]
        config: Option<PathBuf>,
        /// BOP dataset root; default: synthesise one from the built-in objects (or --models).
        #[arg(long)]
        dataset: Option<PathBuf>,
        #[arg(long, default_value = "train")]
        split: String,
        /// BOP models folder used to synthesise data when no --dataset is given.
        #[arg(long)]
        models: Option<PathBuf>,
        /// Total steps (overrides the config).
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Continue from the checkpoint in --checkpoints.
        #[arg(long)]
        resume: bool,
        /// Turn off the object-centric occlusion augmentation.
        #[arg(long)]
        no_augment: bool,
        #[arg(long, default_value = "checkpoints")]
        checkpoints: PathBuf,
    },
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
        /// Config (TOML); default configs/segnet.toml when present.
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
    Eval {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long, default_value = "test")]
        split: String,
        /// rgb or rgbd.
        #[arg(long, default_value = "rgbd")]
        modality: String,
        /// Segmentation source: gt, box or net.
        #[arg(long, default_value = "gt")]
        seg: String,
        /// Coordinate source: gt or net.
        #[arg(long, default_value = "gt")]
        coords: String,
        /// RGB-D stages: ransac, icp or refine.
        #[arg(long, default_value = "refine")]
        stages: String,
        #[arg(long, default_value = "checkpoints")]
        checkpoints: PathBuf,
        #[arg(long, default_value = "out/eval")]
        out: PathBuf,
        /// Images to draw pose overlays for.
        #[arg(long, default_value_t = 8)]
        overlays: usize,
        #[arg(long)]
        max_images: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Run the ablation grid (segmentation × coordinates × pose stages) and print the table.
    Ablate {
        #[arg(long)]
        dataset: PathBuf,
        /// Config (TOML); default configs/ablate.toml when present.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value = "checkpoints")]
        checkpoints: PathBuf,
        #[arg(long, default_value = "out/ablate")]
        out: PathBuf,
        #[arg(long)]
        max_images: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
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
        Command::Train {
            object,
            modality,
            config,
            dataset,
            split,
            models,
            steps,
            seed,
            resume,
            no_augment,
            checkpoints,
        } => match ipose::nets::coordnet::Modality::parse(&modality) {
            None => Err(anyhow::anyhow!(
                "--modality must be rgb or rgbd, got '{modality}'"
            )),
            Some(modality) => ipose::commands::train::run(&ipose::commands::train::TrainArgs {
                object,
                modality,
                config,
                dataset,
                split,
                models,
                steps,
                seed,
                resume,
                no_augment,
                checkpoints,
                ..Default::default()
            })
            .map(print_json),
        },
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
        Command::Eval {
            dataset,
            split,
            modality,
            seg,
            coords,
            stages,
            checkpoints,
            out,
            overlays,
            max_images,
            seed,
        } => (|| {
            let modality = ipose::nets::coordnet::Modality::parse(&modality).ok_or_else(|| {
                anyhow::anyhow!("--modality must be rgb or rgbd, got '{modality}'")
            })?;
            let seg = ipose::pipeline::SegSource::parse(&seg)
                .ok_or_else(|| anyhow::anyhow!("--seg must be gt, box or net, got '{seg}'"))?;
            let coords = ipose::pipeline::CoordSource::parse(&coords)
                .ok_or_else(|| anyhow::anyhow!("--coords must be gt or net, got '{coords}'"))?;
            let stages = match stages.as_str() {
                "ransac" => ipose::pipeline::Stages::Ransac,
                "icp" => ipose::pipeline::Stages::Icp,
                "refine" => ipose::pipeline::Stages::Refine,
                other => anyhow::bail!("--stages must be ransac, icp or refine, got '{other}'"),
            };
            ipose::commands::eval::run(&ipose::commands::eval::EvalArgs {
                dataset,
                split,
                modality,
                seg,
                coords,
                stages,
                checkpoints,
                out,
                overlays,
                max_images,
                seed,
                quiet: false,
            })
        })()
        .map(print_json),
        Command::Ablate {
            dataset,
            config,
            checkpoints,
            out,
            max_images,
            seed,
        } => ipose::commands::ablate::run(&ipose::commands::ablate::AblateArgs {
            dataset,
            config,
            checkpoints,
            out,
            max_images,
            seed,
            quiet: false,
        })
        .map(|t| println!("{}", t.markdown())),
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
