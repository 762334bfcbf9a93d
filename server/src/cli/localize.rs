//! `ofvl localize`: camera poses for image files against a model folder, without a service.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::DType;
use ofvl_model::camera::Intrinsics;
use ofvl_model::localize::{LocalizeOptions, PoseReport, SceneModel, localize};
use ofvl_model::net::InferenceNet;
use serde_json::json;

/// Localize JPEG or PNG images in one scene of BASE; prints one JSON object per image (the
/// service's answer: status, camera_to_world, quaternion_wxyz, translation or the reason,
/// inliers, timings). Without --fx the 7-Scenes camera scaled to the image width is assumed.
#[derive(clap::Args)]
pub struct LocalizeArgs {
    /// Model folder.
    #[arg(long)]
    base: PathBuf,
    /// Scene name in the model.
    #[arg(long)]
    scene: String,
    /// Focal length in pixels of the images as given (fy defaults to fx).
    #[arg(long)]
    fx: Option<f64>,
    #[arg(long)]
    fy: Option<f64>,
    /// Principal point; default: the image centre.
    #[arg(long)]
    cx: Option<f64>,
    #[arg(long)]
    cy: Option<f64>,
    /// Milliseconds per image after which the search against the map starts nothing new
    /// (the answer is then `out_of_time` unless a pose was found and checked); default: none.
    #[arg(long)]
    time_budget_ms: Option<u64>,
    /// Images to localize.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

pub fn run(args: &LocalizeArgs) -> anyhow::Result<()> {
    let (dir, net) = super::load_model(&args.base, None)?;
    let scene = net.scene_index(&args.scene)?;
    let net = InferenceNet::new(&net, scene, DType::F32)?;
    let map = dir.scene_map(&args.scene)?;
    let model = SceneModel { net: &net, map: map.as_ref() };
    let options =
        LocalizeOptions { time_budget_ms: args.time_budget_ms, ..LocalizeOptions::default() };
    for path in &args.images {
        let image = image::open(path)
            .with_context(|| format!("{}: not a readable JPEG or PNG image", path.display()))?
            .to_rgb8();
        let (width, height) = image.dimensions();
        let intrinsics = Intrinsics::complete(width, height, args.fx, args.fy, (args.cx, args.cy));
        let localization = localize(model, &image, &intrinsics, &options)
            .with_context(|| format!("localizing {}", path.display()))?;
        let mut answer = serde_json::to_value(PoseReport::from(&localization))?;
        answer["image"] = json!(path.display().to_string());
        answer["intrinsics"] = serde_json::to_value(intrinsics)?;
        answer["timings_ms"] = serde_json::to_value(localization.timings_ms)?;
        println!("{answer}");
    }
    Ok(())
}
