//! Novel views of a scene rendered from its own RGB-D training frames.
//!
//! Scene coordinate regression learns what each surface looks like from where the training
//! cameras stood. A query camera a metre or two away sees the same surfaces from another
//! angle and distance, and the head has never seen those features (docs/network.md, "The
//! viewpoint gap"). The training frames' depth says where every pixel lies, so other views
//! can be rendered: a virtual camera is placed within a few metres of a training camera,
//! looking at a surface some frame saw; the training frames that together see most of its
//! view are splatted into it with a depth test, and each grid cell's ground truth is the
//! surface point the nearest splat shows there. Nothing beyond the frames' colour, depth
//! and poses is assumed, so this works on any RGB-D capture, not only synthetic ones.
//!
//! A virtual camera is refused (and another one drawn) when any training frame saw a surface
//! in front of where it would stand, or when too few of its cells show known surface.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand::seq::IndexedRandom;
use rayon::prelude::*;

use super::augment::{Augmentation, AugmentationRanges, symmetric};
use super::coords::{CoordGrid, STRIDE};
use super::frame::{Frame, resized_intrinsics};
use super::sample::{NetworkImage, TrainingSample};
use crate::Error;
use crate::camera::{Intrinsics, level_axes, upright};

/// Nearest depth (metres, along the optical axis) a splat may have.
const NEAR: f64 = 0.1;
/// Largest splat side in pixels: a surface magnified more than this leaves holes rather than
/// smears.
const MAX_SPLAT: f32 = 4.0;
/// Neighbouring depths that differ by more than this fraction lie on different surfaces.
const SAME_SURFACE: f32 = 0.05;
/// A camera counts as behind a seen surface beyond this share of the surface's depth plus
/// [`FREE_SPACE_MARGIN`] metres (depth noise).
const FREE_SPACE_SLACK: f64 = 0.02;
const FREE_SPACE_MARGIN: f64 = 0.05;
/// Up and down reach of a virtual camera, as a share of its horizontal reach.
const VERTICAL_REACH: f64 = 0.1;
/// Largest roll of a virtual camera about its optical axis (radians).
const MAX_ROLL: f64 = 0.1;
/// A splat's pixel takes the depth of the point's tangent plane; where that lies further than
/// this fraction from the point's own depth (a surface seen almost edge-on), the pixel is left
/// undrawn.
const MAX_PLANE_DEVIATION: f32 = 0.1;
/// Passes of hole filling, each one pixel in from every side: holes up to twice this many
/// pixels wide get their neighbours' colour.
const FILL_PASSES: usize = 3;
/// Spacing in pixels of the coarse grid of points that stands for what a frame sees. Coarser
/// than the view's cells, and blind to occlusion: the greedy cover it drives over-counts
/// nothing but may pick a frame more than needed.
const OUTLINE_STRIDE: usize = 12;
/// When choosing the source frames of a view, a frame one metre closer to the virtual camera
/// is worth this many more newly covered grid cells.
const CELLS_PER_METRE: f64 = 2.0;

/// How far virtual cameras stray from the training frames, and how views are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NovelViewConfig {
    /// Largest horizontal distance (metres) of a virtual camera from the training camera it
    /// is drawn about; up or down, a tenth of it. It looks at a surface point that some
    /// training frame saw.
    pub offset: f64,
    /// Most training frames splatted into each view (see [`NovelViews::render`]).
    pub sources: usize,
    /// Least share of grid cells with ground truth for a view to be used.
    pub min_coverage: f64,
}

impl Default for NovelViewConfig {
    /// An offset of 4 m puts virtual cameras a median 1.5 m from the nearest training camera
    /// in the measured room, as far as its test path is (docs/network.md, "Novel views").
    fn default() -> Self {
        NovelViewConfig { offset: 4.0, sources: 8, min_coverage: 0.6 }
    }
}

/// One training frame kept at the views' size.
struct SourceFrame {
    /// Camera-to-world.
    pose: Isometry3<f64>,
    intrinsics: Intrinsics,
    width: usize,
    height: usize,
    /// Metres along the optical axis, NaN where unknown; row-major.
    depth: Vec<f32>,
    /// Interleaved RGB, row-major.
    rgb: Vec<u8>,
    /// World points of a coarse grid of the frame's pixels: where it looks.
    outline: Vec<Point3<f64>>,
}

/// The training frames of a scene, held at network resolution, to render views from.
pub struct NovelViews {
    frames: Vec<SourceFrame>,
    width: usize,
    height: usize,
    config: NovelViewConfig,
    photometric: AugmentationRanges,
    /// The world's up direction, from the training cameras (see [`crate::camera::upright`]).
    up: Vector3<f64>,
}

impl NovelViews {
    /// Loads at most `max_frames` of `frames` (evenly spread) at `width` x `height`, the
    /// network's input size. `photometric` gives the brightness and contrast jitter of the
    /// rendered views.
    pub fn load(
        frames: &[Frame],
        (width, height): (usize, usize),
        max_frames: usize,
        config: NovelViewConfig,
        photometric: AugmentationRanges,
    ) -> Result<NovelViews, Error> {
        if frames.is_empty() || max_frames == 0 {
            return Err(Error::InvalidInput("novel views need at least one training frame".into()));
        }
        if !(config.offset.is_finite() && config.offset >= 0.0) {
            return Err(Error::InvalidInput(format!(
                "the novel views' offset must be a distance in metres, not {}",
                config.offset
            )));
        }
        let count = frames.len().min(max_frames);
        let stride = frames.len() as f64 / count as f64;
        let frames = (0..count)
            .into_par_iter()
            .map(|i| SourceFrame::load(&frames[(i as f64 * stride) as usize], width, height))
            .collect::<Result<Vec<_>, _>>()?;
        let up = frames_up(&frames);
        Ok(NovelViews { frames, width, height, config, photometric, up })
    }

    /// A view from a virtual camera near a random training frame, with brightness and
    /// contrast jitter; `None` when the drawn camera is refused (see the module docs).
    pub fn random(&self, rng: &mut impl Rng) -> Option<TrainingSample> {
        let anchor = &self.frames[rng.random_range(0..self.frames.len())];
        let (reach, up) = (self.config.offset, self.up);
        // A point in the horizontal disc of radius `reach` about the anchor camera, a little
        // up or down.
        let (across, along) = level_axes(&up);
        let (radius, angle) = (reach * rng.random::<f64>().sqrt(), rng.random_range(0.0..TAU));
        let centre = anchor.pose.translation.vector
            + radius * (angle.cos() * across + angle.sin() * along)
            + symmetric(rng, reach * VERTICAL_REACH) * up;
        // Looking at a surface point some training frame saw, upright like a hand-held camera.
        let target = self.frames[rng.random_range(0..self.frames.len())].outline.choose(rng)?;
        let forward = target.coords - centre;
        // Straight up or down has no upright orientation.
        up.cross(&forward).try_normalize(1e-6)?;
        let roll = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), symmetric(rng, MAX_ROLL));
        let pose = Isometry3::from_parts(
            Translation3::from(centre),
            UnitQuaternion::face_towards(&forward, &-up) * roll,
        );
        let mut sample = self.render(&pose, &anchor.intrinsics)?;
        Augmentation::random_photometric(rng, &self.photometric)
            .apply_photometric(&mut sample.image.data);
        Some(sample)
    }

    /// The view of a camera at `pose` (camera-to-world) with `intrinsics` at the views' size,
    /// splatted from the training frames that together see most of it; `None` when the camera
    /// stands behind a surface a training frame saw, or fewer than `min_coverage` of its cells
    /// show known surface.
    pub fn render(&self, pose: &Isometry3<f64>, intrinsics: &Intrinsics) -> Option<TrainingSample> {
        let centre = Point3::from(pose.translation.vector);
        if !self.frames.iter().all(|f| f.sees_free(&centre)) {
            return None;
        }
        let sources = self.sources_for(pose, intrinsics);
        let (width, height) = (self.width, self.height);
        let mut depth = vec![f32::INFINITY; width * height];
        let mut rgb = vec![[0u8; 3]; width * height];
        for &s in &sources {
            self.frames[s].splat(pose, intrinsics, (width, height), &mut depth, &mut rgb);
        }
        let coords = ground_truth(&depth, (width, height), intrinsics, pose);
        let covered = coords.valid.iter().filter(|&&v| v).count();
        if (covered as f64) < self.config.min_coverage * coords.valid.len() as f64 {
            return None;
        }
        let data = fill_holes(&depth, &rgb, (width, height));
        Some(TrainingSample {
            image: NetworkImage { width, height, data, intrinsics: *intrinsics },
            pose: *pose,
            coords,
        })
    }

    /// The source frames of a view, chosen greedily: each time the frame whose coarse points
    /// fall into most grid cells of the view that no chosen frame covers yet (less a little
    /// per metre of distance, so nearer frames win ties), until `sources` frames are chosen or
    /// none adds a cell.
    fn sources_for(&self, pose: &Isometry3<f64>, intrinsics: &Intrinsics) -> Vec<usize> {
        let (cols, rows) = (self.width / STRIDE, self.height / STRIDE);
        let candidates: Vec<(usize, f64, Vec<usize>)> = self
            .frames
            .iter()
            .enumerate()
            .filter_map(|(i, frame)| {
                let mut cells: Vec<usize> = frame
                    .outline
                    .iter()
                    .filter_map(|point| {
                        let local = pose.inverse_transform_point(point);
                        let pixel = intrinsics.project(&local).filter(|_| local.z > NEAR)?;
                        let (x, y) = (pixel.x / STRIDE as f64, pixel.y / STRIDE as f64);
                        let inside = x >= 0.0 && y >= 0.0 && x < cols as f64 && y < rows as f64;
                        inside.then(|| y as usize * cols + x as usize)
                    })
                    .collect();
                cells.sort_unstable();
                cells.dedup();
                let distance = (frame.pose.translation.vector - pose.translation.vector).norm();
                (!cells.is_empty()).then_some((i, distance, cells))
            })
            .collect();
        let mut covered = vec![false; cols * rows];
        let mut chosen = Vec::new();
        while chosen.len() < self.config.sources {
            let best = candidates
                .iter()
                .filter(|(i, _, _)| !chosen.contains(i))
                .map(|(i, distance, cells)| {
                    let gain = cells.iter().filter(|&&c| !covered[c]).count();
                    (gain, gain as f64 - CELLS_PER_METRE * distance, *i, cells)
                })
                .filter(|(gain, ..)| *gain > 0)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let Some((_, _, index, cells)) = best else { break };
            cells.iter().for_each(|&c| covered[c] = true);
            chosen.push(index);
        }
        chosen
    }
}

impl SourceFrame {
    fn load(frame: &Frame, width: usize, height: usize) -> Result<SourceFrame, Error> {
        let color = frame.load_color()?;
        let full = frame.load_depth()?;
        let rgb = image::imageops::resize(
            &color,
            width as u32,
            height as u32,
            image::imageops::FilterType::Triangle,
        )
        .into_raw();
        // Nearest reading, never an average: a blend of two surfaces is neither.
        let (sx, sy) = (full.width as f64 / width as f64, full.height as f64 / height as f64);
        let mut depth = vec![f32::NAN; width * height];
        for y in 0..height {
            for x in 0..width {
                let u = ((x as f64 + 0.5) * sx - 0.5).round() as i64;
                let v = ((y as f64 + 0.5) * sy - 0.5).round() as i64;
                if let Some(d) = full.get(u, v) {
                    depth[y * width + x] = d;
                }
            }
        }
        let intrinsics = resized_intrinsics(
            &frame.intrinsics,
            (frame.width, frame.height),
            (width as u32, height as u32),
        );
        let mut source = SourceFrame {
            pose: frame.pose,
            intrinsics,
            width,
            height,
            depth,
            rgb,
            outline: Vec::new(),
        };
        source.outline = source.coarse_points();
        Ok(source)
    }

    /// World points of the pixels with a reading on a grid of [`OUTLINE_STRIDE`].
    fn coarse_points(&self) -> Vec<Point3<f64>> {
        let offset = OUTLINE_STRIDE / 2;
        let rows = (offset..self.height).step_by(OUTLINE_STRIDE);
        rows.flat_map(|y| (offset..self.width).step_by(OUTLINE_STRIDE).map(move |x| (x, y)))
            .filter_map(|(x, y)| self.point(x, y))
            .map(|p| self.pose * Point3::from(p.cast::<f64>()))
            .collect()
    }

    /// Whether a camera centre at `point` (world) lies in space this frame saw as empty or
    /// did not see; false when the frame saw a surface in front of it.
    fn sees_free(&self, point: &Point3<f64>) -> bool {
        let local = self.pose.inverse_transform_point(point);
        let Some(pixel) = self.intrinsics.project(&local) else { return true };
        let (x, y) = (pixel.x.round() as i64, pixel.y.round() as i64);
        if local.z <= NEAR || x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return true;
        }
        let d = self.depth[y as usize * self.width + x as usize];
        !(d.is_finite() && local.z > d as f64 * (1.0 + FREE_SPACE_SLACK) + FREE_SPACE_MARGIN)
    }

    /// The camera-frame point of pixel (x, y), `None` without a reading.
    fn point(&self, x: usize, y: usize) -> Option<Vector3<f32>> {
        let d = self.depth[y * self.width + x];
        d.is_finite()
            .then(|| self.intrinsics.unproject(x as f64, y as f64, d as f64).coords.cast::<f32>())
    }

    /// The step to a neighbour on the same surface along one image axis: forward if that
    /// neighbour qualifies, else backward (negated, so both point the same way).
    fn tangent(&self, x: usize, y: usize, along_x: bool, p: &Vector3<f32>) -> Option<Vector3<f32>> {
        let neighbour = |forward: bool| -> Option<Vector3<f32>> {
            let (nx, ny) = match (along_x, forward) {
                (true, true) => (x + 1, y),
                (true, false) => (x.checked_sub(1)?, y),
                (false, true) => (x, y + 1),
                (false, false) => (x, y.checked_sub(1)?),
            };
            if nx >= self.width || ny >= self.height {
                return None;
            }
            let q = self.point(nx, ny)?;
            ((q.z - p.z).abs() <= SAME_SURFACE * p.z).then_some(q)
        };
        neighbour(true).map(|q| q - p).or_else(|| neighbour(false).map(|q| p - q))
    }

    /// Draws this frame's points into a view (`depth` and `rgb` of `size`, row-major) as
    /// squares of about the size a source pixel covers there, each pixel at the depth of the
    /// point's tangent plane, nearest surface winning. Points on depth edges (no same-surface
    /// neighbour) and surfaces facing away from the view are skipped.
    fn splat(
        &self,
        pose: &Isometry3<f64>,
        intrinsics: &Intrinsics,
        (width, height): (usize, usize),
        depth: &mut [f32],
        rgb: &mut [[u8; 3]],
    ) {
        let to_view = (pose.inverse() * self.pose).cast::<f32>();
        let view_centre = to_view.inverse_transform_point(&Point3::origin()).coords;
        let k = intrinsics;
        let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
        let magnification = (k.fx / self.intrinsics.fx) as f32;
        for y in 0..self.height {
            for x in 0..self.width {
                let Some(p) = self.point(x, y) else { continue };
                let (Some(tx), Some(ty)) =
                    (self.tangent(x, y, true, &p), self.tangent(x, y, false, &p))
                else {
                    continue;
                };
                // Facing the source camera: -(tx x ty) for x right, y down, z forward.
                let normal = ty.cross(&tx);
                if normal.dot(&(view_centre - p)) <= 0.0 {
                    continue;
                }
                let q = to_view * Point3::from(p);
                if (q.z as f64) < NEAR {
                    continue;
                }
                let normal = to_view.rotation * normal;
                let along = normal.dot(&q.coords);
                let (u, v) = (fx * q.x / q.z + cx, fy * q.y / q.z + cy);
                let side = (magnification * p.z / q.z).round().clamp(1.0, MAX_SPLAT);
                let half = (side - 1.0) / 2.0;
                let (x0, y0) = ((u - half).round() as i64, (v - half).round() as i64);
                let side = side as i64;
                for yy in y0.max(0)..(y0 + side).min(height as i64) {
                    for xx in x0.max(0)..(x0 + side).min(width as i64) {
                        // The depth where this pixel's ray meets the point's tangent plane:
                        // exact on planar surfaces, however slanted.
                        let ray = Vector3::new((xx as f32 - cx) / fx, (yy as f32 - cy) / fy, 1.0);
                        let z = along / normal.dot(&ray);
                        if !(z > 0.0 && (z - q.z).abs() <= MAX_PLANE_DEVIATION * q.z) {
                            continue;
                        }
                        let i = yy as usize * width + xx as usize;
                        if z < depth[i] {
                            depth[i] = z;
                            let j = 3 * (y * self.width + x);
                            rgb[i] = [self.rgb[j], self.rgb[j + 1], self.rgb[j + 2]];
                        }
                    }
                }
            }
        }
    }
}

/// The world's up direction as the frames' cameras show it ([`upright`]).
fn frames_up(frames: &[SourceFrame]) -> Vector3<f64> {
    let rotations: Vec<Matrix3<f64>> =
        frames.iter().map(|f| f.pose.rotation.to_rotation_matrix().into_inner()).collect();
    upright(&rotations)
}

/// Ground truth of a rendered view: each cell centre unprojected at the depth drawn there,
/// so a coordinate projects exactly onto its cell, as for a captured frame.
fn ground_truth(
    depth: &[f32],
    (width, height): (usize, usize),
    intrinsics: &Intrinsics,
    pose: &Isometry3<f64>,
) -> CoordGrid {
    let (cols, rows) = (width / STRIDE, height / STRIDE);
    let mut grid = CoordGrid::empty(cols, rows);
    for y in 0..rows {
        for x in 0..cols {
            let (u, v) = CoordGrid::cell_centre(x, y);
            let z = depth[v as usize * width + u as usize];
            if z.is_finite() {
                let world = pose * intrinsics.unproject(u, v, z as f64);
                grid.set(x, y, [world.x as f32, world.y as f32, world.z as f32]);
            }
        }
    }
    grid
}

/// The network image of a view: drawn pixels as they are, holes up to 2 x [`FILL_PASSES`]
/// pixels wide in their neighbours' mean colour, the middle of larger holes mid-grey (0).
fn fill_holes(depth: &[f32], rgb: &[[u8; 3]], (width, height): (usize, usize)) -> Vec<f32> {
    let mut colour: Vec<Option<[f32; 3]>> =
        depth.iter().zip(rgb).map(|(d, c)| d.is_finite().then(|| c.map(|v| v as f32))).collect();
    for _ in 0..FILL_PASSES {
        let previous = colour.clone();
        for y in 0..height {
            for x in 0..width {
                if previous[y * width + x].is_some() {
                    continue;
                }
                let (mut sum, mut n) = ([0f32; 3], 0);
                for ny in y.saturating_sub(1)..(y + 2).min(height) {
                    for nx in x.saturating_sub(1)..(x + 2).min(width) {
                        if let Some(c) = previous[ny * width + nx] {
                            (0..3).for_each(|ch| sum[ch] += c[ch]);
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    colour[y * width + x] = Some(sum.map(|s| s / n as f32));
                }
            }
        }
    }
    let plane = width * height;
    let mut data = vec![0f32; 3 * plane];
    for (i, c) in colour.iter().enumerate() {
        if let Some(c) = c {
            for ch in 0..3 {
                data[ch * plane + i] = c[ch] / 255.0 * 2.0 - 1.0;
            }
        }
    }
    data
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::DepthMap;
    use crate::synth::{SynthConfig, SyntheticScene};
    use rand::SeedableRng;

    const SIZE: (usize, usize) = (128, 96);

    fn scene() -> SyntheticScene {
        let config = SynthConfig {
            width: SIZE.0,
            height: SIZE.1,
            frames_per_sequence: 40,
            ..SynthConfig::default()
        };
        SyntheticScene::generate(11, &config).unwrap()
    }

    /// Frame `index` of the first sequence, rendered exactly, as a source.
    fn source(scene: &SyntheticScene, index: usize) -> SourceFrame {
        let rendering = scene.render_exact(0, index);
        let mut source = SourceFrame {
            pose: scene.pose(0, index),
            intrinsics: scene.camera.intrinsics,
            width: rendering.width,
            height: rendering.height,
            depth: rendering.depth,
            rgb: rendering.rgb,
            outline: Vec::new(),
        };
        source.outline = source.coarse_points();
        source
    }

    fn views(scene: &SyntheticScene, indices: impl Iterator<Item = usize>) -> NovelViews {
        let frames: Vec<_> = indices.map(|i| source(scene, i)).collect();
        let up = frames_up(&frames);
        NovelViews {
            frames,
            width: SIZE.0,
            height: SIZE.1,
            config: NovelViewConfig::default(),
            photometric: AugmentationRanges::default(),
            up,
        }
    }

    /// The exact ground truth of frame `index`, and how far each of the view's valid cells
    /// lies from it (metres), sorted.
    fn errors(scene: &SyntheticScene, index: usize, view: &TrainingSample) -> Vec<f32> {
        let rendering = scene.render_exact(0, index);
        let depth =
            DepthMap { width: SIZE.0 as u32, height: SIZE.1 as u32, metres: rendering.depth };
        let exact = CoordGrid::from_depth(&depth, &scene.camera.intrinsics, &scene.pose(0, index));
        let mut errors: Vec<f32> = (0..exact.valid.len())
            .filter(|&i| exact.valid[i] && view.coords.valid[i])
            .map(|i| {
                let (a, b) = (exact.coords[i], view.coords.coords[i]);
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
            })
            .collect();
        errors.sort_by(f32::total_cmp);
        errors
    }

    #[test]
    fn the_view_of_a_source_frame_is_that_frame() {
        let scene = scene();
        let novel = views(&scene, 0..40);
        let view = novel.render(&scene.pose(0, 12), &scene.camera.intrinsics).unwrap();
        let errors = errors(&scene, 12, &view);
        let cells = view.coords.valid.len();
        assert!(errors.len() as f64 >= 0.95 * cells as f64, "{} of {cells}", errors.len());
        let q = |f: f64| errors[((errors.len() - 1) as f64 * f) as usize];
        assert!(q(0.95) < 0.01, "90/95/99th percentiles {} {} {}", q(0.9), q(0.95), q(0.99));
    }

    #[test]
    fn a_view_between_source_frames_matches_the_renderer() {
        let scene = scene();
        let target = 20;
        let novel = views(&scene, (0..40).filter(|&i| i != target));
        let view = novel.render(&scene.pose(0, target), &scene.camera.intrinsics).unwrap();
        let errors = errors(&scene, target, &view);
        let (median, p90) = (errors[errors.len() / 2], errors[errors.len() * 9 / 10]);
        assert!(median < 0.02 && p90 < 0.10, "median {median} m, 90th percentile {p90} m");
        // The colours too: mean absolute difference over all pixels, normalised range 2.
        let exact = scene.render_exact(0, target).rgb;
        let plane = SIZE.0 * SIZE.1;
        let mut difference = 0.0;
        for i in 0..plane {
            for ch in 0..3 {
                let truth = exact[3 * i + ch] as f32 / 255.0 * 2.0 - 1.0;
                difference += (view.image.data[ch * plane + i] - truth).abs();
            }
        }
        let mean = difference / (3 * plane) as f32;
        assert!(mean < 0.15, "mean colour difference {mean}");
    }

    #[test]
    fn a_camera_behind_a_seen_surface_is_refused() {
        let scene = scene();
        let novel = views(&scene, 0..40);
        let pose = scene.pose(0, 12);
        let ahead = scene.render_exact(0, 12).depth[SIZE.1 / 2 * SIZE.0 + SIZE.0 / 2] as f64;
        let through = pose * Isometry3::translation(0.0, 0.0, ahead + 0.5);
        assert!(novel.render(&through, &scene.camera.intrinsics).is_none());
    }

    #[test]
    fn random_views_have_ground_truth_that_projects_onto_their_cells() {
        let scene = scene();
        let novel = views(&scene, 0..40);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let samples: Vec<_> = (0..40).filter_map(|_| novel.random(&mut rng)).collect();
        assert!(samples.len() >= 5, "only {} of 40 virtual cameras kept", samples.len());
        // The synthetic rooms' up is +z, found within the paths' slow roll (at most 0.15 rad);
        // the cameras are held upright: the image's x axis level within the roll, its y axis
        // pointing down rather than up.
        assert!(novel.up.z > 0.15f64.cos(), "up {:?}", novel.up);
        for sample in &samples {
            let (right, down) =
                (sample.pose.rotation * Vector3::x(), sample.pose.rotation * Vector3::y());
            assert!(
                right.dot(&novel.up).abs() <= MAX_ROLL.sin() + 1e-9 && down.dot(&novel.up) < 0.0
            );
        }
        for sample in &samples {
            let k = &sample.image.intrinsics;
            for (i, c) in sample.coords.coords.iter().enumerate() {
                if !sample.coords.valid[i] {
                    continue;
                }
                let world = Point3::new(c[0] as f64, c[1] as f64, c[2] as f64);
                let pixel = k.project(&sample.pose.inverse_transform_point(&world)).unwrap();
                let (u, v) =
                    CoordGrid::cell_centre(i % sample.coords.width, i / sample.coords.width);
                assert!((pixel.x - u).abs() < 1e-2 && (pixel.y - v).abs() < 1e-2);
            }
        }
    }
}
