//! Corner features with binary descriptors, matched from a query to the map's to give a
//! pose where the network's are all far off: a camera that looks where the capture did
//! not, whose network coordinates are metres off and whose view no thumbnail of the map
//! ranks high, still shares corners with the training frames (docs/scene-map.md,
//! "Features").
//!
//! ORB's recipe, our own code: FAST-9 corners on a pyramid of scale step 1.2, the strongest
//! of each level by Harris response after non-maximum suppression, each oriented by its
//! patch's intensity centroid and described by 256 brightness comparisons of a smoothed
//! patch, turned with it (steered BRIEF; the comparison pattern is our own, drawn once from
//! a fixed seed).

use std::borrow::Cow;
use std::sync::LazyLock;

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use super::align::resized;
use super::{GrayImage, MapFeature, SceneMap};
use crate::camera::Intrinsics;
use crate::pose::{Correspondences, RansacOptions, WorldToCamera, solve_pose};

/// 256 bits of brightness comparisons.
pub type Descriptor = [u64; 4];

/// A corner found in an image, at the image's own scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Pixel (x right, y down; pixel x centred at x).
    pub x: f32,
    pub y: f32,
    pub descriptor: Descriptor,
}

const LEVELS: usize = 6;
const SCALE_STEP: f64 = 1.2;
/// How much brighter or darker than the centre (brightness in 0..1) nine contiguous pixels
/// of the circle must be.
const FAST_THRESHOLD: f32 = 10.0 / 255.0;
/// The circle of radius 3 that FAST tests, in order around it.
const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (3, 0),
    (3, 1),
    (2, 2),
    (1, 3),
    (0, 3),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];
/// Radius of the patch that orients and describes a corner (pixels of its level): small,
/// for images of 320x240.
const PATCH_RADIUS: i32 = 7;
/// Pixels at the edge of a level where no corner is taken: the patch must fit.
const BORDER: usize = PATCH_RADIUS as usize + 1;
/// Half the Harris window (7x7).
const HARRIS_RADIUS: i32 = 3;
const HARRIS_K: f32 = 0.04;
/// The blur before the comparisons (BRIEF's smoothing).
const SMOOTHING_SIGMA: f32 = 2.0;

/// The comparisons: pairs of patch offsets, drawn from an isotropic Gaussian of a fifth of
/// the patch's width (BRIEF's best pattern) within its radius, from a fixed seed.
static PATTERN: LazyLock<[[(f32, f32); 2]; 256]> = LazyLock::new(|| {
    let mut state = 0x0f71_2023_u64;
    let mut uniform = move || {
        // splitmix64
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let sigma = f64::from(2 * PATCH_RADIUS + 1) / 5.0;
    let radius = f64::from(PATCH_RADIUS);
    let mut offset = || loop {
        // Box-Muller, one pair of normals at a time.
        let (a, b) = (uniform().max(1e-12), uniform());
        let r = sigma * (-2.0 * a.ln()).sqrt();
        let (x, y) = (r * (std::f64::consts::TAU * b).cos(), r * (std::f64::consts::TAU * b).sin());
        if x * x + y * y <= radius * radius {
            return (x as f32, y as f32);
        }
    };
    std::array::from_fn(|_| [offset(), offset()])
});

/// The strongest corners of `image`, at most `max` over all levels (each level its share,
/// in proportion to its area), with their descriptors; in a deterministic order.
pub fn detect(image: &GrayImage, max: usize) -> Vec<Keypoint> {
    let shrink = 1.0 / SCALE_STEP;
    let share = (1.0 - shrink) / (1.0 - shrink.powi(LEVELS as i32));
    (0..LEVELS)
        .into_par_iter()
        .map(|level| {
            let quota = (max as f64 * share * shrink.powi(level as i32)).round() as usize;
            let scale = shrink.powi(level as i32);
            let image =
                if level == 0 { Cow::Borrowed(image) } else { Cow::Owned(image.shrunk(scale)) };
            detect_on_level(&image, quota)
                .into_iter()
                .map(|mut keypoint| {
                    // Level pixel x is centred at (x + 0.5) / scale - 0.5 in the image.
                    keypoint.x = ((f64::from(keypoint.x) + 0.5) / scale - 0.5) as f32;
                    keypoint.y = ((f64::from(keypoint.y) + 0.5) / scale - 0.5) as f32;
                    keypoint
                })
                .collect::<Vec<_>>()
        })
        .flatten()
        .collect()
}

/// The `quota` strongest corners of one pyramid level, at its own pixels.
fn detect_on_level(image: &GrayImage, quota: usize) -> Vec<Keypoint> {
    let (w, h) = (image.width, image.height);
    if quota == 0 || w <= 2 * BORDER || h <= 2 * BORDER {
        return Vec::new();
    }
    let mut response = vec![f32::NEG_INFINITY; w * h];
    for y in BORDER..h - BORDER {
        for x in BORDER..w - BORDER {
            if is_corner(image, x, y) {
                response[y * w + x] = harris(image, x, y);
            }
        }
    }
    let mut corners: Vec<(f32, usize, usize)> = Vec::new();
    for y in BORDER..h - BORDER {
        for x in BORDER..w - BORDER {
            let r = response[y * w + x];
            // Non-maximum suppression over the 3x3 neighbourhood (ties: the first in
            // row order wins).
            let strongest = r.is_finite()
                && (0..9).all(|n| {
                    let (xx, yy) = (x + n % 3 - 1, y + n / 3 - 1);
                    let other = response[yy * w + xx];
                    other < r || (other == r && (yy, xx) >= (y, x))
                });
            if strongest {
                corners.push((r, x, y));
            }
        }
    }
    corners.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.2, a.1).cmp(&(b.2, b.1))));
    corners.truncate(quota);
    let smoothed = image.blurred(SMOOTHING_SIGMA);
    corners
        .into_iter()
        .map(|(_, x, y)| {
            let angle = orientation(image, x, y);
            Keypoint { x: x as f32, y: y as f32, descriptor: describe(&smoothed, x, y, angle) }
        })
        .collect()
}

fn pixel(image: &GrayImage, x: usize, y: usize, dx: i32, dy: i32) -> f32 {
    image.data
        [(y as i64 + i64::from(dy)) as usize * image.width + (x as i64 + i64::from(dx)) as usize]
}

/// FAST-9: nine contiguous pixels of the circle all brighter, or all darker, than the
/// centre by the threshold.
fn is_corner(image: &GrayImage, x: usize, y: usize) -> bool {
    let centre = pixel(image, x, y, 0, 0);
    let (mut brighter, mut darker) = (0u32, 0u32);
    for (i, &(dx, dy)) in CIRCLE.iter().enumerate() {
        let value = pixel(image, x, y, dx, dy);
        if value > centre + FAST_THRESHOLD {
            brighter |= 1 << i;
        } else if value < centre - FAST_THRESHOLD {
            darker |= 1 << i;
        }
    }
    has_run_of_nine(brighter) || has_run_of_nine(darker)
}

/// Whether the 16-bit circular mask has nine set bits in a row.
fn has_run_of_nine(mask: u32) -> bool {
    let doubled = mask | (mask << 16);
    let mut run = doubled;
    for shift in 1..9 {
        run &= doubled >> shift;
    }
    run != 0
}

/// Harris corner response over a 7x7 window of central-difference gradients.
fn harris(image: &GrayImage, x: usize, y: usize) -> f32 {
    let (mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0);
    for dy in -HARRIS_RADIUS..=HARRIS_RADIUS {
        for dx in -HARRIS_RADIUS..=HARRIS_RADIUS {
            let gx = 0.5 * (pixel(image, x, y, dx + 1, dy) - pixel(image, x, y, dx - 1, dy));
            let gy = 0.5 * (pixel(image, x, y, dx, dy + 1) - pixel(image, x, y, dx, dy - 1));
            xx += gx * gx;
            yy += gy * gy;
            xy += gx * gy;
        }
    }
    xx * yy - xy * xy - HARRIS_K * (xx + yy) * (xx + yy)
}

/// The direction from the corner to its patch's intensity centroid (radians).
fn orientation(image: &GrayImage, x: usize, y: usize) -> f32 {
    let (mut m10, mut m01) = (0.0, 0.0);
    for dy in -PATCH_RADIUS..=PATCH_RADIUS {
        for dx in -PATCH_RADIUS..=PATCH_RADIUS {
            if dx * dx + dy * dy <= PATCH_RADIUS * PATCH_RADIUS {
                let value = pixel(image, x, y, dx, dy);
                m10 += dx as f32 * value;
                m01 += dy as f32 * value;
            }
        }
    }
    m01.atan2(m10)
}

/// The 256 comparisons of the smoothed patch at (x, y), the pattern turned by `angle`.
fn describe(smoothed: &GrayImage, x: usize, y: usize, angle: f32) -> Descriptor {
    let (sin, cos) = angle.sin_cos();
    // Turned offsets stay within the patch's radius (rounding adds at most one pixel, which
    // the border allows).
    let at = |(px, py): (f32, f32)| {
        let dx = (cos * px - sin * py).round() as i32;
        let dy = (sin * px + cos * py).round() as i32;
        pixel(smoothed, x, y, dx, dy)
    };
    let mut descriptor = [0u64; 4];
    for (bit, [a, b]) in PATTERN.iter().enumerate() {
        if at(*a) < at(*b) {
            descriptor[bit / 64] |= 1 << (bit % 64);
        }
    }
    descriptor
}

/// Bits that differ between two descriptors.
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

/// A query corner's match among the map's `features`: the nearest by Hamming distance (ties
/// by index) as (distance, index), and whether it is distinctive, nearer than
/// [`DISTINCTIVE_RATIO`] times any feature elsewhere (farther than [`ELSEWHERE_M`]). `None`
/// when there are no features. `descriptors` are the features' own, contiguous for the one
/// pass that reads them all.
fn nearest_feature(
    descriptor: &Descriptor,
    descriptors: &[Descriptor],
    features: &[MapFeature],
) -> Option<(u32, usize, bool)> {
    // One pass over the descriptors; the rest runs over their distances.
    let distances: Vec<u32> = descriptors.iter().map(|d| hamming(descriptor, d)).collect();
    let (distance, matched) = distances.iter().copied().zip(0..).min()?;
    let at = Vector3::from(features[matched].point);
    let nearly_as_near = |d: u32| f64::from(distance) >= DISTINCTIVE_RATIO * f64::from(d);
    let elsewhere = |f: &MapFeature| (Vector3::from(f.point) - at).norm() > ELSEWHERE_M;
    let distinctive =
        !distances.iter().zip(features).any(|(&d, f)| nearly_as_near(d) && elsewhere(f));
    Some((distance, matched, distinctive))
}

/// Corners a query is described by (at the map's feature scale).
const QUERY_FEATURES: usize = 500;
/// The most bits a match may differ by (of 256).
const MAX_MATCH_DISTANCE: u32 = 50;
/// Fewest RANSAC inliers for a matched pose to be a start.
const MIN_MATCHED_INLIERS: usize = 15;
/// Most RANSAC iterations for a matched pose. A view the capture saw from elsewhere has few
/// right matches among its 500 (15-30, 3-6 %), so that a sample of three right ones takes
/// thousands of draws: with 2000, the best-supported pose was often metres off while the
/// truth's matches outnumbered its inliers (docs/scene-map.md, "Features").
const MATCHED_POSE_ITERATIONS: usize = 20_000;

/// A query's corners matched to the map's features, at the scale the features were
/// detected at (the image shrunk to it where its focal length is longer).
#[derive(Debug, Clone)]
pub struct FeatureMatches {
    /// Each match's corner pixel, at the features' scale.
    pixels: Vec<[f64; 2]>,
    /// Each match's map feature.
    points: Vec<[f64; 3]>,
    /// Whether each match is distinctive: its corner's descriptor is nearer its feature's
    /// than [`DISTINCTIVE_RATIO`] times that of any feature elsewhere (farther than
    /// [`ELSEWHERE_M`]; the same corner seen from other frames is not another candidate).
    distinctive: Vec<bool>,
    /// The query's intrinsics at the features' scale.
    k: Intrinsics,
}

impl FeatureMatches {
    /// The corners of `image` (intrinsics `k`) matched to the features of `map`; none where
    /// the map has no features.
    pub fn new(map: &SceneMap, image: &GrayImage, k: &Intrinsics) -> FeatureMatches {
        if map.features.is_empty() {
            return FeatureMatches {
                pixels: Vec::new(),
                points: Vec::new(),
                distinctive: Vec::new(),
                k: *k,
            };
        }
        let scale = f64::from(map.feature_focal_px()) / k.fx;
        let (image, k) = if scale < 1.0 {
            (Cow::Owned(image.shrunk(scale)), resized(k, scale))
        } else {
            (Cow::Borrowed(image), *k)
        };
        let keypoints = detect(&image, QUERY_FEATURES);
        let descriptors: Vec<Descriptor> = map.features.iter().map(|f| f.descriptor).collect();
        // (corner, feature, distinctive) for each corner whose nearest feature is near enough.
        let matches: Vec<(usize, usize, bool)> = keypoints
            .par_iter()
            .enumerate()
            .filter_map(|(i, keypoint)| {
                let (distance, j, distinctive) =
                    nearest_feature(&keypoint.descriptor, &descriptors, &map.features)?;
                (distance <= MAX_MATCH_DISTANCE).then_some((i, j, distinctive))
            })
            .collect();
        FeatureMatches {
            distinctive: matches.iter().map(|&(.., distinctive)| distinctive).collect(),
            pixels: matches
                .iter()
                .map(|&(i, ..)| [f64::from(keypoints[i].x), f64::from(keypoints[i].y)])
                .collect(),
            points: matches.iter().map(|&(_, j, _)| map.features[j].point.map(f64::from)).collect(),
            k,
        }
    }

    /// Distinctive matches of `points` seen at `pose`: each projected to its own pixel.
    #[cfg(test)]
    pub(super) fn seen_at(pose: &WorldToCamera, points: &[[f64; 3]], k: &Intrinsics) -> Self {
        let pixel = |point: &[f64; 3]| {
            let projected = projected(pose, point, k).expect("in front of the camera");
            [projected.x, projected.y]
        };
        FeatureMatches {
            pixels: points.iter().map(pixel).collect(),
            points: points.to_vec(),
            distinctive: vec![true; points.len()],
            k: *k,
        }
    }

    /// RANSAC-PnP on the matches: a start for [`super::relocalize`], not an answer (the
    /// alignment refines it and the verdict judges it). `None` when too few matches agree
    /// on a pose.
    pub fn pose(&self) -> Option<WorldToCamera> {
        if self.pixels.len() < MIN_MATCHED_INLIERS {
            return None;
        }
        let input =
            Correspondences { pixels: &self.pixels, points: &self.points, uncertainties: None };
        let options = RansacOptions {
            inlier_threshold_px: AGREEMENT_PX,
            use_uncertainties: false,
            max_iterations: MATCHED_POSE_ITERATIONS,
            ..RansacOptions::default()
        };
        // Degenerate matches (all on one line, say) are no pose, not an error of the query.
        let estimate = solve_pose(&input, &self.k, &options).ok()?;
        (estimate.inliers >= MIN_MATCHED_INLIERS).then_some(estimate.candidate).flatten()
    }

    /// How many distinctive matches `pose` projects within [`AGREEMENT_PX`] of their
    /// corners: evidence for a pose that is independent of the brightness the verdict
    /// correlates. Only distinctive ones: a corner of a repeated object (a row of equal
    /// shelves) matches whichever copy the capture saw most like the query, and would
    /// vouch for that copy.
    pub fn agreeing(&self, pose: &WorldToCamera) -> usize {
        self.pixels
            .iter()
            .zip(&self.points)
            .zip(&self.distinctive)
            .filter(|(_, distinctive)| **distinctive)
            .filter(|((pixel, point), _)| {
                projected(pose, point, &self.k).is_some_and(|projected| {
                    (projected.x - pixel[0]).hypot(projected.y - pixel[1]) <= AGREEMENT_PX
                })
            })
            .count()
    }

    /// Whether the matched corners speak against `pose`: their own pose `matched` (from
    /// [`FeatureMatches::pose`], which the caller keeps for the search) is distinct from it
    /// (`distinct`), at least `corners` of them agree with `matched`, and at most a third as
    /// many with `pose`.
    pub fn contradict(
        &self,
        matched: &WorldToCamera,
        pose: &WorldToCamera,
        corners: usize,
        distinct: impl Fn(&WorldToCamera, &WorldToCamera) -> bool,
    ) -> bool {
        let theirs = self.agreeing(matched);
        distinct(matched, pose) && theirs >= corners && 3 * self.agreeing(pose) <= theirs
    }
}

/// The pixel where a camera at `pose` with intrinsics `k` sees world `point`; `None`
/// behind it.
fn projected(pose: &WorldToCamera, point: &[f64; 3], k: &Intrinsics) -> Option<Point2<f64>> {
    let camera = pose.rotation * Vector3::from(*point) + pose.translation;
    k.project(&Point3::from(camera))
}

/// How far (pixels at the features' scale) a match may project from its corner and agree
/// with a pose.
const AGREEMENT_PX: f64 = 4.0;
/// A match is distinctive when its descriptor distance is under this share of the nearest
/// feature's elsewhere (Lowe's ratio test).
const DISTINCTIVE_RATIO: f64 = 0.8;
/// Features farther than this (metres) from a match's feature are elsewhere.
const ELSEWHERE_M: f32 = 0.1;

#[cfg(test)]
mod tests {
    use super::*;

    /// Blobs of random brightness on a grey ground, smooth enough to have corners at every
    /// scale; `shift` moves the content right by whole pixels.
    fn texture(width: usize, height: usize, shift: usize) -> GrayImage {
        let mut data = vec![0.5; width * height];
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as f32 / (1u64 << 31) as f32
        };
        for _ in 0..120 {
            let (cx, cy) = (next() * width as f32, next() * height as f32);
            let (half, value) = (2.0 + next() * 6.0, next());
            for y in 0..height {
                for x in 0..width {
                    let sx = x as f32 - shift as f32;
                    if (sx - cx).abs() < half && (y as f32 - cy).abs() < half * 0.7 {
                        data[y * width + x] = value;
                    }
                }
            }
        }
        GrayImage { width, height, data }
    }

    /// Lowe's test as the ratio of the match's distance to the nearest feature's elsewhere.
    fn distinctive_by_nearest_elsewhere(features: &[MapFeature], descriptor: &Descriptor) -> bool {
        let (distance, matched) = features
            .iter()
            .enumerate()
            .map(|(j, f)| (hamming(descriptor, &f.descriptor), j))
            .min()
            .unwrap();
        let at = Vector3::from(features[matched].point);
        features
            .iter()
            .filter(|f| (Vector3::from(f.point) - at).norm() > ELSEWHERE_M)
            .map(|f| hamming(descriptor, &f.descriptor))
            .min()
            .is_none_or(|d| f64::from(distance) < DISTINCTIVE_RATIO * f64::from(d))
    }

    #[test]
    fn a_corner_is_distinctive_when_no_feature_elsewhere_is_nearly_as_near() {
        let mut state = 11u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            state >> 11
        };
        // Places seen by up to 30 frames each: near copies of one descriptor per place.
        let mut features = Vec::new();
        for place in 0..40 {
            let base: Descriptor = [next(), next(), next(), next()];
            for _ in 0..next() % 30 {
                let mut descriptor = base;
                descriptor[(next() % 4) as usize] ^= 1 << (next() % 64);
                features.push(MapFeature { point: [place as f32, 0.0, 0.0], descriptor });
            }
        }
        let descriptors: Vec<Descriptor> = features.iter().map(|f| f.descriptor).collect();
        let mut distinctive = 0;
        for (i, feature) in features.iter().enumerate().step_by(3) {
            let mut query = feature.descriptor;
            // Some corners halfway between two places' descriptors.
            if i % 2 == 0 {
                let other = &features[(i * 7 + 5) % features.len()].descriptor;
                for (q, o) in query.iter_mut().zip(other) {
                    *q = (*q & 0xFFFF_0000_FFFF_0000) | (o & 0x0000_FFFF_0000_FFFF);
                }
            }
            let (_, _, found) = nearest_feature(&query, &descriptors, &features).unwrap();
            let expected = distinctive_by_nearest_elsewhere(&features, &query);
            assert_eq!(found, expected, "corner {i}");
            distinctive += usize::from(expected);
        }
        // Both answers occur.
        assert!(distinctive > 0 && distinctive < features.len() / 3, "{distinctive} distinctive");
        assert_eq!(nearest_feature(&descriptors[0], &[], &[]), None);
    }

    #[test]
    fn a_run_of_nine_wraps_around_the_circle() {
        assert!(has_run_of_nine(0b1_1111_1111));
        assert!(has_run_of_nine(0b1111_0000_0001_1111));
        assert!(!has_run_of_nine(0b1111_1111));
        assert!(!has_run_of_nine(0b1010_1010_1010_1010));
    }

    #[test]
    fn corners_of_a_shifted_image_match_their_own_corners() {
        let (a, b) = (texture(160, 120, 0), texture(160, 120, 5));
        let (ka, kb) = (detect(&a, 300), detect(&b, 300));
        assert!(ka.len() > 100, "{} corners", ka.len());
        assert!(ka.len() <= 300 && kb.len() <= 300);
        let descriptors: Vec<Descriptor> = kb.iter().map(|k| k.descriptor).collect();
        let features: Vec<MapFeature> = kb
            .iter()
            .map(|k| MapFeature { point: [k.x, k.y, 0.0], descriptor: k.descriptor })
            .collect();
        let matches: Vec<(usize, usize)> = ka
            .iter()
            .enumerate()
            .filter_map(|(i, k)| {
                let (distance, j, _) = nearest_feature(&k.descriptor, &descriptors, &features)?;
                (distance <= 40).then_some((i, j))
            })
            .collect();
        // A match is right when its corner moved by the shift.
        let right = matches
            .iter()
            .filter(|&&(i, j)| {
                (kb[j].x - ka[i].x - 5.0).abs() < 1.5 && (kb[j].y - ka[i].y).abs() < 1.5
            })
            .count();
        assert!(matches.len() > 50, "{} matches", matches.len());
        assert!(right * 10 >= matches.len() * 8, "{right} of {} matches right", matches.len());
        // The same image gives the same corners, in the same order.
        assert_eq!(detect(&a, 300), ka);
    }

    #[test]
    fn only_corners_unlike_any_elsewhere_agree_with_a_pose() {
        // The map's features: the image's own corners on a wall 2 m in front of the camera
        // (focal length 100 px at 160x120, the features' scale twice the map's 50).
        let image = texture(160, 120, 0);
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 80.0, cy: 60.0 };
        let on_wall = |x: f32, y: f32| [(x - 80.0) / 50.0, (y - 60.0) / 50.0, 2.0];
        let corners: Vec<MapFeature> = detect(&image, 300)
            .iter()
            .map(|c| MapFeature { point: on_wall(c.x, c.y), descriptor: c.descriptor })
            .collect();
        let map = |features| SceneMap {
            points: Vec::new(),
            intensity: Vec::new(),
            intensity_coarse: Vec::new(),
            detail: Vec::new(),
            detail_repeatable: Vec::new(),
            focal_px: 50.0,
            keyframes: Vec::new(),
            wrong_pose_correlation: None,
            features,
            views: Default::default(),
        };
        let at = WorldToCamera::default();
        let aside =
            WorldToCamera { translation: Vector3::new(0.3, 0.0, 0.0), ..WorldToCamera::default() };
        let unique = FeatureMatches::new(&map(corners.clone()), &image, &k);
        assert!(unique.agreeing(&at) > 100, "{} agree", unique.agreeing(&at));
        assert!(unique.agreeing(&aside) < 5, "{} agree aside", unique.agreeing(&aside));
        // The same wall again 1 m along (a row of equal shelves): each corner matches one of
        // the two copies as well as the other, so none vouches for either pose.
        let copies = corners.iter().map(|f| MapFeature {
            point: [f.point[0] + 1.0, f.point[1], f.point[2]],
            descriptor: f.descriptor,
        });
        let repeated =
            FeatureMatches::new(&map(corners.iter().cloned().chain(copies).collect()), &image, &k);
        assert_eq!(repeated.agreeing(&at), 0);
    }
}
