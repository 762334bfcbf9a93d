//! `ofvl train-base`: joint multi-scene training of a base model, resumable.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use ofvl_model::dataset::{AugmentationRanges, Dataset, Split};
use ofvl_model::model_dir::{Manifest, ModelDir, SceneEntry};
use ofvl_model::net::data::{FrameSource, mean_coordinate};
use ofvl_model::net::{
    InferenceNet, JointTrainer, MultiSceneNet, NetConfig, SampleSource, Sharing, TrainConfig,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Train one network jointly on several scenes (OFVL-MS): shared weights, per-scene
/// task-specific weights, BN, SE and head, gradient normalization and the sharing penalty.
/// Writes `OUT/shared.safetensors`, `OUT/scenes/*.safetensors`, `OUT/model.json`; a run that
/// finds `OUT/checkpoint.safetensors` continues from it.
#[derive(clap::Args)]
pub struct TrainBaseArgs {
    /// Scene folders (any layout the loaders read), or folders holding scene folders.
    #[arg(long, num_args = 1.., required = true)]
    scenes: Vec<PathBuf>,
    /// Architecture preset: default (CPU), resnet18, resnet34, tiny.
    #[arg(long, default_value = "default")]
    preset: String,
    /// Output model folder.
    #[arg(long)]
    out: PathBuf,
    /// Total joint training steps (each takes a batch from every scene).
    #[arg(long, default_value_t = 10_000)]
    steps: usize,
    /// Frames per scene per step.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 1.4e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Save a checkpoint and the blobs every this many steps.
    #[arg(long, default_value_t = 200)]
    checkpoint_every: usize,
    /// Layer sharing: exp1 (all shared), exp2 (scores on conv and BN), exp3 (scores on conv,
    /// per-scene BN; the paper's choice).
    #[arg(long, default_value = "exp3")]
    sharing: String,
    /// Turn off the task-specific SE attention (TSAM).
    #[arg(long)]
    no_tsam: bool,
    /// Turn off gradient normalization (shared gradients are averaged).
    #[arg(long)]
    no_gradnorm: bool,
    /// Turn off the penalty loss on the scores.
    #[arg(long)]
    no_penalty: bool,
    /// Turn off geometric and photometric augmentation.
    #[arg(long)]
    no_augment: bool,
    /// Test frames per scene localized at every checkpoint for the learning curve
    /// (OUT/learning-curve.csv); 0 turns the evaluation off.
    #[arg(long, default_value_t = 20)]
    curve_frames: usize,
    /// Also write the learning curve as DIR/learning-curve.md (table) and
    /// DIR/learning-curve.svg (plot) at every checkpoint, e.g. `docs/base-model`.
    #[arg(long)]
    docs: Option<PathBuf>,
    /// Start afresh even if OUT holds a checkpoint.
    #[arg(long)]
    restart: bool,
    /// Continue from this model folder's blobs, for a model that ships without its
    /// checkpoint (models/base): training goes on at the step its manifest records, to
    /// --steps in all, with fresh optimizer moments; the folder's learning curve is carried
    /// on in OUT. The architecture is the folder's (--preset, --sharing, --no-tsam unused).
    #[arg(long, value_name = "DIR")]
    init: Option<PathBuf>,
    /// Stop this run after this many minutes of training, with a checkpoint (a later run
    /// resumes from it): for training in the background across several runs.
    #[arg(long)]
    minutes: Option<f64>,
    /// Stop once the learning curve's test cell error has not improved for this many
    /// checkpoints in a row (counted over resumed runs too): training "as long as it keeps
    /// improving". Needs --curve-frames above 0.
    #[arg(long)]
    patience: Option<usize>,
}

pub fn run(args: &TrainBaseArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let dir = ModelDir::new(&args.out);
    let scenes = super::scene_folders(&args.scenes)?;
    let names: Vec<String> = scenes.iter().map(|(name, _)| name.clone()).collect();

    let resume = dir.checkpoint_path().exists() && !args.restart;
    if resume && args.init.is_some() {
        bail!(
            "{} holds a checkpoint: rerun without --init to resume it, or add --restart",
            dir.checkpoint_path().display()
        );
    }
    let mut trainer = if resume {
        let trainer = JointTrainer::load_checkpoint(&dir.checkpoint_path(), &device)
            .with_context(|| format!("resuming from {}", dir.checkpoint_path().display()))?;
        if trainer.net.scenes() != names.as_slice() {
            bail!(
                "{} was trained on scenes {:?}, not {:?}; pass --restart to start afresh",
                dir.checkpoint_path().display(),
                trainer.net.scenes(),
                names
            );
        }
        eprintln!("resuming at step {}", trainer.steps_done());
        trainer
    } else if let Some(init) = &args.init {
        warm_start(args, init, &dir, &names, &device)?
    } else {
        let config = net_config(args)?;
        let name_refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let net = MultiSceneNet::new(config, &name_refs, args.seed, &device)?;
        JointTrainer::new(net, train_config(args))
    };
    trainer.config.steps = args.steps;

    let size = (trainer.net.config().input_width, trainer.net.config().input_height);
    let augmentation = (!args.no_augment).then(AugmentationRanges::default);
    let mut sources = scenes
        .iter()
        .map(|(_, path)| {
            let dataset = Dataset::open(path, Split::Train)?;
            FrameSource::new(dataset.frames, size, augmentation, &device)
        })
        .collect::<Result<Vec<_>, _>>()?;
    if !resume && args.init.is_none() {
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
        for (index, source) in sources.iter_mut().enumerate() {
            let centre = mean_coordinate(source, 16, &mut rng)?;
            trainer.net.set_centre(index, centre)?;
        }
    }

    let manifest = |steps| Manifest {
        scenes: scenes
            .iter()
            .map(|(name, path)| SceneEntry { name: name.clone(), dataset: path.clone() })
            .collect(),
        command: std::env::args().collect(),
        steps,
    };
    let bar = ProgressBar::new(args.steps as u64).with_position(trainer.steps_done() as u64);
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} eta {eta} {msg}",
    )?);
    let mut refs: Vec<&mut dyn SampleSource> =
        sources.iter_mut().map(|s| s as &mut dyn SampleSource).collect();
    let checkpoint_every = args.checkpoint_every.max(1);
    if args.patience.is_some() && args.curve_frames == 0 {
        bail!("--patience needs the learning curve: --curve-frames above 0");
    }
    let budget = args.minutes.map(|m| (m, Instant::now() + Duration::from_secs_f64(m * 60.0)));
    let mut curve = LearningCurve::open(&dir, &scenes, args.curve_frames)?;
    let mut errors = Vec::new();
    let mut window = Vec::new();
    let mut stopped = None;
    while trainer.steps_done() < args.steps {
        let stats = trainer.step(&mut refs)?;
        let step = trainer.steps_done();
        bar.set_position(step as u64);
        let shown: Vec<String> = stats.mean_error.iter().map(|e| format!("{e:.2}")).collect();
        bar.set_message(format!("cell error (m) [{}] lr {:.1e}", shown.join(" "), stats.lr));
        window.push(
            stats.mean_error.iter().map(|&e| f64::from(e)).sum::<f64>()
                / stats.mean_error.len().max(1) as f64,
        );
        errors = stats.mean_error;
        let out_of_time = budget.filter(|&(_, deadline)| Instant::now() >= deadline);
        if step % checkpoint_every == 0 || step == args.steps || out_of_time.is_some() {
            trainer.save_checkpoint(&dir.checkpoint_path())?;
            dir.save(&trainer.net, &manifest(step))?;
            let train_error = window.iter().sum::<f64>() / window.len().max(1) as f64;
            window.clear();
            let row = curve.record(&trainer.net, step, stats.lr, train_error)?;
            bar.suspend(|| eprintln!("{row}"));
            let csv = std::fs::read_to_string(&curve.path)
                .with_context(|| format!("reading {}", curve.path.display()))?;
            if let Some(docs) = &args.docs {
                super::learning_curve::write(&csv, docs)?;
            }
            let stale = super::learning_curve::checkpoints_since_best(&csv)?;
            if let Some(patience) = args.patience.filter(|&p| stale >= p) {
                stopped = Some(format!(
                    "stopped: no better test cell error in the last {patience} checkpoints"
                ));
                break;
            }
        }
        if let Some((minutes, _)) = out_of_time {
            stopped = Some(format!("paused after {minutes} minutes; rerun to resume"));
            break;
        }
    }
    bar.finish_and_clear();
    println!(
        "trained {} scenes for {} steps into {}: mean cell error {:?} m, {:.0}% of layers shared{}",
        names.len(),
        trainer.steps_done(),
        args.out.display(),
        errors,
        100.0 * trainer.net.shared_fraction()?,
        stopped.map_or(String::new(), |s| format!("; {s}"))
    );
    Ok(())
}

/// A trainer that goes on from the blobs of the model folder `from` (see `--init`).
fn warm_start(
    args: &TrainBaseArgs,
    from: &Path,
    out: &ModelDir,
    names: &[String],
    device: &Device,
) -> anyhow::Result<JointTrainer> {
    let source = ModelDir::new(from);
    let (loaded, manifest) =
        source.load(device).with_context(|| format!("loading {}", from.display()))?;
    if loaded.scenes() != names {
        bail!("{} holds scenes {:?}, not {:?}", from.display(), loaded.scenes(), names);
    }
    if manifest.steps >= args.steps {
        bail!(
            "{} was trained for {} steps already; --steps is the total and must be more",
            from.display(),
            manifest.steps
        );
    }
    let curve = source.root.join(LearningCurve::FILE);
    let carried = out.root.join(LearningCurve::FILE);
    if curve.exists() && !carried.exists() {
        std::fs::create_dir_all(&out.root)
            .with_context(|| format!("creating {}", out.root.display()))?;
        std::fs::copy(&curve, &carried)
            .with_context(|| format!("copying {} to {}", curve.display(), carried.display()))?;
    }
    eprintln!("starting from {} at step {}", from.display(), manifest.steps);
    Ok(JointTrainer::warm_start(&loaded, train_config(args), manifest.steps)?)
}

fn net_config(args: &TrainBaseArgs) -> anyhow::Result<NetConfig> {
    let mut config = NetConfig::preset(&args.preset)?;
    config.sharing = match args.sharing.as_str() {
        "exp1" => Sharing::AllShared,
        "exp2" => Sharing::ScoredConvAndBn,
        "exp3" => Sharing::ScoredConvSceneBn,
        other => bail!("unknown --sharing {other:?} (expected exp1, exp2 or exp3)"),
    };
    config.tsam = !args.no_tsam;
    Ok(config)
}

fn train_config(args: &TrainBaseArgs) -> TrainConfig {
    TrainConfig {
        steps: args.steps,
        batch_size: args.batch,
        lr: args.lr,
        gradnorm: !args.no_gradnorm,
        penalty: !args.no_penalty,
        seed: args.seed,
        ..TrainConfig::default()
    }
}

/// `OUT/learning-curve.csv`: at every checkpoint, the training cell error and, on a few test
/// frames of every scene, the held-out median cell error and the share within 5 cm / 5 deg.
/// Appended across resumed runs; the training time column keeps counting.
struct LearningCurve {
    path: PathBuf,
    frames: Vec<Vec<ofvl_model::dataset::Frame>>,
    started: Instant,
    earlier_seconds: f64,
}

impl LearningCurve {
    const FILE: &str = "learning-curve.csv";

    fn open(dir: &ModelDir, scenes: &[(String, PathBuf)], frames: usize) -> anyhow::Result<Self> {
        let path = dir.root.join(Self::FILE);
        let earlier_seconds = std::fs::read_to_string(&path)
            .ok()
            .and_then(|text| text.lines().last()?.split(',').nth(1)?.parse().ok())
            .unwrap_or(0.0);
        let frames = if frames == 0 {
            Vec::new()
        } else {
            scenes
                .iter()
                .map(|(_, folder)| ofvl_model::new_scene::test_frames(folder, Some(frames)))
                .collect::<Result<_, _>>()?
        };
        Ok(LearningCurve { path, frames, started: Instant::now(), earlier_seconds })
    }

    /// Evaluates and appends one row; returns it as a line for the log.
    fn record(
        &mut self,
        net: &MultiSceneNet,
        step: usize,
        lr: f64,
        train_error: f64,
    ) -> anyhow::Result<String> {
        let seconds = self.earlier_seconds + self.started.elapsed().as_secs_f64();
        let (mut cell_errors, mut within, mut frames) = (Vec::new(), 0usize, 0usize);
        for (scene, test) in self.frames.iter().enumerate() {
            let inference = InferenceNet::new(net, scene, candle_core::DType::F32)?;
            let evaluation = ofvl_model::localize::evaluate(
                &ofvl_model::localize::SceneModel { net: &inference, map: None },
                test,
                &ofvl_model::localize::LocalizeOptions::default(),
                &[],
                |_, _| ControlFlow::Continue(()),
            )?;
            let five = evaluation.summary.within.first().map_or(0.0, |w| w.share);
            within += (five * test.len() as f64).round() as usize;
            frames += test.len();
            cell_errors.extend(evaluation.frames.iter().filter_map(|f| f.median_cell_error_m));
        }
        let test_error = ofvl_model::pose::metrics::median(&mut cell_errors);
        let share = if frames == 0 { 0.0 } else { within as f64 / frames as f64 };
        let row = format!(
            "{step},{seconds:.0},{lr:.3e},{train_error:.4},{test_error:.4},{share:.4},{:.3}",
            net.shared_fraction()?
        );
        let new_file = !self.path.exists();
        let mut text =
            if new_file { format!("{}\n", super::learning_curve::HEADER) } else { String::new() };
        text.push_str(&row);
        text.push('\n');
        use std::io::Write;
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .with_context(|| format!("writing {}", self.path.display()))?;
        Ok(format!("learning curve: {row}"))
    }
}
