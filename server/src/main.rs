//! The `ofvl` binary. (Minimal: only `synth` so far; the other subcommands join here.)

use clap::{Parser, Subcommand};

mod cli {
    pub mod synth;
}

#[derive(Debug, Parser)]
#[command(name = "ofvl", version, about = "Multi-scene visual localization (OFVL-MS)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render synthetic RGB-D scenes in the 7-Scenes layout.
    Synth(cli::synth::SynthArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Synth(args) => cli::synth::run(&args),
    }
}
