//! The `ipose` command line: parses arguments and dispatches to the library.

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
    Demo(ipose::commands::demo::DemoArgs),
    /// Render a mesh (built-in name or PLY/OBJ path) under a pose to colour/depth/mask/XYZ PNGs.
    Render(ipose::commands::render::RenderArgs),
    /// Generate a synthetic BOP dataset of cluttered tabletop scenes.
    Synth(ipose::commands::synth::SynthArgs),
    /// Train the object-coordinate network of one object (stage 2), or a whole model set.
    Train(ipose::commands::train::TrainArgs),
    /// Train the instance segmentation network (stage 1).
    TrainSeg(ipose::commands::seg::TrainSegArgs),
    /// Train the second look (stage 1, RGB): a crop classifier that decides each detection's
    /// class again from its pixels at full resolution.
    TrainCls(ipose::commands::cls::TrainClsArgs),
    /// Segment one image: a mask PNG per instance, an overlay PNG, instances as JSON.
    Segment(ipose::commands::seg::SegmentArgs),
    /// Poses for your own images (one, a folder, or a list of frames) with a trained model folder.
    Predict(ipose::commands::predict::PredictArgs),
    /// Evaluate one pipeline variant on a BOP split (results CSV, metrics, overlays, plot).
    Eval(ipose::commands::eval::EvalArgs),
    /// Run the ablation grid (segmentation × coordinates × pose stages) and print the table.
    Ablate(ipose::commands::ablate::AblateArgs),
    /// On-object occlusion histogram (20³ voxels) of one object, with and without augmentation.
    OcclusionMap(ipose::commands::occlusion_map::OcclusionMapArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => ipose::commands::demo::run(&args).map(|t| println!("{t}")),
        Command::Render(args) => ipose::commands::render::run(&args).map(print_json),
        Command::Synth(args) => ipose::commands::synth::run(&args).map(print_json),
        Command::Train(args) if !args.objects.is_empty() => ipose::commands::train_set::run(&args)
            .and_then(|m| {
                print_json(serde_json::to_value(m)?);
                Ok(())
            }),
        Command::Train(args) => ipose::commands::train::run_cli(&args).map(print_json),
        Command::TrainSeg(args) => ipose::commands::seg::train(&args).and_then(|r| {
            print_json(serde_json::to_value(r)?);
            Ok(())
        }),
        Command::TrainCls(args) => ipose::commands::cls::train(&args).and_then(|r| {
            print_json(serde_json::to_value(r)?);
            Ok(())
        }),
        Command::Segment(args) => ipose::commands::seg::segment(&args).map(print_json),
        Command::Predict(args) => ipose::commands::predict::run(&args)
            .map(|f| print_json(ipose::commands::predict::summary(&f, &args.out))),
        Command::Eval(args) => ipose::commands::eval::run(&args).and_then(|r| {
            print_json(serde_json::to_value(r)?);
            Ok(())
        }),
        Command::Ablate(args) => {
            ipose::commands::ablate::run(&args).map(|t| println!("{}", t.markdown()))
        }
        Command::OcclusionMap(args) => ipose::commands::occlusion_map::run(&args).map(print_json),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn print_json(v: serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
}
