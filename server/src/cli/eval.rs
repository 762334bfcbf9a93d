//! `ofvl eval`: localize every test frame of a scene and report the pose errors.

use std::ops::ControlFlow;
use std::path::PathBuf;

use candle_core::DType;
use indicatif::{ProgressBar, ProgressStyle};
use ofvl_model::localize::{LocalizeOptions, SceneModel, evaluate};
use ofvl_model::net::InferenceNet;
use ofvl_model::new_scene::test_frames;
use ofvl_model::pose::metrics::Threshold;

/// Localize the test split of a scene of BASE and report median errors and the share of
/// frames within 5 cm / 5 deg (plus any --within thresholds); the result is also written to
/// BASE/evaluations/NAME.json, where the service picks it up.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// Model folder.
    #[arg(long)]
    base: PathBuf,
    /// Scene folder (its test split is evaluated).
    #[arg(long)]
    scene: PathBuf,
    /// Scene name in the model; default: the folder's name.
    #[arg(long)]
    name: Option<String>,
    /// Extra thresholds as CM,DEG (e.g. --within 10,10 --within 2,2).
    #[arg(long, value_parser = parse_threshold)]
    within: Vec<Threshold>,
    /// Evaluate at most this many frames, evenly spread over the split.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Largest median predicted uncertainty (metres) of a pose's inliers for it to be
    /// reported (default: the service's).
    #[arg(long)]
    max_inlier_sigma: Option<f64>,
    /// Smallest share of cells that must be inliers (default: the service's).
    #[arg(long)]
    min_inlier_ratio: Option<f64>,
    /// Smallest correlation of the scene map's detail with the image at the aligned pose,
    /// wherever it started (default: the service's, 0.25 near the solver's pose, 0.35 near
    /// another hypothesis, 0.45 otherwise, or the far threshold of the map's calibration;
    /// 0.15 where 45 of the matched corners agree; for a pose found only around a refused
    /// one, at least the room's wrong poses plus 0.1).
    #[arg(long)]
    min_correlation: Option<f64>,
    /// Views of the scene map tried as starts when the solver's pose does not align (default:
    /// the service's, 48; 0: none, as before they existed).
    #[arg(long)]
    retrieved_views: Option<usize>,
    /// Views of the scene map from positions across the room, tried after the keyframes'
    /// (default: the service's, 24; 0: none, as before they existed).
    #[arg(long)]
    free_space_views: Option<usize>,
    /// Milliseconds per frame, from the decoded image, after which the search against the
    /// map starts nothing new (as the service's `--localize-budget-ms`); default: none.
    #[arg(long)]
    time_budget_ms: Option<u64>,
    /// Ignore the scene's photometric map: report the solver's poses under its own checks.
    #[arg(long)]
    no_map: bool,
}

fn parse_threshold(text: &str) -> Result<Threshold, String> {
    let (cm, deg) = text.split_once(',').ok_or("expected CM,DEG")?;
    let number = |s: &str| s.trim().parse::<f64>().map_err(|e| format!("{s:?}: {e}"));
    Ok(Threshold { translation_m: number(cm)? / 100.0, rotation_deg: number(deg)? })
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let (dir, net) = super::load_model(&args.base, None)?;
    let name = super::scene_name(args.name.as_deref(), &args.scene)?;
    let scene = net.scene_index(&name)?;
    let net = InferenceNet::new(&net, scene, DType::F32)?;
    let map = if args.no_map { None } else { dir.scene_map(&name)? };
    let frames = test_frames(&args.scene, args.max_frames)?;
    let bar = ProgressBar::new(frames.len() as u64);
    bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")?);
    let mut options = LocalizeOptions::default();
    options.max_inlier_sigma_m = args.max_inlier_sigma.unwrap_or(options.max_inlier_sigma_m);
    options.ransac.min_inlier_ratio =
        args.min_inlier_ratio.unwrap_or(options.ransac.min_inlier_ratio);
    if let Some(required) = args.min_correlation {
        options.alignment.min_correlation = required;
        options.alignment.min_correlation_hypothesis = required;
        options.alignment.min_correlation_far = required;
        options.alignment.min_correlation_corroborated = required;
        options.alignment.min_correlation_around = required;
        options.alignment.min_correlation_alone = required;
    }
    if let Some(views) = args.retrieved_views {
        options.alignment.retrieved_views = views;
    }
    if let Some(views) = args.free_space_views {
        options.alignment.free_space_views = views;
    }
    options.time_budget_ms = args.time_budget_ms;
    let mut localized = 0;
    let model = SceneModel { net: &net, map: map.as_ref() };
    let evaluation = evaluate(&model, &frames, &options, &args.within, |_, result| {
        localized += usize::from(result.error.is_some());
        bar.inc(1);
        bar.set_message(format!("{localized} localized"));
        ControlFlow::Continue(())
    })?;
    bar.finish_and_clear();
    dir.write_evaluation(&name, &evaluation)?;
    let summary = &evaluation.summary;
    let shares: Vec<String> = summary
        .within
        .iter()
        .map(|w| {
            format!(
                "{:.1}% within {}cm/{}deg",
                100.0 * w.share,
                w.threshold.translation_m * 100.0,
                w.threshold.rotation_deg
            )
        })
        .collect();
    let within_five = summary.within.first().map_or(0.0, |w| w.share);
    let outside = summary.localized - (within_five * summary.frames as f64).round() as usize;
    println!(
        "{name}: {} frames, {} localized ({outside} of them outside 5cm/5deg), median {:.1} cm / \
         {:.2} deg, {}",
        summary.frames,
        summary.localized,
        summary.median_translation_m * 100.0,
        summary.median_rotation_deg,
        shares.join(", ")
    );
    Ok(())
}
