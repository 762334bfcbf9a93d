//! Direct image alignment of a query against a scene map: the pose (and a brightness gain
//! and offset, for lighting that differs from the capture's) that makes the map's points land
//! on pixels of their own brightness. Levenberg-Marquardt with Huber weights on an image
//! pyramid, coarse to fine; each step's visible points are those nearest the camera in
//! their 4-pixel bin (a z-buffer), so surfaces behind others do not pull.

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{GrayImage, SceneMap, detail_image};
use crate::camera::Intrinsics;
use crate::pose::WorldToCamera;

type Mat8 = SMatrix<f64, 8, 8>;
/// Regions per side for the verdict's spatial check.
const REGIONS: usize = 4;
type Vec8 = SVector<f64, 8>;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignmentOptions {
    /// Pyramid levels; the coarsest is 2^(levels-1) times smaller than the map's scale.
    pub levels: usize,
    /// Most Levenberg-Marquardt iterations per level.
    pub iterations: usize,
    /// Fewest visible map points for an alignment (at the finest level).
    pub min_points: usize,
    /// Before the coarsest level, the start pose is turned about the camera's x and y axes
    /// on a grid of this reach and step (degrees), and the turn whose view correlates best
    /// starts the descent: a solver pose decimetres off shifts the image like a turn of a
    /// few degrees, more than the descent's basin.
    pub search_deg: f64,
    pub search_step_deg: f64,
}

impl Default for AlignmentOptions {
    fn default() -> Self {
        AlignmentOptions {
            levels: 3,
            iterations: 20,
            min_points: 300,
            search_deg: 14.0,
            search_step_deg: 2.0,
        }
    }
}

/// An aligned pose and how well the map agrees with the image there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub pose: WorldToCamera,
    /// How well the map's detail ([`super::detail_image`]) agrees with the image's across
    /// the view: the normalized correlation of the visible points' detail with the image's
    /// in each of 4 x 4 regions, the lower quartile over regions. Near 0 when the pose is
    /// off by more than a pixel or two in some part of the view (a pose that fits one wall
    /// but not the rest), above 0.25 when it is right (docs/network.md, "The scene map").
    pub correlation: f64,
    /// Visible map points at the finest level.
    pub points: usize,
    pub iterations: usize,
}

/// One pyramid level: image, its gradients and intrinsics.
struct Level {
    image: GrayImage,
    gx: GrayImage,
    gy: GrayImage,
    k: Intrinsics,
}

/// Intrinsics of an image resized by `scale` whose pixel x is centred at (x + 0.5) / scale
/// - 0.5 in the original.
fn resized(k: &Intrinsics, scale: f64) -> Intrinsics {
    Intrinsics {
        fx: k.fx * scale,
        fy: k.fy * scale,
        cx: (k.cx + 0.5) * scale - 0.5,
        cy: (k.cy + 0.5) * scale - 0.5,
    }
}

fn pyramid(image: &GrayImage, k: &Intrinsics, focal_px: f64, levels: usize) -> Vec<Level> {
    let scale = focal_px / k.fx;
    let (mut image, mut k) =
        if scale < 0.95 { (image.shrunk(scale), resized(k, scale)) } else { (image.clone(), *k) };
    let mut out = Vec::with_capacity(levels);
    for level in 0..levels {
        if level > 0 {
            if image.width < 16 || image.height < 16 {
                break;
            }
            image = image.blurred(1.0).half();
            k = resized(&k, 0.5);
        }
        let (gx, gy) = image.sobel();
        out.push(Level { image: image.clone(), gx, gy, k });
    }
    out
}

/// Sums over the visible points at one pose.
struct Sums {
    points: usize,
    cost: f64,
    hessian: Mat8,
    gradient: Vec8,
    /// Brightness pairs (image, map) for the correlation and the brightness fit.
    pairs: Vec<(f64, f64)>,
    /// The visible points: index and pixel.
    visible: Vec<(usize, f32, f32)>,
}

/// Projects the map (every `stride`-th point) at `pose` and collects the visible points'
/// brightness pairs; with `huber` (a Huber threshold), also the robust normal equations of
/// the residual image(u) - (gain * map + offset).
fn evaluate(
    map: &SceneMap,
    level: &Level,
    pose: &WorldToCamera,
    brightness: (f64, f64),
    huber: Option<f64>,
    stride: usize,
) -> Sums {
    const BIN: f64 = 4.0;
    let (w, h) = (level.image.width, level.image.height);
    let k = level.k;
    let (bins_x, bins_y) = ((w as f64 / BIN) as usize + 1, (h as f64 / BIN) as usize + 1);
    let mut nearest = vec![f64::INFINITY; bins_x * bins_y];
    let mut projected = Vec::new();
    for (index, p) in map.points.iter().enumerate().step_by(stride) {
        let c =
            pose.rotation * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + pose.translation;
        if c.z < 0.1 {
            continue;
        }
        let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
        if u < 1.0 || v < 1.0 || u >= (w - 2) as f64 || v >= (h - 2) as f64 {
            continue;
        }
        let bin = (v / BIN) as usize * bins_x + (u / BIN) as usize;
        nearest[bin] = nearest[bin].min(c.z);
        projected.push((index, bin, u, v, c));
    }
    let (gain, offset) = brightness;
    let mut sums = Sums {
        points: 0,
        cost: 0.0,
        hessian: Mat8::zeros(),
        gradient: Vec8::zeros(),
        pairs: Vec::new(),
        visible: Vec::new(),
    };
    for (index, bin, u, v, c) in projected {
        if c.z > nearest[bin] * 1.03 + 0.02 {
            continue;
        }
        let (uf, vf) = (u as f32, v as f32);
        let observed = f64::from(level.image.bilinear(uf, vf));
        let expected = f64::from(map.intensity[index]) / 255.0;
        sums.points += 1;
        sums.pairs.push((observed, expected));
        sums.visible.push((index, uf, vf));
        let Some(huber) = huber else { continue };
        let r = observed - (gain * expected + offset);
        let (dx, dy) = (f64::from(level.gx.bilinear(uf, vf)), f64::from(level.gy.bilinear(uf, vf)));
        // d(image)/d(camera point), then the left perturbation [translation, rotation]:
        // d(camera point) = v + w x c, so d/dw = c x d/dc.
        let iz = 1.0 / c.z;
        let d_camera = Vector3::new(
            dx * k.fx * iz,
            dy * k.fy * iz,
            -(dx * k.fx * c.x + dy * k.fy * c.y) * iz * iz,
        );
        let d_rotation = c.cross(&d_camera);
        let jacobian = Vec8::from_column_slice(&[
            d_camera.x,
            d_camera.y,
            d_camera.z,
            d_rotation.x,
            d_rotation.y,
            d_rotation.z,
            -expected,
            -1.0,
        ]);
        let a = r.abs();
        let (weight, cost) =
            if a <= huber { (1.0, 0.5 * r * r) } else { (huber / a, huber * (a - 0.5 * huber)) };
        sums.cost += cost;
        sums.hessian += weight * jacobian * jacobian.transpose();
        sums.gradient += weight * r * jacobian;
    }
    sums
}

/// Least-squares gain and offset mapping map brightness to image brightness.
fn fit_brightness(pairs: &[(f64, f64)]) -> (f64, f64) {
    let n = pairs.len() as f64;
    let (mi, mm) = pairs.iter().fold((0.0, 0.0), |(a, b), (i, m)| (a + i, b + m));
    let (mi, mm) = (mi / n, mm / n);
    let (cov, var) = pairs
        .iter()
        .fold((0.0, 0.0), |(c, v), (i, m)| (c + (i - mi) * (m - mm), v + (m - mm).powi(2)));
    let gain = if var > 1e-12 { cov / var } else { 1.0 };
    (gain, mi - gain * mm)
}

/// The lower quartile over image regions of the correlation between the visible map points'
/// detail and the image's (regions with fewer than 30 points are left out).
fn region_correlation(map: &SceneMap, image: &GrayImage, visible: &[(usize, f32, f32)]) -> f64 {
    let detail = detail_image(image);
    let (w, h) = (image.width as f32, image.height as f32);
    let mut regions = vec![Vec::new(); REGIONS * REGIONS];
    for &(i, u, v) in visible {
        let expected = (f64::from(map.detail[i]) - 128.0) / 254.0;
        let row = ((v / h * REGIONS as f32) as usize).min(REGIONS - 1);
        let column = ((u / w * REGIONS as f32) as usize).min(REGIONS - 1);
        regions[row * REGIONS + column].push((f64::from(detail.bilinear(u, v)), expected));
    }
    let mut by_region: Vec<f64> =
        regions.iter().filter(|r| r.len() >= 30).map(|r| correlation(r)).collect();
    by_region.sort_by(f64::total_cmp);
    by_region.get(by_region.len() / 4).copied().unwrap_or(0.0)
}

/// Pearson correlation of the pairs (0 when either side is constant).
fn correlation(pairs: &[(f64, f64)]) -> f64 {
    let n = pairs.len() as f64;
    let (mi, mm) = pairs.iter().fold((0.0, 0.0), |(a, b), (i, m)| (a + i, b + m));
    let (mi, mm) = (mi / n, mm / n);
    let (mut c, mut vi, mut vm) = (0.0, 0.0, 0.0);
    for (i, m) in pairs {
        c += (i - mi) * (m - mm);
        vi += (i - mi).powi(2);
        vm += (m - mm).powi(2);
    }
    if vi > 1e-12 && vm > 1e-12 { c / (vi * vm).sqrt() } else { 0.0 }
}

/// The median absolute residual of the pairs under a brightness model.
fn median_abs_residual(pairs: &[(f64, f64)], (gain, offset): (f64, f64)) -> f64 {
    let mut r: Vec<f64> = pairs.iter().map(|(i, m)| (i - gain * m - offset).abs()).collect();
    crate::pose::metrics::median(&mut r)
}

fn updated(pose: &WorldToCamera, step: &Vec8) -> WorldToCamera {
    let rotation = Rotation3::new(Vector3::new(step[3], step[4], step[5])).into_inner();
    let translation = Vector3::new(step[0], step[1], step[2]);
    let r: Matrix3<f64> = rotation * pose.rotation;
    WorldToCamera { rotation: r, translation: rotation * pose.translation + translation }
}

/// The turn of `pose` about its camera's x and y axes (see [`AlignmentOptions::search_deg`])
/// whose view of every 4th map point correlates best with `level`.
fn search_turn(
    map: &SceneMap,
    level: &Level,
    pose: &WorldToCamera,
    options: &AlignmentOptions,
    min_points: usize,
) -> WorldToCamera {
    let steps = if options.search_step_deg > 0.0 {
        (options.search_deg / options.search_step_deg).floor().max(0.0) as i64
    } else {
        0
    };
    let step = options.search_step_deg.to_radians();
    let turns: Vec<WorldToCamera> = (-steps..=steps)
        .flat_map(|i| (-steps..=steps).map(move |j| (i, j)))
        .map(|(i, j)| {
            let turn = Rotation3::new(Vector3::new(i as f64 * step, j as f64 * step, 0.0));
            WorldToCamera {
                rotation: turn.matrix() * pose.rotation,
                translation: turn * pose.translation,
            }
        })
        .collect();
    let scored: Vec<(f64, usize)> = turns
        .par_iter()
        .enumerate()
        .map(|(index, turn)| {
            let sums = evaluate(map, level, turn, (1.0, 0.0), None, 4);
            let score = if sums.points * 4 >= min_points { correlation(&sums.pairs) } else { -1.0 };
            (score, index)
        })
        .collect();
    // Ties (and the untouched pose among equals) resolve to the earliest turn.
    let best = scored.iter().fold((f64::NEG_INFINITY, 0), |b, &s| if s.0 > b.0 { s } else { b });
    if best.0 > f64::NEG_INFINITY { turns[best.1] } else { *pose }
}

/// Aligns `image` (intrinsics `k`) to `map` starting at `start`; `None` when too few map
/// points are visible to judge.
pub fn align(
    map: &SceneMap,
    image: &GrayImage,
    k: &Intrinsics,
    start: &WorldToCamera,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let levels = pyramid(image, k, f64::from(map.focal_px), options.levels.max(1));
    let mut pose = *start;
    let mut iterations = 0;
    for (depth, level) in levels.iter().enumerate().rev() {
        let min_points = (options.min_points >> (2 * depth)).max(20);
        if depth + 1 == levels.len() {
            pose = search_turn(map, level, &pose, options, min_points);
        }
        let probe = evaluate(map, level, &pose, (1.0, 0.0), None, 1);
        if probe.points < min_points {
            return None;
        }
        let mut brightness = fit_brightness(&probe.pairs);
        let huber = (1.345 * 1.4826 * median_abs_residual(&probe.pairs, brightness)).max(1e-4);
        let mut current = evaluate(map, level, &pose, brightness, Some(huber), 1);
        let mut damping = 1e-3;
        for _ in 0..options.iterations {
            iterations += 1;
            let n = current.points.max(1) as f64;
            let mut system = current.hessian;
            for i in 0..8 {
                system[(i, i)] += damping * current.hessian[(i, i)] + 1e-9;
            }
            let Some(step) = system.cholesky().map(|c| -c.solve(&current.gradient)) else {
                break;
            };
            let candidate = updated(&pose, &step);
            let gains = (brightness.0 + step[6], brightness.1 + step[7]);
            let next = evaluate(map, level, &candidate, gains, Some(huber), 1);
            if next.points >= min_points && next.cost / (next.points as f64) < current.cost / n {
                pose = candidate;
                brightness = gains;
                current = next;
                damping = (damping / 3.0).max(1e-7);
                if step.fixed_rows::<6>(0).norm() < 1e-6 {
                    break;
                }
            } else {
                damping *= 4.0;
                if damping > 1e4 {
                    break;
                }
            }
        }
    }
    let finest = evaluate(map, &levels[0], &pose, (1.0, 0.0), None, 1);
    (finest.points >= options.min_points).then(|| Alignment {
        pose,
        correlation: region_correlation(map, &levels[0].image, &finest.visible),
        points: finest.points,
        iterations,
    })
}
