//! `ofvl solve-pose FILE`: camera poses from a correspondence file, one JSON line per set.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ofvl_model::pose::correspondences::{read_file, solve_set};

#[derive(Debug, clap::Args)]
pub struct SolvePoseArgs {
    /// Correspondence file (JSON; format in docs/pose-solver.md).
    pub file: PathBuf,
    /// Overrides the RANSAC seed of every set.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Samples uniformly even where the file gives uncertainties.
    #[arg(long)]
    pub ignore_uncertainties: bool,
}

pub fn run(args: &SolvePoseArgs) -> anyhow::Result<()> {
    let mut sets =
        read_file(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    for set in &mut sets {
        let options = set.options.get_or_insert_with(Default::default);
        if let Some(seed) = args.seed {
            options.seed = seed;
        }
        if args.ignore_uncertainties {
            options.use_uncertainties = false;
        }
    }
    let mut out = std::io::stdout().lock();
    for (index, set) in sets.iter().enumerate() {
        let line = serde_json::to_string(&solve_set(index, set))?;
        match writeln!(out, "{line}").and_then(|()| out.flush()) {
            // A reader that stops early (`| head`) is not an error.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
            result => result?,
        }
    }
    Ok(())
}
