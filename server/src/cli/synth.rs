//! `ofvl synth`: render synthetic RGB-D scenes in the 7-Scenes layout.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use ofvl_model::synth::{DepthSensor, SynthConfig, write_dataset};

/// Render seeded indoor scenes (a different room per scene) as 7-Scenes folders
/// `OUT/scene-000`, `OUT/scene-001`, ... that the dataset loader reads like the real one.
#[derive(Debug, Clone, clap::Args)]
pub struct SynthArgs {
    /// Folder to write the scenes into.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (rooms).
    #[arg(long, default_value_t = 1)]
    pub scenes: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Seed of the whole set; scene i gets its own seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Training sequences per scene.
    #[arg(long, default_value_t = 2)]
    pub train_seqs: usize,
    /// Test sequences per scene (other paths through the same room).
    #[arg(long, default_value_t = 1)]
    pub test_seqs: usize,
    /// Image width; the focal length scales with it (525 at 640).
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    /// Image height.
    #[arg(long, default_value_t = 480)]
    pub height: usize,
    /// Depth noise: standard deviation at 1 m in metres, growing with depth squared.
    #[arg(long, default_value_t = 0.0)]
    pub depth_noise: f32,
    /// Depth holes in [0, 1]: dropout blobs and missing readings along depth edges.
    #[arg(long, default_value_t = 0.0)]
    pub depth_holes: f32,
    /// How much the lighting changes between sequences, in [0, 1].
    #[arg(long, default_value_t = 0.3)]
    pub lighting_change: f32,
    /// Motion blur: exposure as a fraction of the time between frames (0 = sharp).
    #[arg(long, default_value_t = 0.0)]
    pub motion_blur: f32,
    /// Worker threads (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

impl SynthArgs {
    pub fn config(&self) -> SynthConfig {
        SynthConfig {
            width: self.width,
            height: self.height,
            train_sequences: self.train_seqs,
            test_sequences: self.test_seqs,
            frames_per_sequence: self.frames,
            sensor: DepthSensor { noise_at_one_metre: self.depth_noise, holes: self.depth_holes },
            lighting_change: self.lighting_change,
            motion_blur: self.motion_blur,
        }
    }
}

pub fn run(args: &SynthArgs) -> anyhow::Result<()> {
    let config = args.config();
    config.validate()?;
    let total = args.scenes * (args.train_seqs + args.test_seqs) * args.frames;
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} synth [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )?
        .progress_chars("=> "),
    );
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = args.threads {
        pool = pool.num_threads(threads);
    }
    let pool = pool.build().context("starting the render threads")?;
    let start = Instant::now();
    let dirs =
        pool.install(|| write_dataset(&args.out, args.scenes, args.seed, &config, &|| bar.inc(1)))?;
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "wrote {} scene(s), {total} frames of {}x{}, to {} in {seconds:.1} s ({:.1} frames/s)",
        dirs.len(),
        args.width,
        args.height,
        args.out.display(),
        total as f64 / seconds
    );
    Ok(())
}
