//! How faithful are novel views? For each test frame of a scene, renders the view of its
//! camera from the training frames alone (as add-scene's `--novel-views` does, at the
//! default preset's input size) and compares it with the test frame itself: the share of
//! cells the view gives ground truth for, how far that ground truth lies from the test
//! frame's own, and the mean colour difference. Then draws random virtual cameras as
//! add-scene does and reports how many are kept and how far they stand from the training
//! cameras. Writes six test views (rendered left, real right) and six random views as PNGs.
//!
//!     cargo run --release -p ofvl-model --example novel_views -- SCENE_DIR OUT_DIR [FRAMES [OFFSET]]
use std::error::Error;
use std::path::PathBuf;

use ofvl_model::dataset::{
    Augmentation, AugmentationRanges, Dataset, NovelViewConfig, NovelViews, Split,
};
use ofvl_model::net::NetConfig;
use ofvl_model::new_scene::test_frames;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Random virtual cameras drawn.
const DRAWS: usize = 300;
/// About this many views are written as PNGs.
const PICTURES: usize = 6;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [scene, out, rest @ ..] = args.as_slice() else {
        return Err("usage: novel_views SCENE_DIR OUT_DIR [FRAMES [OFFSET]]".into());
    };
    let count = rest.first().map(|s| s.parse()).transpose()?.unwrap_or(100);
    let (scene, out) = (PathBuf::from(scene), PathBuf::from(out));
    std::fs::create_dir_all(&out)?;
    let config = NetConfig::cpu_default();
    let size = (config.input_width, config.input_height);
    let train = Dataset::open(&scene, Split::Train)?.frames;
    let offset =
        rest.get(1).map(|s| s.parse()).transpose()?.unwrap_or(NovelViewConfig::default().offset);
    let random_ranges = NovelViewConfig { offset, ..NovelViewConfig::default() };
    let ranges = NovelViewConfig { min_coverage: 0.0, ..random_ranges };
    let novel = NovelViews::load(&train, size, 1024, ranges, AugmentationRanges::default())?;

    let (mut coverage, mut errors, mut colour, mut refused) =
        (Vec::new(), Vec::new(), Vec::new(), 0);
    for (index, frame) in test_frames(&scene, Some(count))?.iter().enumerate() {
        let truth = frame.training_sample(size.0, size.1, &Augmentation::NONE)?;
        let Some(view) = novel.render(&truth.pose, &truth.image.intrinsics) else {
            refused += 1;
            continue;
        };
        let cells = truth.coords.valid.len();
        let covered = (0..cells).filter(|&i| view.coords.valid[i]).count();
        coverage.push(covered as f64 / cells as f64);
        for i in (0..cells).filter(|&i| view.coords.valid[i] && truth.coords.valid[i]) {
            let (a, b) = (view.coords.coords[i], truth.coords.coords[i]);
            errors.push(
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt(),
            );
        }
        let difference: f32 =
            view.image.data.iter().zip(&truth.image.data).map(|(a, b)| (a - b).abs()).sum();
        colour.push(difference / view.image.data.len() as f32 * 127.5);
        if index % (count / PICTURES).max(1) == 0 {
            let picture = side_by_side(&view.image.data, &truth.image.data, size);
            picture.save(out.join(format!("view-{index:03}.png")))?;
        }
    }
    let quantile = |v: &mut Vec<f32>, q: f64| {
        v.sort_by(f32::total_cmp);
        v.get(((v.len().max(1) - 1) as f64 * q) as usize).copied().unwrap_or(f32::NAN)
    };
    let mean_coverage = coverage.iter().sum::<f64>() / coverage.len().max(1) as f64;
    println!(
        "{} test frames rendered from {} training frames, {refused} cameras refused; cells with \
         ground truth {:.0} %; their error median {:.3} m, 90th percentile {:.3} m; colour difference \
         (median over frames of the mean per pixel) {:.1} of 255",
        coverage.len(),
        train.len(),
        100.0 * mean_coverage,
        quantile(&mut errors, 0.5),
        quantile(&mut errors, 0.9),
        quantile(&mut colour, 0.5),
    );

    // Random virtual cameras as add-scene draws them: how many are kept, and how far from
    // the nearest training camera.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let kept = NovelViews::load(&train, size, 1024, random_ranges, AugmentationRanges::default())?;
    let mut distances: Vec<f32> = (0..DRAWS)
        .filter_map(|_| kept.random(&mut rng))
        .enumerate()
        .map(|(index, view)| {
            if index < PICTURES {
                let _ = picture(&view.image.data, size)
                    .save(out.join(format!("random-{index:03}.png")));
            }
            let centre = view.pose.translation.vector;
            train
                .iter()
                .map(|f| (f.pose.translation.vector - centre).norm() as f32)
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    println!(
        "{} of {DRAWS} random virtual cameras kept; nearest training camera median {:.2} m, 90th percentile {:.2} m",
        distances.len(),
        quantile(&mut distances, 0.5),
        quantile(&mut distances, 0.9),
    );
    Ok(())
}

/// A network image (planes of x / 255 * 2 - 1) as an RGB picture.
fn picture(data: &[f32], (width, height): (usize, usize)) -> image::RgbImage {
    let plane = width * height;
    image::RgbImage::from_fn(width as u32, height as u32, |x, y| {
        let i = y as usize * width + x as usize;
        image::Rgb(std::array::from_fn(|ch| {
            ((data[ch * plane + i] + 1.0) * 127.5).clamp(0.0, 255.0) as u8
        }))
    })
}

/// Two network images side by side.
fn side_by_side(left: &[f32], right: &[f32], (width, height): (usize, usize)) -> image::RgbImage {
    let mut both = image::RgbImage::new(2 * width as u32, height as u32);
    image::imageops::replace(&mut both, &picture(left, (width, height)), 0, 0);
    image::imageops::replace(&mut both, &picture(right, (width, height)), width as i64, 0);
    both
}
