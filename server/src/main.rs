//! `ofvl`: the command line of the visual localization service.
//!
//! Every subcommand lives in its own module under `cli/`; this file only parses arguments
//! and dispatches. Library crates (`ofvl-model`, `ofvl-registry`) do the work.
//!
//! Configuration: flags, then `OFVL_*` environment variables, then a TOML file named by
//! `OFVL_CONFIG` whose keys are the long flag names (`database-url = "postgres://..."`).

use clap::Parser;

mod cli;

// candle faults pages on every large temporary with glibc malloc; mimalloc makes training
// steps 1.2-1.9x faster on this machine's kind (FACTS.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    // SAFETY: first statement of main, no other thread exists yet.
    unsafe { ofvl_model::net::threads::single_threaded_elementwise() };
    if let Ok(path) = std::env::var("OFVL_CONFIG") {
        cli::apply_config_file(std::path::Path::new(&path))?;
    }
    cli::Cli::parse().run()
}
