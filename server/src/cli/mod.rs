//! Argument parsing for every `ofvl` subcommand.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::Device;
use clap::{Parser, Subcommand};
use ofvl_model::dataset::Dataset;
use ofvl_model::model_dir::ModelDir;
use ofvl_model::net::MultiSceneNet;
use ofvl_model::scene_map::{AlignmentOptions, MapOptions, SceneMap};

mod add_map;
mod add_scene;
mod backends;
mod eval;
mod learning_curve;
mod localize;
mod serve;
mod solve_pose;
mod synth;
mod train_base;
mod worker;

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
    /// Run fine-tune jobs from the shared catalogue (no HTTP).
    Worker(worker::WorkerArgs),
    /// Render synthetic indoor RGB-D scenes in the 7-Scenes layout.
    Synth(synth::SynthArgs),
    /// Solve camera poses from 2D-3D correspondences in a JSON file; prints JSON.
    SolvePose(solve_pose::SolvePoseArgs),
    /// Train a base model jointly on several scenes.
    TrainBase(train_base::TrainBaseArgs),
    /// Learn a new scene against a frozen base model.
    AddScene(add_scene::AddSceneArgs),
    /// Sample a scene's photometric map from its training frames into its blob.
    AddMap(add_map::AddMapArgs),
    /// Evaluate a scene's test split: median errors and 5cm/5deg.
    Eval(eval::EvalArgs),
    /// Localize image files in a scene of a model folder; prints JSON.
    Localize(localize::LocalizeArgs),
    /// Render a base model's learning curve (CSV) as a Markdown table and an SVG plot.
    LearningCurve(learning_curve::LearningCurveArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Serve(args) => serve::run(&args),
            Command::Worker(args) => worker::run(&args),
            Command::Synth(args) => synth::run(&args),
            Command::SolvePose(args) => solve_pose::run(&args),
            Command::TrainBase(args) => train_base::run(&args),
            Command::AddScene(args) => add_scene::run(&args),
            Command::AddMap(args) => add_map::run(&args),
            Command::Eval(args) => eval::run(&args),
            Command::Localize(args) => localize::run(&args),
            Command::LearningCurve(args) => learning_curve::run(&args),
        }
    }
}

/// The model folder at `base` and the network it holds, on the CPU; without scene
/// `left_out`, when given, to learn that scene again.
fn load_model(base: &Path, left_out: Option<&str>) -> anyhow::Result<(ModelDir, MultiSceneNet)> {
    let dir = ModelDir::new(base);
    let loaded = match left_out {
        Some(name) => dir.load_without(&Device::Cpu, name),
        None => dir.load(&Device::Cpu),
    };
    let (net, _) = loaded.with_context(|| format!("loading model {}", base.display()))?;
    Ok((dir, net))
}

/// The default map options, with the calibration of the far threshold or without it.
fn map_options(calibrate: bool) -> MapOptions {
    let defaults = MapOptions::default();
    let calibration_frames = if calibrate { defaults.calibration_frames } else { 0 };
    MapOptions { calibration_frames, ..defaults }
}

/// What a sampled map holds, for the commands that make one: its points and features and
/// the far threshold its calibration gives the service's verdict.
fn map_summary(map: &SceneMap) -> String {
    let far = AlignmentOptions::default().for_map(map).min_correlation_far;
    let held = format!("map of {} points and {} features", map.len(), map.features.len());
    match map.wrong_pose_correlation {
        Some(wrong) if wrong > -1.0 => {
            format!("{held}, wrong poses up to {wrong:.2}: far threshold {far:.2}")
        }
        Some(_) => format!("{held}, no wrong pose: far threshold {far:.2}"),
        None => format!("{held}, not calibrated: far threshold {far:.2}"),
    }
}

/// The scene name a command was given, else the scene folder's own name.
fn scene_name(name: Option<&str>, folder: &Path) -> anyhow::Result<String> {
    match name {
        Some(name) => Ok(name.to_owned()),
        None => folder_name(folder),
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

/// Reads a TOML file of `flag-name = value` pairs into `OFVL_FLAG_NAME` variables that are
/// not set yet, so flags and the environment keep precedence over the file.
pub fn apply_config_file(path: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let table: toml::Table =
        text.parse().with_context(|| format!("{}: not a TOML table", path.display()))?;
    for (key, value) in table {
        let name = format!("OFVL_{}", key.replace('-', "_").to_ascii_uppercase());
        let value = match value {
            toml::Value::String(s) => s,
            toml::Value::Array(items) => items
                .iter()
                .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_owned))
                .collect::<Vec<_>>()
                .join(","),
            other => other.to_string(),
        };
        if std::env::var_os(&name).is_none() {
            // SAFETY: called from `main` before any other thread exists.
            unsafe { std::env::set_var(&name, value) };
        }
    }
    Ok(())
}
