//! The `ofvl` binary.

mod cli;

use clap::{Parser, Subcommand};

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(name = "ofvl", version, about = "Multi-scene visual localization")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Solve camera poses from 2D-3D correspondences (JSON lines on stdout, one per set).
    SolvePose(cli::solve_pose::SolvePoseArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::SolvePose(args) => cli::solve_pose::run(&args),
    }
}
