//! `ofvl add-scene`: learn a new scene against a frozen base model.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use ofvl_model::dataset::NovelViewConfig;
use ofvl_model::net::SceneInit;
use ofvl_model::net::finetune::{BufferConfig, FinetuneEvent};
use ofvl_model::new_scene::{NewSceneOptions, learn_scene};

/// Fine-tune a new scene's task-specific parameters (w~ of layers whose score is >= lambda,
/// BN, SE, head) against the frozen shared weights of BASE, and write its blob to
/// BASE/scenes/NAME.safetensors. No other file of BASE changes (but the manifest, which
/// lists the scene).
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
    /// Learn a scene the model has already (say, with a longer budget or a new capture):
    /// it is learned as if new, without its current tensors, and its blob is replaced.
    #[arg(long)]
    replace: bool,
    /// Start from this existing scene's tensors, or `fresh` for the shared weights with a new
    /// BN, SE and head; default: the base's first scene.
    #[arg(long)]
    init: Option<String>,
    /// Step budget (optimizer steps: on the feature buffer a step of 1024 cells takes about
    /// 10 ms on 2 cores, on frames about 0.2 s).
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Wall-time budget in minutes (whichever budget runs out first ends training).
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 3e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Every this many training frames, one is held out for early stopping.
    #[arg(long, default_value_t = 10)]
    holdout_every: usize,
    /// Evaluate the held-out frames every this many steps.
    #[arg(long, default_value_t = 500)]
    eval_every: usize,
    /// Stop after this many evaluations without improvement (0: never).
    #[arg(long, default_value_t = 10)]
    patience: usize,
    /// Train the head alone on the frozen features of this many augmented views, computed
    /// once (0: train the scene's backbone tensors and head on frames; at most 8 views per
    /// training frame are used).
    #[arg(long, default_value_t = 2048)]
    buffer_views: usize,
    /// Cells per step when training on the feature buffer.
    #[arg(long, default_value_t = 1024)]
    cells_per_step: usize,
    /// Share of the budget spent on the feature buffer; the rest trains the scene's
    /// backbone tensors and head on frames.
    #[arg(long, default_value_t = 1.0)]
    buffer_share: f64,
    /// Batches of 8 views whose statistics replace the frozen backbone's BatchNorm
    /// statistics before the feature buffer is computed (0: keep the initial scene's).
    #[arg(long, default_value_t = 30)]
    adapt_bn_batches: usize,
    /// Share of the training views rendered from virtual cameras up to --novel-view-offset
    /// metres from a training camera, splatted from the training frames' colour and depth;
    /// helps where queries come from away from the captured path (docs/network.md).
    #[arg(long, default_value_t = 0.0)]
    novel_views: f64,
    /// Largest horizontal distance of a novel view's camera from a training camera (metres).
    #[arg(long, default_value_t = NovelViewConfig::default().offset)]
    novel_view_offset: f64,
    /// Do not sample a photometric map (poses are then checked by the network's
    /// uncertainty alone, and not refined).
    #[arg(long)]
    no_map: bool,
    /// Do not measure how high wrong poses score on the map (18-59 s on 2 cores for a map
    /// of 40-100 k points): poses near none of the network's then need 0.45 on the image
    /// alone, as before (docs/scene-map.md, "The far threshold of each room").
    #[arg(long)]
    no_calibration: bool,
}

pub fn run(args: &AddSceneArgs) -> anyhow::Result<()> {
    let name = super::scene_name(args.name.as_deref(), &args.scene)?;
    let (dir, mut net) = super::load_model(&args.base, args.replace.then_some(name.as_str()))?;
    let init = match args.init.as_deref() {
        Some("fresh") => SceneInit::Fresh { seed: args.seed },
        Some(existing) => SceneInit::FromScene(net.scene_index(existing)?),
        None if net.scenes().is_empty() => SceneInit::Fresh { seed: args.seed },
        None => SceneInit::FromScene(0),
    };

    let options = NewSceneOptions {
        max_steps: args.steps,
        max_time: args.minutes.map(|m| Duration::from_secs_f64(m * 60.0)),
        batch_size: args.batch,
        lr: args.lr,
        seed: args.seed,
        holdout_every: args.holdout_every,
        eval_every: args.eval_every,
        patience: args.patience,
        checkpoint_every: None,
        buffer: (args.buffer_views > 0).then_some(BufferConfig {
            views: args.buffer_views,
            cells_per_step: args.cells_per_step,
            share: args.buffer_share,
            adapt_bn_batches: args.adapt_bn_batches,
        }),
        novel_view_share: args.novel_views,
        novel_view_config: NovelViewConfig {
            offset: args.novel_view_offset,
            ..NovelViewConfig::default()
        },
        map: (!args.no_map).then(|| super::map_options(!args.no_calibration)),
    };
    let bar = ProgressBar::new(args.steps as u64);
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} eta {eta} {msg}",
    )?);
    let mut heldout_error = None;
    let learned = learn_scene(&mut net, &name, init, &args.scene, &options, |event| {
        let progress = match event {
            FinetuneEvent::Caching { done, views } => {
                bar.set_message(format!("computing frozen features: {done}/{views} views"));
                return ControlFlow::Continue(());
            }
            FinetuneEvent::Step(progress) => progress,
            FinetuneEvent::Checkpoint { .. } => return ControlFlow::Continue(()),
            FinetuneEvent::Mapping { frames } => {
                bar.set_message(format!("sampling the map from {frames} training frames"));
                return ControlFlow::Continue(());
            }
            FinetuneEvent::Calibrating { done, frames } => {
                bar.set_message(format!("calibrating the map's verdict: {done}/{frames} frames"));
                return ControlFlow::Continue(());
            }
        };
        bar.set_position(progress.step as u64);
        if let Some(e) = progress.heldout_error {
            let line = format!(
                "step {}, {:.0} s: held-out cell error {e:.3} m",
                progress.step,
                progress.elapsed.as_secs_f64()
            );
            if bar.is_hidden() { eprintln!("{line}") } else { bar.println(line) }
        }
        heldout_error = progress.heldout_error.or(heldout_error);
        let held = heldout_error.map_or("-".to_owned(), |e| format!("{e:.3}"));
        bar.set_message(format!("cell error {:.3} m, held-out {held} m", progress.mean_error));
        ControlFlow::Continue(())
    })?;
    bar.finish_and_clear();
    let report = &learned.report;
    dir.save_scene(&net, report.scene, learned.map.as_ref(), &args.scene)?;
    let map = learned.map.as_ref().map_or("no map".to_owned(), |m| {
        format!("{} (sampled in {:.1} s)", super::map_summary(m), learned.map_time.as_secs_f64())
    });
    println!(
        "added scene {name:?} to {} in {} steps ({:.0} s{}): best held-out cell error {} m; {map}",
        args.base.display(),
        report.steps,
        report.elapsed.as_secs_f64(),
        if report.stopped_early { ", stopped early" } else { "" },
        report.best_heldout_error.map_or("-".to_owned(), |e| format!("{e:.3}"))
    );
    Ok(())
}
