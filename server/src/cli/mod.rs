//! Argument parsing for every `ofvl` subcommand.

use clap::{Parser, Subcommand};

mod serve;
mod synth;

/// Visual localization across many scenes with one shared network (OFVL-MS).
#[derive(Parser)]
#[command(name = "ofvl", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP localization service.
    Serve(serve::ServeArgs),
    /// Render synthetic indoor RGB-D scenes in the 7-Scenes layout.
    Synth(synth::SynthArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Serve(args) => serve::run(&args),
            Command::Synth(args) => synth::run(&args),
        }
    }
}
