//! Thumbnails of the map seen from many directions, for queries whose network poses are all
//! far off (a camera looking where the capture did not). At each keyframe's position, and at
//! positions across the room's free space ([`free_positions`]), the map
//! is rendered, upright, in every direction of a yaw and pitch grid at 32x24 pixels; a query
//! is shrunk to the same pinhole camera and compared with each by normalized correlation over
//! the pixels both show. The best views are then moved and turned, still on thumbnails,
//! to where their rendered view correlates best ([`climb`]), and become rough starts for
//! [`super::relocalize`]; the verdict still decides.
//!
//! The views are built once per map, on first use: at most 144 per position, 768 bytes
//! each (5.8 MB for base room a3's 7616 views from its keyframes alone).

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::{GrayImage, SceneMap};
use crate::camera::{Intrinsics, level_axes, upright};
use crate::pose::WorldToCamera;

/// The thumbnails' pinhole camera: 56 x 44 deg, about a Kinect's or a phone's main camera.
const WIDTH: usize = 32;
const HEIGHT: usize = 24;
const FOCAL_PX: f64 = 30.0;
/// Directions per keyframe position: yaw all the way round, pitch up and down (down to 60
/// deg: a camera looking at the floor, base room a3's lost frames, 35-53 deg down).
const YAW_STEPS: usize = 24;
const PITCHES_DEG: [f64; 6] = [-60.0, -45.0, -30.0, -15.0, 0.0, 15.0];
/// Map points projected per view (every n-th of the map, at most this many): enough that a
/// floor seen from above fills the thumbnail (at 12 000, a3's floor showed under
/// [`MIN_OVERLAP`] pixels and its views were dropped).
const POINTS_PER_VIEW: usize = 48_000;
/// A pixel shows the surface nearest the camera: points within this factor of its nearest
/// depth are averaged, farther ones are hidden.
const DEPTH_SLACK: f32 = 1.1;
/// Fewest pixels shown by both a view and the query for a comparison (of 768).
const MIN_OVERLAP: usize = 250;
/// Retrieved views closer than this to a better one (metres, degrees) are left out: the same
/// start twice.
const DISTINCT_M: f64 = 0.2;
const DISTINCT_DEG: f64 = 20.0;

/// Where a view of the bank was rendered from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ViewsFrom {
    /// The keyframes' positions.
    Keyframes,
    /// Positions across the room's free space ([`free_positions`]).
    FreeSpace,
}

/// The map rendered from the keyframes' positions and from positions across the room's
/// free space, in every direction of the grid.
#[derive(Debug, Clone)]
pub(crate) struct ViewBank {
    poses: Vec<WorldToCamera>,
    /// Per view, `WIDTH * HEIGHT` brightness values; 0 where no map point is seen.
    pixels: Vec<u8>,
    /// The views from the keyframes' positions come first, this many of them.
    from_keyframes: usize,
}

impl ViewBank {
    /// The most memory the views of a map with `keyframes` keyframes take.
    pub(crate) fn max_bytes(keyframes: usize) -> usize {
        let per_view = WIDTH * HEIGHT + std::mem::size_of::<WorldToCamera>();
        (keyframes + MAX_FREE_POSITIONS) * YAW_STEPS * PITCHES_DEG.len() * per_view
    }

    pub(crate) fn render(map: &SceneMap) -> ViewBank {
        let camera_to_world: Vec<Matrix3<f64>> =
            map.keyframes.iter().map(|k| k.rotation.transpose()).collect();
        let up = upright(&camera_to_world);
        let keyframes: Vec<Vector3<f64>> = map.keyframes.iter().map(|k| k.centre()).collect();
        let (poses, pixels) = rendered(map, &keyframes, up);
        let from_keyframes = poses.len();
        let (free_poses, free_pixels) = rendered(map, &free_positions(map, &keyframes, up), up);
        ViewBank {
            poses: [poses, free_poses].concat(),
            pixels: [pixels, free_pixels].concat(),
            from_keyframes,
        }
    }

    /// Rough poses for `image` (intrinsics `k`): the `count` views that correlate best with
    /// it, each distinct from those before it, each then moved to where its rendered view
    /// correlates best ([`climb`]); best first. Climbs stop where they are once
    /// `out_of_time` says so.
    pub(crate) fn starts(
        &self,
        map: &SceneMap,
        image: &GrayImage,
        k: &Intrinsics,
        from: ViewsFrom,
        count: usize,
        out_of_time: &(dyn Fn() -> bool + Sync),
    ) -> Vec<WorldToCamera> {
        let Some(query) = thumbnail(image, k) else { return Vec::new() };
        let (first, last) = match from {
            ViewsFrom::Keyframes => (0, self.from_keyframes),
            ViewsFrom::FreeSpace => (self.from_keyframes, self.poses.len()),
        };
        let mut scored: Vec<(f64, usize)> = self.pixels
            [first * WIDTH * HEIGHT..last * WIDTH * HEIGHT]
            .par_chunks(WIDTH * HEIGHT)
            .enumerate()
            .filter_map(|(index, view)| {
                masked_correlation(view, &query).map(|c| (c, first + index))
            })
            .collect();
        // Best first; ties keep the bank's order, so the result does not depend on threads.
        scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut chosen: Vec<WorldToCamera> = Vec::new();
        for (_, index) in scored {
            if chosen.len() >= count {
                break;
            }
            let pose = self.poses[index];
            let distinct = |other: &WorldToCamera| {
                let d = other.difference(&pose);
                d.translation_m > DISTINCT_M || d.rotation_deg > DISTINCT_DEG
            };
            if chosen.iter().all(distinct) {
                chosen.push(pose);
            }
        }
        let stride = point_stride(map);
        let mut climbed: Vec<(f64, WorldToCamera)> =
            chosen.par_iter().map(|pose| climb(map, &query, *pose, stride, out_of_time)).collect();
        climbed.sort_by(|a, b| b.0.total_cmp(&a.0));
        climbed.into_iter().map(|(_, pose)| pose).collect()
    }
}

/// Steps of [`climb`]: camera moves (metres) and turns (degrees), coarse to fine.
const CLIMB_STEPS: [(f64, f64); 3] = [(0.2, 4.0), (0.1, 2.0), (0.05, 1.0)];
/// Most moves per step size.
const CLIMB_MOVES: usize = 8;

/// Hill climbing on the thumbnails' correlation from `pose`: at each step size, the best of
/// the moves along and turns about the camera's three axes, while one improves. Its basin
/// is wider than the descent's on single points (a thumbnail pixel averages a surface), so
/// a view from a keyframe's position some decimetres off becomes a start the descent can
/// take. Stops where it is once `out_of_time` says so.
fn climb(
    map: &SceneMap,
    query: &[f32],
    mut pose: WorldToCamera,
    stride: usize,
    out_of_time: &(dyn Fn() -> bool + Sync),
) -> (f64, WorldToCamera) {
    let score = |pose: &WorldToCamera| {
        masked_correlation(&render(map, pose, stride), query).unwrap_or(-1.0)
    };
    let mut best = score(&pose);
    for (move_m, turn_deg) in CLIMB_STEPS {
        let turn = turn_deg.to_radians();
        for _ in 0..CLIMB_MOVES {
            if out_of_time() {
                return (best, pose);
            }
            let neighbours = (0..12).map(|i| {
                let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                let mut step = nalgebra::Vector6::zeros();
                // Turns about x, y, z, then moves along x, y, z (camera frame).
                step[i / 2] = sign * if i < 6 { turn } else { move_m };
                pose.retract(&step)
            });
            let Some((value, next)) = neighbours
                .map(|candidate| (score(&candidate), candidate))
                .max_by(|a, b| a.0.total_cmp(&b.0))
            else {
                break;
            };
            if value <= best {
                break;
            }
            (best, pose) = (value, next);
        }
    }
    (best, pose)
}

/// The map seen from every direction of the grid at each of `positions`, the views that show
/// too little of it left out: their poses and pixels.
fn rendered(
    map: &SceneMap,
    positions: &[Vector3<f64>],
    up: Vector3<f64>,
) -> (Vec<WorldToCamera>, Vec<u8>) {
    let poses: Vec<WorldToCamera> =
        positions.iter().flat_map(|&centre| grid_poses(centre, up)).collect();
    let stride = point_stride(map);
    let views: Vec<Vec<u8>> = poses.par_iter().map(|pose| render(map, pose, stride)).collect();
    poses
        .into_iter()
        .zip(views)
        .filter(|(_, view)| view.iter().filter(|&&p| p > 0).count() >= MIN_OVERLAP)
        .fold((Vec::new(), Vec::new()), |(mut poses, mut pixels), (pose, view)| {
            poses.push(pose);
            pixels.extend(view);
            (poses, pixels)
        })
}

/// Most positions in the map's free space that views are rendered from besides the
/// keyframes' ([`free_positions`]), and the grid's spacing before it is widened to fit.
const MAX_FREE_POSITIONS: usize = 64;
const FREE_STEP_M: f64 = 0.5;
/// A free position is at least this far from every map point (metres).
const CLEARANCE_M: f64 = 0.4;

/// Camera positions across the room besides the keyframes': a level grid at the keyframes'
/// median height, inside the map's extent, clear of its points and not beside a keyframe,
/// widened until at most [`MAX_FREE_POSITIONS`] remain. A test path can run a metre or two
/// from every training camera, looking where none looked (base room a2's lost views 60-66:
/// 1.0-1.8 m from the nearest keyframe, no training frame within 30 deg of their direction,
/// yet from their true poses they align at 0.62-0.74), too far for a view from a keyframe
/// to climb to.
fn free_positions(
    map: &SceneMap,
    keyframes: &[Vector3<f64>],
    up: Vector3<f64>,
) -> Vec<Vector3<f64>> {
    if keyframes.is_empty() || map.points.is_empty() {
        return Vec::new();
    }
    let (across, along) = level_axes(&up);
    let mut heights: Vec<f64> = keyframes.iter().map(|c| c.dot(&up)).collect();
    heights.sort_by(f64::total_cmp);
    let height = heights[heights.len() / 2];
    let points: Vec<Vector3<f64>> =
        map.points.iter().map(|p| Vector3::from(*p).cast::<f64>()).collect();
    // The map's extent in the level plane, its outermost thousandth of points left out (a
    // plain wall holds few points: base room c2's far wall is beyond 99 % of them).
    let extent = |axis: &Vector3<f64>| {
        let mut values: Vec<f64> = points.iter().map(|p| p.dot(axis)).collect();
        values.sort_by(f64::total_cmp);
        let at = |share: f64| values[((values.len() - 1) as f64 * share) as usize];
        (at(0.001) + CLEARANCE_M, at(0.999) - CLEARANCE_M)
    };
    let (a_range, b_range) = (extent(&across), extent(&along));
    let occupied = Occupancy::new(&points, CLEARANCE_M);
    let mut step = FREE_STEP_M;
    loop {
        let mut positions = Vec::new();
        let steps = |(low, high): (f64, f64)| ((high - low) / step).floor().max(-1.0) as i64 + 1;
        for i in 0..steps(a_range) {
            for j in 0..steps(b_range) {
                let centre = across * (a_range.0 + i as f64 * step)
                    + along * (b_range.0 + j as f64 * step)
                    + up * height;
                let beside_keyframe = keyframes.iter().any(|k| (k - centre).norm() < step / 2.0);
                if !beside_keyframe && occupied.clear(&centre) {
                    positions.push(centre);
                }
            }
        }
        if positions.len() <= MAX_FREE_POSITIONS {
            return positions;
        }
        step *= 1.25;
    }
}

/// The map's points binned in cubes of the clearance's size, to ask whether a position is
/// clear of all of them.
struct Occupancy {
    size: f64,
    cells: HashMap<[i64; 3], Vec<Vector3<f64>>>,
}

impl Occupancy {
    fn new(points: &[Vector3<f64>], size: f64) -> Occupancy {
        let mut cells: HashMap<[i64; 3], Vec<Vector3<f64>>> = HashMap::new();
        for point in points {
            cells.entry(Self::cell(point, size)).or_default().push(*point);
        }
        Occupancy { size, cells }
    }

    fn cell(point: &Vector3<f64>, size: f64) -> [i64; 3] {
        [0, 1, 2].map(|axis| (point[axis] / size).floor() as i64)
    }

    /// Whether no point is within the clearance of `centre`.
    fn clear(&self, centre: &Vector3<f64>) -> bool {
        let [x, y, z] = Self::cell(centre, self.size);
        let neighbours = (-1..=1)
            .flat_map(|i| (-1..=1).flat_map(move |j| (-1..=1).map(move |k| [x + i, y + j, z + k])));
        neighbours
            .filter_map(|cell| self.cells.get(&cell))
            .flatten()
            .all(|point| (point - centre).norm() >= self.size)
    }
}

/// Every how many map points a view projects ([`POINTS_PER_VIEW`] at most).
fn point_stride(map: &SceneMap) -> usize {
    map.points.len().div_ceil(POINTS_PER_VIEW).max(1)
}

/// Upright cameras at `centre` looking in every direction of the grid.
fn grid_poses(centre: Vector3<f64>, up: Vector3<f64>) -> impl Iterator<Item = WorldToCamera> {
    let (across, along) = level_axes(&up);
    (0..YAW_STEPS).flat_map(move |yaw| {
        let yaw = yaw as f64 * std::f64::consts::TAU / YAW_STEPS as f64;
        PITCHES_DEG.iter().map(move |pitch| {
            let pitch = pitch.to_radians();
            let forward = (along * yaw.cos() + across * yaw.sin()) * pitch.cos() + up * pitch.sin();
            // Camera axes in the world: x right (level), y down, z forward.
            let right = (-up).cross(&forward).normalize();
            let down = forward.cross(&right);
            let rotation =
                Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
            WorldToCamera { rotation, translation: -(rotation * centre) }
        })
    })
}

/// The thumbnail camera's pixel of a camera-frame point, if in view.
fn pixel_of(p: &Vector3<f64>) -> Option<usize> {
    if p.z <= 0.05 {
        return None;
    }
    let u = (FOCAL_PX * p.x / p.z + (WIDTH as f64 - 1.0) / 2.0).round();
    let v = (FOCAL_PX * p.y / p.z + (HEIGHT as f64 - 1.0) / 2.0).round();
    let inside = (0.0..WIDTH as f64).contains(&u) && (0.0..HEIGHT as f64).contains(&v);
    inside.then(|| v as usize * WIDTH + u as usize)
}

/// The map's brightness seen from `pose`: per pixel the mean of the points on its nearest
/// surface (every `stride`-th point), 1..=255; 0 where none is seen.
fn render(map: &SceneMap, pose: &WorldToCamera, stride: usize) -> Vec<u8> {
    let projected: Vec<(usize, f32, u8)> = map
        .points
        .iter()
        .zip(&map.intensity)
        .step_by(stride)
        .filter_map(|(p, &intensity)| {
            let world = Vector3::from(*p).cast::<f64>();
            let camera = pose.rotation * world + pose.translation;
            pixel_of(&camera).map(|pixel| (pixel, camera.z as f32, intensity))
        })
        .collect();
    let mut nearest = vec![f32::INFINITY; WIDTH * HEIGHT];
    for &(pixel, depth, _) in &projected {
        nearest[pixel] = nearest[pixel].min(depth);
    }
    let mut sums = vec![(0u32, 0u32); WIDTH * HEIGHT];
    for &(pixel, depth, intensity) in &projected {
        if depth <= nearest[pixel] * DEPTH_SLACK {
            sums[pixel].0 += u32::from(intensity);
            sums[pixel].1 += 1;
        }
    }
    sums.iter()
        .map(|&(sum, count)| sum.checked_div(count).map_or(0, |mean| mean.clamp(1, 255) as u8))
        .collect()
}

/// `image` (intrinsics `k`) seen through the thumbnail camera, sampled at each thumbnail pixel's ray; NaN outside the image. `None` for an image
/// too small.
fn thumbnail(image: &GrayImage, k: &Intrinsics) -> Option<Vec<f32>> {
    let scale = FOCAL_PX / k.fx;
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    // Area-averaged to the thumbnail's scale: pixel x there is centred at (x + 0.5) / scale
    // - 0.5 here (as `GrayImage::shrunk` says).
    let (small, scale) =
        if scale < 1.0 { (image.shrunk(scale), scale) } else { (image.clone(), 1.0) };
    if small.width < 2 || small.height < 2 {
        return None;
    }
    let centre = ((WIDTH as f64 - 1.0) / 2.0, (HEIGHT as f64 - 1.0) / 2.0);
    let pixels = (0..WIDTH * HEIGHT)
        .map(|i| {
            let (x, y) = ((i % WIDTH) as f64 - centre.0, (i / WIDTH) as f64 - centre.1);
            // The ray's pixel in the query, then in the shrunk image (centres at +0.5).
            let u = (k.fx * x / FOCAL_PX + k.cx + 0.5) * scale - 0.5;
            let v = (k.fy * y / FOCAL_PX + k.cy + 0.5) * scale - 0.5;
            let inside = u >= 0.0
                && v >= 0.0
                && u < (small.width - 1) as f64
                && v < (small.height - 1) as f64;
            if inside { small.bilinear(u as f32, v as f32) * 255.0 } else { f32::NAN }
        })
        .collect();
    Some(pixels)
}

/// Normalized correlation of a view with the query over the pixels both show; `None` when
/// they share fewer than [`MIN_OVERLAP`] or either is flat there.
fn masked_correlation(view: &[u8], query: &[f32]) -> Option<f64> {
    let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (&a, &b) in view.iter().zip(query) {
        if a == 0 || b.is_nan() {
            continue;
        }
        let (a, b) = (f64::from(a), f64::from(b));
        n += 1;
        sa += a;
        sb += b;
        saa += a * a;
        sbb += b * b;
        sab += a * b;
    }
    if n < MIN_OVERLAP {
        return None;
    }
    let count = n as f64;
    let (va, vb) = (saa - sa * sa / count, sbb - sb * sb / count);
    (va > 1e-6 && vb > 1e-6).then(|| (sab - sa * sb / count) / (va * vb).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The points of a box room's walls, floor and ceiling (6 x 4 x 2.5 m), every 5 cm.
    fn box_room() -> SceneMap {
        let (size, step) = ([6.0f32, 4.0, 2.5], 0.05);
        let mut points = Vec::new();
        for axis in 0..3 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            for i in 0..=(size[u] / step) as usize {
                for j in 0..=(size[v] / step) as usize {
                    for side in [0.0, size[axis]] {
                        let mut p = [0.0; 3];
                        (p[axis], p[u], p[v]) = (side, i as f32 * step, j as f32 * step);
                        points.push(p);
                    }
                }
            }
        }
        let n = points.len();
        SceneMap {
            points,
            intensity: vec![128; n],
            intensity_coarse: Vec::new(),
            detail: vec![128; n],
            detail_repeatable: Vec::new(),
            focal_px: 100.0,
            keyframes: Vec::new(),
            wrong_pose_correlation: None,
            features: Vec::new(),
            views: Default::default(),
        }
    }

    #[test]
    fn free_positions_fill_the_room_clear_of_its_surfaces_and_its_keyframes() {
        let map = box_room();
        let keyframes = [Vector3::new(1.5, 2.0, 1.4), Vector3::new(2.0, 2.0, 1.6)];
        let positions = free_positions(&map, &keyframes, Vector3::z());
        assert!(positions.len() >= 20 && positions.len() <= MAX_FREE_POSITIONS, "{positions:?}");
        for p in &positions {
            let nearest = map
                .points
                .iter()
                .map(|q| (Vector3::from(*q).cast::<f64>() - p).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(nearest >= CLEARANCE_M, "{p:?} is {nearest:.2} m from a wall");
            assert!(keyframes.iter().all(|k| (k - p).norm() >= FREE_STEP_M / 2.0), "{p:?}");
            // At the keyframes' median height (the higher of two).
            assert!((p.z - 1.6).abs() < 1e-9, "{p:?}");
        }
        // The far end of the room, 4 m from both keyframes, has a position within a step.
        let far_end = Vector3::new(5.4, 2.0, 1.6);
        assert!(positions.iter().any(|p| (p - far_end).norm() < FREE_STEP_M), "{positions:?}");
        // No keyframes, no points: none.
        assert!(free_positions(&map, &[], Vector3::z()).is_empty());
    }
}
