//! Depth readings to surface points where the sensor is noisy: a plane fitted to the
//! readings around a pixel ([`surface_depth`]) says how noisy the frame is and where the
//! surface lies to centimetres; the neighbouring frames' readings of the same surface, each
//! with its own noise, then take it to about a centimetre ([`refine_noisy_samples`]).
//! Samples whose estimated noise is under 3 mm ([`CLEAN_NOISE_M`]: every sample of a clean
//! frame) never come here, so their points stay exactly where their own readings put them.

use nalgebra::{Isometry3, Matrix3, Vector3};
use rayon::prelude::*;

use super::Sample;
use super::window::FrameWindow;
use crate::Error;
use crate::camera::Intrinsics;
use crate::dataset::{DepthMap, Frame};

/// What the refinement of a noisy sample needs: its pixel (full resolution) and the
/// frame's sensor noise.
#[derive(Debug, Clone, Copy)]
pub(super) struct NoisyDepth {
    pub pixel: (f64, f64),
    /// The depth from the frame's own readings (the plane's).
    pub depth: f64,
    /// Standard deviation of one reading at 1 m (metres); it grows with depth squared.
    pub noise_at_one_metre: f64,
}

/// Moves every noisy sample of `samples` (one list per frame of `frames`, in capture
/// order) along its ray to the depth its neighbouring frames' readings agree on
/// ([`refined_depth`]). Frames are taken a chunk at a time; the depth maps of a chunk and
/// its neighbours are a window that slides along the capture, each map read once, so memory
/// stays bounded on long captures; chunks without a noisy sample load nothing.
pub(super) fn refine_noisy_samples(
    frames: &[&Frame],
    samples: &mut [Vec<Sample>],
) -> Result<(), Error> {
    let mut window = FrameWindow::new(frames.len(), NEIGHBOURS_EACH_SIDE);
    for start in (0..frames.len()).step_by(CHUNK_FRAMES) {
        let end = (start + CHUNK_FRAMES).min(frames.len());
        if !samples[start..end].iter().flatten().any(|s| s.noisy_depth.is_some()) {
            continue;
        }
        window.cover(start..end, |j| frames[j].load_depth())?;
        let view = |j: usize| DepthView::new(frames[j], window.get(j));
        samples[start..end].par_iter_mut().enumerate().for_each(|(offset, frame_samples)| {
            let i = start + offset;
            let own = view(i);
            let neighbours: Vec<DepthView> = window.neighbours(i).map(view).collect();
            for sample in frame_samples.iter_mut() {
                let Some(noisy) = sample.noisy_depth.take() else { continue };
                // Depths are kept as f32, as the frame's own readings are.
                let z = refined_depth(
                    &own,
                    noisy.pixel,
                    noisy.depth,
                    noisy.noise_at_one_metre,
                    &neighbours,
                ) as f32;
                let (u, v) = noisy.pixel;
                let world = own.camera_to_world * own.intrinsics.unproject(u, v, f64::from(z));
                sample.point = [world.x as f32, world.y as f32, world.z as f32];
            }
        });
    }
    Ok(())
}

/// Training frames on each side (of those a map is sampled from) whose depth readings refine
/// a noisy sample's depth ([`refined_depth`]).
const NEIGHBOURS_EACH_SIDE: usize = 32;

/// Frames whose samples are refined together (in parallel), their window of depth maps
/// moved on between chunks.
const CHUNK_FRAMES: usize = 32;

/// A frame's depth readings with its camera, for refining samples' depths.
#[derive(Clone, Copy)]
struct DepthView<'a> {
    world_to_camera: Isometry3<f64>,
    camera_to_world: Isometry3<f64>,
    intrinsics: Intrinsics,
    depth: &'a DepthMap,
}

impl<'a> DepthView<'a> {
    fn new(frame: &Frame, depth: &'a DepthMap) -> DepthView<'a> {
        DepthView {
            world_to_camera: frame.pose.inverse(),
            camera_to_world: frame.pose,
            intrinsics: frame.intrinsics,
            depth,
        }
    }
}

/// The depth of the surface behind `pixel` of `own`, refined from `initial` with the
/// neighbouring frames' readings of the same surface: each frame's noise is its own, so
/// the mean of hundreds of readings from dozens of frames is off by millimetres where one
/// frame's plane is off by centimetres (a sensor of 1 cm at 1 m: 9 cm per reading at 3 m).
/// The readings of each neighbour in the 3x3 pixels around the point's projection that lie
/// within 3 standard deviations (the sensor's `noise_at_one_metre` times depth squared) of
/// the predicted depth are averaged, unprojected, and their depth in this frame is
/// weighted by how many they are over their variance, with `initial` counted as four
/// readings; twice, the second time around the first's answer.
fn refined_depth(
    own: &DepthView,
    pixel: (f64, f64),
    initial: f64,
    noise_at_one_metre: f64,
    neighbours: &[DepthView],
) -> f64 {
    let variance = |z: f64| (noise_at_one_metre * z * z).powi(2).max(1e-8);
    let ray = own.intrinsics.unproject(pixel.0, pixel.1, 1.0);
    let own_weight = 4.0 / variance(initial);
    let mut z = initial;
    for _ in 0..2 {
        let world = own.camera_to_world * (ray * z);
        let (mut weights, mut sum) = (own_weight, own_weight * initial);
        for n in neighbours {
            let p = n.world_to_camera * world;
            let Some(at) = n.intrinsics.project(&p) else { continue };
            let tolerance = 3.0 * variance(p.z).sqrt() + 0.005;
            let (cu, cv) = (at.x.round() as i64, at.y.round() as i64);
            let (mut count, mut depth, mut u, mut v) = (0.0, 0.0, 0.0, 0.0);
            for dv in -1..=1 {
                for du in -1..=1 {
                    let Some(d) = n.depth.get(cu + du, cv + dv) else { continue };
                    if d > 0.0 && (f64::from(d) - p.z).abs() <= tolerance {
                        count += 1.0;
                        depth += f64::from(d);
                        u += (cu + du) as f64;
                        v += (cv + dv) as f64;
                    }
                }
            }
            if count < 3.0 {
                continue;
            }
            let seen = n.intrinsics.unproject(u / count, v / count, depth / count);
            let along = (own.world_to_camera * (n.camera_to_world * seen)).z;
            let weight = count / variance(depth / count);
            weights += weight;
            sum += weight * along;
        }
        z = sum / weights;
    }
    z
}

/// Half the side of the window of full-resolution depth readings that [`surface_depth`]
/// fits a plane to.
const SURFACE_RADIUS: i64 = 4;

/// Readings whose sensor noise there (the frame's, at the readings' depth) is under this
/// (metres) are clean: a pixel's own four are used as they are. A sensor whose noise is
/// 1 cm at 1 m passes it within about half a metre.
pub(super) const CLEAN_NOISE_M: f32 = 0.003;

/// The surface under a half-resolution pixel: its depth at the pixel's centre and the
/// noise of the readings about it (a standard deviation from their median distance to it,
/// metres, so that the few readings of another surface in the window do not count).
pub(super) struct Surface {
    pub depth: f32,
    pub noise: f32,
}

/// The surface at the centre of half-resolution pixel (x, y), from a plane fitted to the
/// readings around it that lie near `centre` (the median of its own four): depth sensors'
/// noise is mostly independent from pixel to pixel and grows with depth squared, so a
/// single reading 3 m away can be off by decimetres, while a plane through a few dozen of
/// them is off by centimetres. Inverse depth is fitted, which is exactly linear in the
/// pixel coordinates on a plane. `None` with too few readings for a fit.
pub(super) fn surface_depth(depth: &DepthMap, x: usize, y: usize, centre: f32) -> Option<Surface> {
    let (cu, cv) = (2 * x as i64, 2 * y as i64);
    let near = 0.06 * centre + 0.01;
    let mut readings = Vec::with_capacity((4 * SURFACE_RADIUS * SURFACE_RADIUS) as usize);
    for v in cv - SURFACE_RADIUS + 1..=cv + SURFACE_RADIUS {
        for u in cu - SURFACE_RADIUS + 1..=cu + SURFACE_RADIUS {
            if let Some(d) = depth.get(u, v).filter(|d| *d > 0.0 && (d - centre).abs() <= near) {
                // Offsets from the half-resolution pixel's centre, (2x + 0.5, 2y + 0.5).
                readings.push((Vector3::new(1.0, u as f64 - 0.5, v as f64 - 0.5), d));
            }
        }
    }
    if readings.len() < 12 {
        return None;
    }
    let offset = Vector3::new(0.0, cu as f64, cv as f64);
    let (mut normal, mut rhs) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
    for (row, d) in &mut readings {
        *row -= offset;
        normal += *row * row.transpose();
        rhs += *row / f64::from(*d);
    }
    let plane = normal.cholesky()?.solve(&rhs);
    if plane[0] <= 0.0 {
        return None;
    }
    let mut residuals: Vec<f64> = readings
        .iter()
        .map(|(row, d)| (f64::from(*d) - 1.0 / row.dot(&plane).max(1e-6)).abs())
        .collect();
    residuals.sort_by(f64::total_cmp);
    Some(Surface {
        depth: (1.0 / plane[0]) as f32,
        noise: (1.4826 * residuals[residuals.len() / 2]) as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 32 x 32 depth image of a tilted plane about 3 m away, plus noise of `sigma`.
    fn plane(sigma: f32) -> (DepthMap, impl Fn(f64, f64) -> f64) {
        let truth = |u: f64, v: f64| 1.0 / (0.33 + 0.001 * u - 0.0005 * v);
        let mut state = 0x2545_f491_u32;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as f32 / u32::MAX as f32
        };
        let metres = (0..32 * 32)
            .map(|i| {
                let normal: f32 = (0..4).map(|_| uniform()).sum::<f32>() - 2.0;
                truth((i % 32) as f64, (i / 32) as f64) as f32 + sigma * 1.732 * normal
            })
            .collect();
        (DepthMap { width: 32, height: 32, metres }, truth)
    }

    #[test]
    fn a_plane_through_noisy_readings_is_centimetres_off_where_a_reading_is_decimetres() {
        let (depth, truth) = plane(0.09);
        let (mut fitted, mut raw) = (0.0, 0.0);
        for (x, y) in [(4, 4), (6, 9), (10, 5), (11, 11)] {
            let centre = truth(2.0 * x as f64 + 0.5, 2.0 * y as f64 + 0.5);
            // The fit starts from one noisy reading, as a sample's own are.
            let reading = depth.get(2 * x as i64, 2 * y as i64).unwrap();
            let surface = surface_depth(&depth, x, y, reading).unwrap();
            fitted += (f64::from(surface.depth) - centre).abs() / 4.0;
            raw += (f64::from(reading) - centre).abs() / 4.0;
            assert!((surface.noise - 0.09).abs() < 0.03, "noise {}", surface.noise);
        }
        assert!(fitted < 0.03 && fitted < raw / 2.0, "fitted {fitted} m, raw {raw} m");

        let (clean, truth) = plane(0.0);
        let surface = surface_depth(&clean, 7, 7, truth(14.5, 14.5) as f32).unwrap();
        assert!((f64::from(surface.depth) - truth(14.5, 14.5)).abs() < 1e-4);
        assert!(surface.noise < 1e-4);
    }

    #[test]
    fn neighbouring_frames_take_a_noisy_depth_to_a_centimetre() {
        // A wall 3 m ahead, seen by 17 cameras 5 cm apart, each reading with its own noise
        // of 9 cm (a sensor of 1 cm at 1 m).
        let k = Intrinsics { fx: 60.0, fy: 60.0, cx: 32.0, cy: 24.0 };
        let mut state = 0x9e37_79b9_u32;
        let mut normal = move || {
            let mut uniform = || {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                state as f32 / u32::MAX as f32
            };
            ((0..4).map(|_| uniform()).sum::<f32>() - 2.0) * 1.732
        };
        let depths: Vec<DepthMap> = (0..17)
            .map(|_| DepthMap {
                width: 64,
                height: 48,
                metres: (0..64 * 48).map(|_| 3.0 + 0.09 * normal()).collect(),
            })
            .collect();
        let views: Vec<DepthView> = depths
            .iter()
            .enumerate()
            .map(|(i, depth)| {
                let pose = Isometry3::translation(0.05 * (i as f64 - 8.0), 0.0, 0.0);
                DepthView {
                    world_to_camera: pose.inverse(),
                    camera_to_world: pose,
                    intrinsics: k,
                    depth,
                }
            })
            .collect();
        let (own, neighbours) = (&views[8], [&views[..8], &views[9..]].concat());
        let (mut refined, mut raw) = (0.0, 0.0);
        let pixels = [(20, 20), (30, 24), (40, 30), (25, 35), (33, 12), (45, 20)];
        for (u, v) in pixels {
            let reading = f64::from(own.depth.get(u, v).unwrap());
            let depth = refined_depth(own, (u as f64, v as f64), reading, 0.01, &neighbours);
            refined += (depth - 3.0).abs() / pixels.len() as f64;
            raw += (reading - 3.0).abs() / pixels.len() as f64;
        }
        assert!(refined < 0.012 && refined < raw / 4.0, "refined {refined} m, raw {raw} m");
    }

    #[test]
    fn readings_of_another_surface_are_left_out_of_the_plane() {
        let (mut depth, truth) = plane(0.0);
        // Columns 16 and right are a wall 1 m nearer.
        for (i, d) in depth.metres.iter_mut().enumerate() {
            if i % 32 >= 16 {
                *d -= 1.0;
            }
        }
        let centre = truth(14.5, 14.5);
        let surface = surface_depth(&depth, 7, 7, centre as f32).unwrap();
        assert!((f64::from(surface.depth) - centre).abs() < 1e-3, "{}", surface.depth);
        // Too few readings left of a hole.
        depth.metres.iter_mut().for_each(|d| *d = f32::NAN);
        assert!(surface_depth(&depth, 7, 7, centre as f32).is_none());
    }
}
