//! The `ipose` command line: parses arguments and dispatches to the library.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "ipose", version, about = "iPose: 6D pose estimation of partly occluded objects, on CPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render { object, rotation, translation, seed, out } => {
            ipose::commands::render::run(&ipose::commands::render::RenderArgs {
                object,
                rotation,
                translation,
                seed,
                distance: (500.0, 900.0),
                out,
            })
            .map(|v| println!("{}", serde_json::to_string_pretty(&v).unwrap()))
        }
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
