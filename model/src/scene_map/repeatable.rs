//! Which map points' detail a pose can reproduce. A texture finer than the map's pixels
//! (the thin lines of a tiled wall at half a 320x240 frame's resolution) leaves a detail at
//! each pixel that depends on where the pixel grid happens to fall: the same point seen
//! from a few centimetres away shows another. No pose reproduces it, so at the right pose
//! such points lower the verdict's correlation as much as a wrong pose would. A point
//! counts in the verdict only where its detail reappears in the sampled frames next to its
//! own (docs/scene-map.md, "The verdict").

use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;

use super::window::FrameWindow;
use super::{GrayImage, Sample, decode_detail, map_detail, on_point_grid};
use crate::Error;
use crate::camera::Intrinsics;
use crate::dataset::Frame;

/// Sampled frames on each side of a sample's own whose detail it is compared with.
const NEIGHBOURS_EACH_SIDE: usize = 4;

/// Frames whose samples are judged together (in parallel), the window of detail images
/// moved on between chunks.
const CHUNK_FRAMES: usize = 32;

/// For each sample of `samples` (one list per frame of `frames`, in capture order), whether
/// its detail reappears in the neighbouring frames ([`reappears`]). The frames' detail
/// images are computed again, a chunk and its neighbours at a time ([`FrameWindow`]), so
/// memory stays bounded on long captures.
pub(super) fn repeatable_samples(
    frames: &[&Frame],
    samples: &[Vec<Sample>],
) -> Result<Vec<Vec<bool>>, Error> {
    let mut window = FrameWindow::new(frames.len(), NEIGHBOURS_EACH_SIDE);
    let mut flags = Vec::with_capacity(samples.len());
    for start in (0..frames.len()).step_by(CHUNK_FRAMES) {
        let end = (start + CHUNK_FRAMES).min(frames.len());
        window.cover(start..end, |j| {
            Ok(map_detail(&GrayImage::from_rgb(&frames[j].load_color()?)))
        })?;
        let chunk: Vec<Vec<bool>> = (start..end)
            .into_par_iter()
            .map(|i| {
                let neighbours: Vec<Neighbour> = window
                    .neighbours(i)
                    .map(|j| Neighbour::new(frames[j], window.get(j)))
                    .collect();
                samples[i].iter().map(|sample| reappears(sample, &neighbours)).collect()
            })
            .collect();
        flags.extend(chunk);
    }
    Ok(flags)
}

/// A neighbouring frame's camera and its detail image at the map's scale.
struct Neighbour<'a> {
    world_to_camera: Isometry3<f64>,
    intrinsics: Intrinsics,
    detail: &'a GrayImage,
}

impl<'a> Neighbour<'a> {
    fn new(frame: &Frame, detail: &'a GrayImage) -> Neighbour<'a> {
        Neighbour { world_to_camera: frame.pose.inverse(), intrinsics: frame.intrinsics, detail }
    }
}

/// Whether `sample`'s detail reappears where its point (as the map stores it) projects in
/// the `neighbours` (frames with their detail images at the map's scale): in at least two
/// thirds of those it lands in, the detail there within half its own (and 0.01) of it. A
/// point seen in fewer than two of them counts.
fn reappears(sample: &Sample, neighbours: &[Neighbour]) -> bool {
    let own = decode_detail(sample.detail);
    let tolerance = 0.5 * own.abs() + 0.01;
    let world = Point3::from(sample.point.map(on_point_grid)).cast::<f64>();
    let (mut seen, mut agree) = (0, 0);
    for Neighbour { world_to_camera, intrinsics, detail } in neighbours {
        let Some(pixel) = intrinsics.project(&(world_to_camera * world)) else {
            continue;
        };
        // Full-resolution pixel centres at whole numbers; half-resolution pixel x at 2x + 0.5.
        let (u, v) = ((pixel.x - 0.5) / 2.0, (pixel.y - 0.5) / 2.0);
        if u < 0.0 || v < 0.0 || u > (detail.width - 1) as f64 || v > (detail.height - 1) as f64 {
            continue;
        }
        seen += 1;
        if (detail.bilinear(u as f32, v as f32) - own).abs() <= tolerance {
            agree += 1;
        }
    }
    seen < 2 || 3 * agree >= 2 * seen
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene_map::encode_detail;

    const K: Intrinsics = Intrinsics { fx: 260.0, fy: 260.0, cx: 159.5, cy: 119.5 };

    /// A camera `x` metres along a wall 2 m ahead of it, and its view's detail at the map's
    /// scale: each full-resolution pixel takes the brightness at the centre of its ray (no
    /// anti-aliasing, as a renderer or a sharp sensor gives) of vertical stripes of
    /// `period_m`.
    fn view(x: f64, period_m: f64) -> (Frame, GrayImage) {
        let frame = Frame {
            color_path: "unused.png".into(),
            depth_path: None,
            width: 320,
            height: 240,
            intrinsics: K,
            pose: Isometry3::translation(x, 0.0, 0.0),
            depth_units_per_metre: 1000.0,
            resize_color: false,
        };
        let (width, height) = (320, 240);
        let data = (0..width * height)
            .map(|i| {
                let along = x + 2.0 * ((i % width) as f64 - K.cx) / K.fx;
                if (along / period_m).rem_euclid(1.0) < 0.5 { 0.8 } else { 0.2 }
            })
            .collect();
        (frame, map_detail(&GrayImage { width, height, data }))
    }

    /// A map sample at `point` with `detail`.
    fn sample_at(point: [f32; 3], detail: f32) -> Sample {
        Sample {
            point,
            intensity: 0,
            intensity_coarse: [0; 2],
            detail: encode_detail(detail),
            gradient: 1.0,
            noisy_depth: None,
        }
    }

    /// The share of the strongest-detail points of the first view whose detail reappears
    /// in views 1-4 cm to either side.
    fn share_repeatable(period_m: f64) -> f64 {
        let (own, detail) = view(0.0, period_m);
        let views: Vec<(Frame, GrayImage)> =
            [-0.04, -0.03, -0.02, -0.01, 0.01, 0.02, 0.03, 0.04].map(|x| view(x, period_m)).into();
        let neighbours: Vec<Neighbour> = views.iter().map(|(f, d)| Neighbour::new(f, d)).collect();
        let (mut strong, mut repeatable) = (0, 0);
        for y in (10..110).step_by(10) {
            for x in 10..150 {
                let value = detail.data[y * detail.width + x];
                if value.abs() < 0.05 {
                    continue;
                }
                let pixel = (2.0 * x as f64 + 0.5, 2.0 * y as f64 + 0.5);
                let point = own.pose * own.intrinsics.unproject(pixel.0, pixel.1, 2.0);
                let sample = sample_at([point.x as f32, point.y as f32, point.z as f32], value);
                strong += 1;
                repeatable += usize::from(reappears(&sample, &neighbours));
            }
        }
        assert!(strong > 100, "{strong} points of strong detail");
        repeatable as f64 / strong as f64
    }

    #[test]
    fn detail_of_stripes_finer_than_the_maps_pixels_does_not_reappear() {
        // A map pixel here covers 2 x 2 / 260 = 1.5 cm of the wall.
        let coarse = share_repeatable(0.12);
        let fine = share_repeatable(0.019);
        assert!(coarse > 0.75, "stripes of 12 cm: {coarse}");
        assert!(fine < 0.5, "stripes of 1.9 cm: {fine}");
        // Far from the captured frames (none of the neighbours sees it) a point counts.
        let (frame, detail) = view(0.0, 0.12);
        let behind = sample_at([0.0, 0.0, -2.0], 0.2);
        assert!(reappears(&behind, &[Neighbour::new(&frame, &detail)]));
    }
}
