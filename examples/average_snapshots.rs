//! A segmentation network averaged over any window of its run's weight snapshots
//! (`[train] average_from`, `nets::common::average`), written as a checkpoint set to evaluate
//! with `ipose eval --checkpoints OUT`: to see how the window's start changes a network after
//! the run, without training again. A window of one step gives that step's raw weights.
//!
//! ```text
//! cargo run --release --example average_snapshots -- CHECKPOINTS FROM_STEP TO_STEP OUT [--depth]
//! ```

use std::path::Path;

use anyhow::{bail, Result};
use ipose::nets::seg::train::write_averaged_set;

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 5 {
        bail!("usage: average_snapshots CHECKPOINTS FROM_STEP TO_STEP OUT [--depth]");
    }
    let depth = a.get(5).is_some_and(|f| f == "--depth");
    let info = write_averaged_set(
        Path::new(&a[1]),
        depth,
        a[2].parse()?,
        a[3].parse()?,
        Path::new(&a[4]),
    )?;
    println!(
        "{}: the mean of {} snapshots, steps {}..={}",
        a[4], info.snapshots, info.from_step, info.to_step
    );
    Ok(())
}
