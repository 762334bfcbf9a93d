//! `ofvl add-scene`: learn a new scene against a frozen base model.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use ofvl_model::dataset::{AugmentationRanges, Dataset, Split};
use ofvl_model::model_dir::ModelDir;
use ofvl_model::net::data::{FrameSource, mean_coordinate};
use ofvl_model::net::finetune::{FinetuneConfig, add_scene};
use ofvl_model::net::{SampleSource, SceneInit};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Fine-tune a new scene's task-specific parameters (w~ of layers whose score is >= lambda,
/// BN, SE, head) against the frozen shared weights of BASE, and write its blob to
/// BASE/scenes/NAME.safetensors. No other file of BASE changes.
#[derive(clap::Args)]
pub struct AddSceneArgs {
    /// Base model folder (from `ofvl train-base`).
    #[arg(long)]
    base: PathBuf,
    /// The new scene's folder (any layout the loaders read).
    #[arg(long)]
    scene: PathBuf,
    /// Scene name; default: the folder's name.
    #[arg(long)]
    name: Option<String>,
    /// Start from this existing scene's tensors, or `fresh` for the shared weights with a new
    /// BN, SE and head; default: the base's first scene.
    #[arg(long)]
    init: Option<String>,
    /// Step budget.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Wall-time budget in minutes (whichever budget runs out first ends training).
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Every this many training frames, one is held out for early stopping.
    #[arg(long, default_value_t = 10)]
    holdout_every: usize,
    /// Evaluate the held-out frames every this many steps.
    #[arg(long, default_value_t = 100)]
    eval_every: usize,
}

pub fn run(args: &AddSceneArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let dir = ModelDir::new(&args.base);
    let (mut net, _) =
        dir.load(&device).with_context(|| format!("loading base model {}", args.base.display()))?;
    let name = match &args.name {
        Some(name) => name.clone(),
        None => super::folder_name(&args.scene)?,
    };
    if net.scenes().contains(&name) {
        bail!("{} already has a scene {name:?}; choose another --name", args.base.display());
    }
    let init = match args.init.as_deref() {
        Some("fresh") => SceneInit::Fresh { seed: args.seed },
        Some(existing) => SceneInit::FromScene(net.scene_index(existing)?),
        None if net.scenes().is_empty() => SceneInit::Fresh { seed: args.seed },
        None => SceneInit::FromScene(0),
    };

    let dataset = Dataset::open(&args.scene, Split::Train)?;
    let every = args.holdout_every.max(2);
    let (mut train, mut heldout) = (Vec::new(), Vec::new());
    for (i, frame) in dataset.frames.into_iter().enumerate() {
        if i % every == every - 1 { heldout.push(frame) } else { train.push(frame) }
    }
    let size = (net.config().input_width, net.config().input_height);
    let heldout = FrameSource::new(heldout, size, None, &device)?;
    let heldout: Vec<_> =
        (0..heldout.frames().len()).map(|i| heldout.sample_at(i)).collect::<Result<_, _>>()?;
    let mut source = FrameSource::new(train, size, Some(AugmentationRanges::default()), &device)?;
    let centre = mean_coordinate(&mut source, 16, &mut ChaCha8Rng::seed_from_u64(args.seed))?;

    let config = FinetuneConfig {
        max_steps: args.steps,
        max_time: args.minutes.map(|m| Duration::from_secs_f64(m * 60.0)),
        batch_size: args.batch,
        lr: args.lr,
        eval_every: args.eval_every,
        seed: args.seed,
        ..FinetuneConfig::default()
    };
    let bar = ProgressBar::new(args.steps as u64);
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} eta {eta} {msg}",
    )?);
    let mut heldout_error = None;
    let report = add_scene(
        &mut net,
        &name,
        init,
        centre,
        &mut source as &mut dyn SampleSource,
        &heldout,
        &config,
        |progress| {
            bar.set_position(progress.step as u64);
            heldout_error = progress.heldout_error.or(heldout_error);
            let held = heldout_error.map_or("-".to_owned(), |e| format!("{e:.3}"));
            bar.set_message(format!("cell error {:.3} m, held-out {held} m", progress.mean_error));
            ControlFlow::Continue(())
        },
    )?;
    bar.finish_and_clear();
    dir.save_scene(&net, report.scene, &args.scene)?;
    println!(
        "added scene {name:?} to {} in {} steps ({:.0} s{}): best held-out cell error {} m",
        args.base.display(),
        report.steps,
        report.elapsed.as_secs_f64(),
        if report.stopped_early { ", stopped early" } else { "" },
        report.best_heldout_error.map_or("-".to_owned(), |e| format!("{e:.3}"))
    );
    Ok(())
}
