//! `ofvl add-map`: sample (or re-sample) the photometric map of a scene already in a model
//! folder, from its training frames, and rewrite that scene's blob with it.

use std::path::PathBuf;
use std::time::Instant;

use ofvl_model::dataset::{Dataset, Split};
use ofvl_model::scene_map::{MapOptions, SceneMap};

/// Give a scene of BASE a photometric map sampled from its training split: localization then
/// refines its poses against the images and checks them by the map's brightness. The scene's
/// network tensors stay as they are; no other blob changes.
#[derive(clap::Args)]
pub struct AddMapArgs {
    /// Model folder.
    #[arg(long)]
    base: PathBuf,
    /// The scene's folder (its training split is sampled).
    #[arg(long)]
    scene: PathBuf,
    /// Scene name in the model; default: the folder's name.
    #[arg(long)]
    name: Option<String>,
    /// Keep each point at its own frame's readings even where the depth is noisy (no plane
    /// fit, no neighbouring frames; docs/scene-map.md, "Noisy depth").
    #[arg(long)]
    raw_depth: bool,
    /// Do not measure how high wrong poses score on the map (18-59 s on 2 cores for a map
    /// of 40-100 k points): poses near none of the network's then need 0.45 on the image
    /// alone, as before (docs/scene-map.md, "The far threshold of each room").
    #[arg(long)]
    no_calibration: bool,
}

pub fn run(args: &AddMapArgs) -> anyhow::Result<()> {
    let (dir, net) = super::load_model(&args.base, None)?;
    let name = super::scene_name(args.name.as_deref(), &args.scene)?;
    let scene = net.scene_index(&name)?;
    let started = Instant::now();
    let frames = Dataset::open(&args.scene, Split::Train)?.frames;
    let options = MapOptions {
        refine_noisy_depth: !args.raw_depth,
        ..super::map_options(!args.no_calibration)
    };
    let map = SceneMap::build(&frames, &options)?;
    dir.save_scene(&net, scene, Some(&map), &args.scene)?;
    println!(
        "scene {name:?} of {}: {} from {} training frames in {:.1} s",
        args.base.display(),
        super::map_summary(&map),
        frames.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
