//! Argument parsing for every `ofvl` subcommand.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use ofvl_model::dataset::Dataset;

mod add_scene;
mod eval;
mod serve;
mod solve_pose;
mod synth;
mod train_base;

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
    /// Solve camera poses from 2D-3D correspondences in a JSON file; prints JSON.
    SolvePose(solve_pose::SolvePoseArgs),
    /// Train a base model jointly on several scenes.
    TrainBase(train_base::TrainBaseArgs),
    /// Learn a new scene against a frozen base model.
    AddScene(add_scene::AddSceneArgs),
    /// Evaluate a scene's test split: median errors and 5cm/5deg.
    Eval(eval::EvalArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Serve(args) => serve::run(&args),
            Command::Synth(args) => synth::run(&args),
            Command::SolvePose(args) => solve_pose::run(&args),
            Command::TrainBase(args) => train_base::run(&args),
            Command::AddScene(args) => add_scene::run(&args),
            Command::Eval(args) => eval::run(&args),
        }
    }
}

/// The folder's own name, used as a scene's default name.
fn folder_name(path: &Path) -> anyhow::Result<String> {
    let canonical = path.canonicalize().with_context(|| format!("{}", path.display()))?;
    canonical
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .with_context(|| format!("{} has no usable folder name", path.display()))
}

/// Expands the given folders into (name, folder) scenes: a folder in a layout the loaders
/// read is one scene; any other folder contributes each of its sub-folders that is one.
fn scene_folders(paths: &[PathBuf]) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut scenes = Vec::new();
    for path in paths {
        if Dataset::detect(path).is_ok() {
            scenes.push((folder_name(path)?, path.clone()));
            continue;
        }
        let mut children: Vec<PathBuf> = std::fs::read_dir(path)
            .with_context(|| format!("reading {}", path.display()))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|p| p.is_dir() && Dataset::detect(p).is_ok())
            .collect();
        if children.is_empty() {
            anyhow::bail!("{} is not a scene folder and holds none", path.display());
        }
        children.sort();
        for child in children {
            scenes.push((folder_name(&child)?, child));
        }
    }
    let mut names: Vec<&String> = scenes.iter().map(|(n, _)| n).collect();
    names.sort();
    if names.windows(2).any(|w| w[0] == w[1]) {
        anyhow::bail!("two scene folders share a name: {names:?}");
    }
    Ok(scenes)
}
