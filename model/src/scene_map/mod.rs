//! A scene's photometric map: surface points of its training frames with their brightness,
//! stored in the scene's blob, and the alignment that refines a pose against it.
//!
//! Scene coordinate regression gives a pose within decimetres in minutes of training; the
//! last centimetres, and the evidence that a pose is right, come from the images themselves:
//! at the right pose, the map's points land on pixels of the brightness they were seen with.
//! [`align`] moves the pose until they do (direct image alignment, coarse to fine), and the
//! normalized correlation of brightness at the aligned pose is the verdict's evidence.
//!
//! Points: at half the training frames' resolution, the pixel of strongest gradient in each
//! block of 4x4 (textured surfaces, edges), unprojected with its depth, one per 2 cm voxel.
//! Intensities are kept at that half resolution, so a query is aligned at the scale the
//! map was sampled at (its focal length times [`SceneMap::focal_px`] over the query's).

mod align;
mod calibration;
mod depth;
mod features;
mod gray;
mod repeatable;
mod views;
mod window;

use std::collections::{BTreeMap, HashMap};
use std::ops::ControlFlow;
use std::path::Path;
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

pub use align::{Alignment, AlignmentOptions, Query, Support, align, relocalize};
pub use calibration::wrong_pose_correlation;
pub use features::{Descriptor, FeatureMatches};
pub use gray::GrayImage;

use crate::Error;
use crate::dataset::{DepthMap, Frame, evenly_spread};
use crate::pose::WorldToCamera;
use depth::{CLEAN_NOISE_M, NoisyDepth, Surface, surface_depth};

/// Tensor names in a scene blob (all under [`TENSOR_PREFIX`]).
pub const TENSOR_PREFIX: &str = "map.";
const POINTS: &str = "map.points";
const POINTS_ORIGIN: &str = "map.points_origin";
const POINTS_STEP: &str = "map.points_step";
const INTENSITY: &str = "map.intensity";
const DETAIL: &str = "map.detail";
const INTENSITY_COARSE: &str = "map.intensity_coarse";
const FOCAL: &str = "map.focal_px";
const KEYFRAMES: &str = "map.keyframes";
const WRONG_POSE_CORRELATION: &str = "map.wrong_pose_correlation";
const FEATURE_POINTS: &str = "map.feature_points";
const FEATURE_DESCRIPTORS: &str = "map.feature_descriptors";
const REPEATABLE: &str = "map.detail_repeatable";

/// How far a map's calibration of the far threshold is: `done` of its `frames` measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Calibrated {
    pub done: usize,
    pub frames: usize,
}

/// How a map is sampled from a scene's training frames.
#[derive(Debug, Clone, PartialEq)]
pub struct MapOptions {
    /// Every this many training frames contributes points.
    pub frame_step: usize,
    /// Smallest brightness gradient (Sobel magnitude of intensities in 0..1 at half
    /// resolution) of a point: plain surfaces say nothing about the pose.
    pub min_gradient: f32,
    /// One point per voxel of this size (metres), the one of strongest gradient.
    pub voxel_m: f32,
    /// Most points kept; above it the voxel grows until the map fits (1.1 MB at 100 000,
    /// 11 bytes a point; 1.7 MB where a map spans more than 16 m and they are stored as f32).
    pub max_points: usize,
    /// Most training camera poses kept (evenly spread) as starts for a search when the
    /// solver's pose does not align.
    pub max_keyframes: usize,
    /// Where a frame's depth is noisy, place each point on a plane fitted to the readings
    /// around it, then at the depth the neighbouring frames' readings agree on, instead of
    /// the mean of its own four; samples whose estimated noise is under 3 mm are taken as
    /// without it (docs/scene-map.md, "Noisy depth").
    pub refine_noisy_depth: bool,
    /// Training frames the map does not sample (evenly spread) on which the highest
    /// correlation of a wrong pose is measured ([`SceneMap::wrong_pose_correlation`]); 0:
    /// none, the far threshold stays [`AlignmentOptions::min_correlation_far`].
    pub calibration_frames: usize,
    /// Corners detected per sampled training frame for the map's features (0: none).
    pub features_per_frame: usize,
    /// Most features kept (44 bytes each): all the corners of evenly spaced sampled frames,
    /// the spacing grown until they fit. Whole frames rather than one corner per voxel: a
    /// corner seen from several sides keeps a descriptor for each, which is what a query
    /// from another side matches (docs/scene-map.md, "Features").
    pub max_features: usize,
    /// Most bytes the map adds to a scene blob, which the features are cut to (more frames
    /// between those kept) where the rest of the map leaves too little; the points are
    /// bounded by `max_points` alone. With the 234 KB of a default-preset scene's tensors a
    /// blob stays under 2 MB, where 100 000 points and 16 000 features would come to
    /// 2.05 MB.
    pub max_bytes: usize,
}

impl Default for MapOptions {
    fn default() -> Self {
        MapOptions {
            frame_step: 2,
            min_gradient: 0.01,
            voxel_m: 0.02,
            max_points: 100_000,
            max_keyframes: 64,
            refine_noisy_depth: true,
            calibration_frames: 24,
            features_per_frame: 500,
            max_features: 16_000,
            max_bytes: 1_750_000,
        }
    }
}

/// Surface points (world frame, metres) with their brightness (0..255) and its detail.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneMap {
    pub points: Vec<[f32; 3]>,
    pub intensity: Vec<u8>,
    /// The brightness on the coarser levels of the training image's pyramid (blurred with
    /// sigma 1 and halved, once and twice, as the alignment's pyramid is), per point: a
    /// fine texture that the blur takes away (thin lines) leaves a different brightness
    /// there than at the point's own pixel. Empty in maps written before it existed; then
    /// every level uses `intensity`.
    pub intensity_coarse: Vec<[u8; COARSE_LEVELS]>,
    /// Brightness minus its local mean ([`detail_image`]) as 128 + 254 x detail, clamped:
    /// it matches the image only where the pose is right to a pixel or two, so its
    /// correlation is the verdict, while the brightness itself guides the alignment.
    pub detail: Vec<u8>,
    /// Per point: whether its detail reappears where it projects in the neighbouring
    /// sampled training frames (`repeatable.rs`). Only those count in the verdict: a
    /// texture finer than the map's pixels (thin lines of tiles) leaves detail that depends
    /// on where the pixel grid falls, which no pose reproduces. Empty in maps written
    /// before it existed; then every point counts.
    pub detail_repeatable: Vec<bool>,
    /// Focal length (pixels) of the images the intensities were sampled from.
    pub focal_px: f32,
    /// Training camera poses, evenly spread over the capture.
    pub keyframes: Vec<WorldToCamera>,
    /// The highest correlation a wrong pose reached on this map ([`wrong_pose_correlation`]
    /// over training frames it does not sample; -1 when every descent came back to the
    /// truth), from which [`AlignmentOptions::for_map`] sets the threshold for a pose the
    /// image alone carries. `None` for maps not measured (written before it existed, with
    /// [`MapOptions::calibration_frames`] 0, or where no descent saw enough of the map).
    pub wrong_pose_correlation: Option<f32>,
    /// Corners of the training frames with their descriptors and surface points, detected
    /// at the training frames' own resolution ([`SceneMap::feature_focal_px`]); matched to a
    /// query's, they give [`relocalize`] a start where the network's poses are far off.
    /// Empty in maps written before they existed.
    pub features: Vec<MapFeature>,
    /// The map rendered from the keyframes' positions in every direction, built on first use
    /// by [`relocalize`].
    pub views: LazyViews,
}

/// A corner of a training frame: where it lies (world frame, metres) and its descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapFeature {
    pub point: [f32; 3],
    pub descriptor: Descriptor,
}

/// Pyramid levels above the map's own scale whose brightness a map stores.
pub const COARSE_LEVELS: usize = 2;

/// A cache of a map's [`views::ViewBank`], built from the map on first use; it plays no part
/// in comparing maps (equal maps render equal views).
#[derive(Debug, Clone, Default)]
pub struct LazyViews(OnceLock<views::ViewBank>);

impl PartialEq for LazyViews {
    fn eq(&self, _: &LazyViews) -> bool {
        true
    }
}

impl SceneMap {
    /// The most memory the map's views take once [`relocalize`] has built them, for caches
    /// bounded by bytes.
    pub fn views_bytes(&self) -> usize {
        views::ViewBank::max_bytes(self.keyframes.len())
    }

    /// The focal length (pixels) the features were detected at: the training frames' own,
    /// twice the brightness's (sampled at half resolution).
    pub fn feature_focal_px(&self) -> f32 {
        2.0 * self.focal_px
    }

    /// Point `index`'s detail, as the verdict correlates it with the image's.
    pub fn detail_at(&self, index: usize) -> f32 {
        decode_detail(self.detail[index])
    }

    /// Whether point `index`'s detail counts in the verdict.
    pub fn counts_in_verdict(&self, index: usize) -> bool {
        self.detail_repeatable.get(index).copied().unwrap_or(true)
    }

    fn views(&self) -> &views::ViewBank {
        self.views.0.get_or_init(|| views::ViewBank::render(self))
    }

    /// Point `index`'s brightness on pyramid level `level` (0: the map's own scale).
    pub fn intensity_at(&self, index: usize, level: usize) -> u8 {
        match level
            .checked_sub(1)
            .and_then(|l| self.intensity_coarse.get(index).map(|c| c[l.min(COARSE_LEVELS - 1)]))
        {
            Some(coarse) => coarse,
            None => self.intensity[index],
        }
    }
}

/// A candidate point: world position, brightness, gradient.
struct Sample {
    point: [f32; 3],
    intensity: u8,
    intensity_coarse: [u8; COARSE_LEVELS],
    detail: u8,
    gradient: f32,
    /// Set where the frame's depth is noisy: the point is then moved along its ray by
    /// [`depth::refine_noisy_samples`].
    noisy_depth: Option<NoisyDepth>,
}

impl SceneMap {
    /// Samples the map from `frames` (with depth).
    pub fn build(frames: &[Frame], options: &MapOptions) -> Result<SceneMap, Error> {
        match SceneMap::build_until(frames, options, |_| ControlFlow::Continue(()))? {
            ControlFlow::Continue(map) => Ok(map),
            ControlFlow::Break(()) => Err(Error::InvalidInput("the map was stopped".into())),
        }
    }

    /// [`SceneMap::build`], telling `on_calibrated` how many of the calibration's frames
    /// are done after each (most of the time goes there, "The verdict" in
    /// docs/scene-map.md); `Break` when it stops the map.
    pub fn build_until(
        frames: &[Frame],
        options: &MapOptions,
        mut on_calibrated: impl FnMut(Calibrated) -> ControlFlow<()>,
    ) -> Result<ControlFlow<(), SceneMap>, Error> {
        if options.frame_step == 0 || options.voxel_m <= 0.0 || options.max_points == 0 {
            return Err(Error::InvalidInput(format!("bad map options {options:?}")));
        }
        let chosen: Vec<&Frame> = frames.iter().step_by(options.frame_step).collect();
        let first = chosen
            .first()
            .ok_or_else(|| Error::InvalidInput("a scene map needs training frames".into()))?;
        let focal_px = (first.intrinsics.fx / 2.0) as f32;
        let (mut per_frame, features): (Vec<Vec<Sample>>, Vec<Vec<FeatureSample>>) = chosen
            .par_iter()
            .map(|frame| {
                let (rgb, depth) = (frame.load_color()?, frame.load_depth()?);
                let gray = GrayImage::from_rgb(&rgb);
                let features = frame_features(frame, &gray, &depth, options);
                Ok((frame_samples(frame, &gray, &depth, options), features))
            })
            .collect::<Result<Vec<_>, Error>>()?
            .into_iter()
            .unzip();
        depth::refine_noisy_samples(&chosen, &mut per_frame)?;
        let repeatable: Vec<bool> =
            repeatable::repeatable_samples(&chosen, &per_frame)?.into_iter().flatten().collect();
        let samples: Vec<Sample> = per_frame.into_iter().flatten().collect();
        let keyframe_step = frames.len().div_ceil(options.max_keyframes.max(1)).max(1);
        // Stored as f32: keep exactly what a blob will hold.
        let keyframes = frames
            .iter()
            .step_by(keyframe_step)
            .map(|f| {
                keyframe_pose(
                    &keyframe_values(&WorldToCamera::from_camera_to_world(&f.pose)),
                    Path::new(""),
                )
            })
            .collect::<Result<_, _>>()?;
        let strengths: Vec<([f32; 3], f32)> =
            samples.iter().map(|s| (s.point, s.gradient)).collect();
        let kept = thinned(&strengths, options.voxel_m, options.max_points);
        let mut map = SceneMap {
            // On the grid a blob stores them on: the map measured here is the one loaded.
            points: kept.iter().map(|&i| samples[i].point.map(on_point_grid)).collect(),
            intensity: kept.iter().map(|&i| samples[i].intensity).collect(),
            intensity_coarse: kept.iter().map(|&i| samples[i].intensity_coarse).collect(),
            detail: kept.iter().map(|&i| samples[i].detail).collect(),
            detail_repeatable: kept.iter().map(|&i| repeatable[i]).collect(),
            focal_px,
            keyframes,
            wrong_pose_correlation: None,
            features: Vec::new(),
            views: LazyViews::default(),
        };
        map.features = features_of_spaced_frames(features, map.features_that_fit(options)?);
        let calibration = calibration_frames(frames, options);
        if !calibration.is_empty() {
            // The service's options: the verdict that the threshold is for.
            let options = AlignmentOptions::default();
            let frames = calibration.len();
            let progress = |done| on_calibrated(Calibrated { done, frames });
            match calibration::calibrate(&map, &calibration, &options, progress)? {
                ControlFlow::Continue(wrong) => map.wrong_pose_correlation = wrong,
                ControlFlow::Break(()) => return Ok(ControlFlow::Break(())),
            }
        }
        Ok(ControlFlow::Continue(map))
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The map as scene-blob tensors.
    pub fn tensors(&self) -> Result<BTreeMap<String, Tensor>, Error> {
        let n = self.points.len();
        let keyframes: Vec<f32> = self.keyframes.iter().flat_map(keyframe_values).collect();
        let device = &Device::Cpu;
        let mut tensors = BTreeMap::from([
            (INTENSITY.to_string(), Tensor::from_vec(self.intensity.clone(), n, device)?),
            (DETAIL.to_string(), Tensor::from_vec(self.detail.clone(), n, device)?),
            (
                INTENSITY_COARSE.to_string(),
                Tensor::from_vec(
                    self.intensity_coarse.iter().flatten().copied().collect(),
                    (self.intensity_coarse.len(), COARSE_LEVELS),
                    device,
                )?,
            ),
            (FOCAL.to_string(), Tensor::from_vec(vec![self.focal_px], 1, device)?),
            (
                KEYFRAMES.to_string(),
                Tensor::from_vec(keyframes, (self.keyframes.len(), 12), device)?,
            ),
        ]);
        tensors.extend(self.points_tensors()?);
        if let Some(wrong) = self.wrong_pose_correlation {
            let tensor = Tensor::from_vec(vec![wrong], 1, device)?;
            tensors.insert(WRONG_POSE_CORRELATION.to_string(), tensor);
        }
        if !self.features.is_empty() {
            let m = self.features.len();
            let points = self.features.iter().flat_map(|f| f.point).collect();
            let descriptors =
                self.features.iter().flat_map(|f| f.descriptor.map(u64::to_le_bytes)).flatten();
            let descriptors =
                Tensor::from_vec(descriptors.collect(), (m, DESCRIPTOR_BYTES), device)?;
            tensors.insert(FEATURE_POINTS.to_string(), Tensor::from_vec(points, (m, 3), device)?);
            tensors.insert(FEATURE_DESCRIPTORS.to_string(), descriptors);
        }
        if !self.detail_repeatable.is_empty() {
            let flags = self.detail_repeatable.iter().map(|&r| u8::from(r)).collect();
            tensors.insert(REPEATABLE.to_string(), Tensor::from_vec(flags, n, device)?);
        }
        Ok(tensors)
    }

    /// Bytes the map adds to a scene blob, its entries in the blob's header included.
    pub fn stored_bytes(&self) -> Result<usize, Error> {
        let tensors = self.tensors()?;
        let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None)
            .map_err(|e| Error::InvalidInput(format!("map tensors: {e}")))?;
        Ok(bytes.len())
    }

    /// How many features fit in [`MapOptions::max_bytes`] beside the rest of this map (and
    /// the calibration's measurement, stored later), at most [`MapOptions::max_features`].
    fn features_that_fit(&self, options: &MapOptions) -> Result<usize, Error> {
        let rest = self.stored_bytes()? + FEATURES_HEADER_BYTES;
        let room = options.max_bytes.saturating_sub(rest) / FEATURE_BYTES;
        Ok(room.min(options.max_features))
    }

    /// The points as blob tensors: whole steps of [`POINT_STEP_M`] from a whole-metre origin
    /// in i16 (6 bytes a point instead of 12; the map's points are on that grid), or f32
    /// where the map spans more than the i16 steps reach (16 m).
    fn points_tensors(&self) -> Result<Vec<(String, Tensor)>, Error> {
        let device = &Device::Cpu;
        let n = self.points.len();
        let origin: [f32; 3] = std::array::from_fn(|axis| {
            let (low, high) =
                self.points.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), p| {
                    (l.min(p[axis]), h.max(p[axis]))
                });
            if n == 0 { 0.0 } else { (0.5 * (low + high)).round() }
        });
        let steps: Option<Vec<i16>> = self
            .points
            .iter()
            .flat_map(|p| (0..3).map(move |axis| (p[axis], origin[axis])))
            .map(|(value, origin)| {
                let step = ((value - origin) / POINT_STEP_M).round();
                (step.abs() <= f32::from(i16::MAX)).then_some(step as i16)
            })
            .collect();
        let Some(steps) = steps else {
            let flat: Vec<f32> = self.points.iter().flatten().copied().collect();
            return Ok(vec![(POINTS.to_string(), Tensor::from_vec(flat, (n, 3), device)?)]);
        };
        Ok(vec![
            (POINTS.to_string(), Tensor::from_vec(steps, (n, 3), device)?),
            (POINTS_ORIGIN.to_string(), Tensor::from_vec(origin.to_vec(), 3, device)?),
            (POINTS_STEP.to_string(), Tensor::from_vec(vec![POINT_STEP_M], 1, device)?),
        ])
    }

    /// Takes the map's tensors out of a scene blob's tensors: `None` when the blob has no
    /// map (blobs written before maps existed), an error when it has a broken one.
    pub fn take_from(
        tensors: &mut HashMap<String, Tensor>,
        origin: &Path,
    ) -> Result<Option<SceneMap>, Error> {
        let parts = [POINTS, INTENSITY, DETAIL, FOCAL, KEYFRAMES].map(|name| tensors.remove(name));
        // Optional: maps written before it existed use `intensity` on every level.
        let coarse = tensors.remove(INTENSITY_COARSE);
        // Optional: maps written before it existed keep the default far threshold.
        let wrong = tensors.remove(WRONG_POSE_CORRELATION);
        // With i16 points: their grid.
        let grid = (tensors.remove(POINTS_ORIGIN), tensors.remove(POINTS_STEP));
        // Optional, together: maps written before them have no features.
        let feature_parts = (tensors.remove(FEATURE_POINTS), tensors.remove(FEATURE_DESCRIPTORS));
        // Optional: in maps written before it, every point counts in the verdict.
        let repeatable = tensors.remove(REPEATABLE);
        let stray = tensors.keys().find(|k| k.starts_with(TENSOR_PREFIX)).cloned();
        if let Some(name) = stray {
            return Err(Error::bad_file(origin, format!("unexpected map tensor {name}")));
        }
        if parts.iter().all(Option::is_none) {
            // An optional part alone is a map that lost its points, not a blob without one.
            let lone = [
                (INTENSITY_COARSE, &coarse),
                (WRONG_POSE_CORRELATION, &wrong),
                (FEATURE_POINTS, &feature_parts.0),
                (FEATURE_DESCRIPTORS, &feature_parts.1),
                (REPEATABLE, &repeatable),
                (POINTS_ORIGIN, &grid.0),
                (POINTS_STEP, &grid.1),
            ]
            .into_iter()
            .find_map(|(name, part)| part.as_ref().map(|_| name));
            return match lone {
                None => Ok(None),
                Some(name) => Err(Error::bad_file(origin, format!("{name} without a map"))),
            };
        }
        let [Some(points), Some(intensity), Some(detail), Some(focal), Some(keyframes)] = parts
        else {
            let message = "incomplete map: needs points, intensity, detail, focal_px and keyframes";
            return Err(Error::bad_file(origin, message));
        };
        let bad = |what: String| Error::bad_file(origin, what);
        let n = points.dims().first().copied().unwrap_or(0);
        let points = stored_points(&points, grid, origin)?;
        for (name, t) in [(INTENSITY, &intensity), (DETAIL, &detail)] {
            if t.dims() != [n] || t.dtype() != DType::U8 {
                let (dtype, dims) = (t.dtype(), t.dims());
                return Err(bad(format!("{name} is {dtype:?} {dims:?}, expected u8 [{n}]")));
            }
        }
        let intensity_coarse = match coarse {
            None => Vec::new(),
            Some(t) if t.dims() == [n, COARSE_LEVELS] && t.dtype() == DType::U8 => {
                t.to_vec2::<u8>()?.into_iter().map(|row| std::array::from_fn(|l| row[l])).collect()
            }
            Some(t) => {
                let (dtype, dims) = (t.dtype(), t.dims());
                return Err(bad(format!(
                    "{INTENSITY_COARSE} is {dtype:?} {dims:?}, expected u8 [{n}, {COARSE_LEVELS}]"
                )));
            }
        };
        if focal.dims() != [1] || focal.dtype() != DType::F32 {
            return Err(bad("map.focal_px must be one f32".into()));
        }
        let focal_px = focal.to_vec1::<f32>()?[0];
        let detail_repeatable = match repeatable {
            None => Vec::new(),
            Some(t) if t.dims() == [n] && t.dtype() == DType::U8 => {
                t.to_vec1::<u8>()?.into_iter().map(|flag| flag != 0).collect()
            }
            Some(t) => {
                let (dtype, dims) = (t.dtype(), t.dims());
                return Err(bad(format!("{REPEATABLE} is {dtype:?} {dims:?}, expected u8 [{n}]")));
            }
        };
        let wrong_pose_correlation = match wrong {
            None => None,
            Some(t) if t.dims() == [1] && t.dtype() == DType::F32 => {
                let value = t.to_vec1::<f32>()?[0];
                if !(-1.0..=1.0).contains(&value) {
                    let name = WRONG_POSE_CORRELATION;
                    return Err(bad(format!("{name} is {value}, expected -1..1")));
                }
                Some(value)
            }
            Some(t) => {
                let (dtype, dims) = (t.dtype(), t.dims());
                let name = WRONG_POSE_CORRELATION;
                return Err(bad(format!("{name} is {dtype:?} {dims:?}, expected f32 [1]")));
            }
        };
        let count = keyframes.dims().first().copied().unwrap_or(0);
        if keyframes.dims() != [count, 12] || keyframes.dtype() != DType::F32 {
            return Err(bad("map.keyframes must be f32 [K, 12]".into()));
        }
        let keyframes = keyframes
            .to_vec2::<f32>()?
            .iter()
            .map(|k| keyframe_pose(k, origin))
            .collect::<Result<Vec<_>, _>>()?;
        let features = match feature_parts {
            (None, None) => Vec::new(),
            (Some(points), Some(descriptors)) => map_features(&points, &descriptors, origin)?,
            _ => {
                let message =
                    "map features need both map.feature_points and map.feature_descriptors";
                return Err(bad(message.into()));
            }
        };
        let finite = points.iter().flatten().all(|v| v.is_finite());
        if !(finite && focal_px.is_finite() && focal_px > 0.0) {
            return Err(bad("map has non-finite points or a bad focal length".into()));
        }
        Ok(Some(SceneMap {
            points,
            intensity: intensity.to_vec1::<u8>()?,
            intensity_coarse,
            detail: detail.to_vec1::<u8>()?,
            detail_repeatable,
            focal_px,
            keyframes,
            wrong_pose_correlation,
            features,
            views: LazyViews::default(),
        }))
    }

    /// Reads the map of a scene blob, if it has one.
    pub fn from_blob(bytes: &[u8], origin: &Path) -> Result<Option<SceneMap>, Error> {
        let mut tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| Error::bad_file(origin, format!("unreadable tensors: {e}")))?;
        tensors.retain(|name, _| name.starts_with(TENSOR_PREFIX));
        SceneMap::take_from(&mut tensors, origin)
    }
}

/// The training frames the calibration measures on: at most
/// [`MapOptions::calibration_frames`] of those the map does not sample (of all frames when
/// it samples every one), evenly spread.
fn calibration_frames<'a>(frames: &'a [Frame], options: &MapOptions) -> Vec<&'a Frame> {
    let step = options.frame_step;
    let unsampled: Vec<&Frame> = if step > 1 {
        frames.iter().enumerate().filter(|(i, _)| i % step != 0).map(|(_, f)| f).collect()
    } else {
        frames.iter().collect()
    };
    evenly_spread(&unsampled, options.calibration_frames)
}

/// A keyframe as stored: rotation rows, then translation.
fn keyframe_values(pose: &WorldToCamera) -> [f32; 12] {
    let (r, t) = (pose.rotation_rows(), pose.translation);
    [r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], t.x, t.y, t.z].map(|v| v as f32)
}

/// A stored keyframe (rotation rows, then translation), checked to be a rotation.
fn keyframe_pose(values: &[f32], origin: &Path) -> Result<WorldToCamera, Error> {
    let v: Vec<f64> = values.iter().map(|&x| f64::from(x)).collect();
    let rotation = nalgebra::Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]);
    let translation = nalgebra::Vector3::new(v[9], v[10], v[11]);
    let orthonormal = (rotation * rotation.transpose() - nalgebra::Matrix3::identity()).norm()
        < 1e-3
        && rotation.determinant() > 0.0;
    if !(orthonormal && translation.iter().all(|t| t.is_finite())) {
        return Err(Error::bad_file(origin, "map.keyframes holds a pose that is not rigid"));
    }
    Ok(WorldToCamera { rotation, translation })
}

/// One frame's candidate points: the strongest-gradient pixel of each 4x4 block at half
/// resolution, where the gradient is at least the minimum and the depth is valid.
fn frame_samples(
    frame: &Frame,
    gray: &GrayImage,
    depth: &DepthMap,
    options: &MapOptions,
) -> Vec<Sample> {
    let half = gray.half();
    // As `map_detail`, which the repeatability test computes again.
    let detail = detail_image(&half);
    let mut coarse = vec![half.pyramid_down()];
    coarse.push(coarse[0].pyramid_down());
    let (gx, gy) = half.sobel();
    let k = frame.intrinsics;
    const BLOCK: usize = 4;
    let mut candidates = Vec::new();
    for by in 0..half.height / BLOCK {
        for bx in 0..half.width / BLOCK {
            let mut best: Option<(usize, usize, f32)> = None;
            for y in by * BLOCK..(by + 1) * BLOCK {
                for x in bx * BLOCK..(bx + 1) * BLOCK {
                    let i = y * half.width + x;
                    let g = gx.data[i].hypot(gy.data[i]);
                    if best.is_none_or(|(_, _, b)| g > b) {
                        best = Some((x, y, g));
                    }
                }
            }
            let Some((x, y, gradient)) = best.filter(|b| b.2 >= options.min_gradient) else {
                continue;
            };
            // The half-resolution pixel (x, y) averages full-resolution pixels 2x..2x+1:
            // its centre is (2x + 0.5, 2y + 0.5). All four need depth.
            let mut depths: Vec<f32> = (0..4)
                .filter_map(|j| depth.get((2 * x + j % 2) as i64, (2 * y + j / 2) as i64))
                .filter(|d| *d > 0.0)
                .collect();
            if depths.len() < 4 {
                continue;
            }
            let mean = 0.25 * depths.iter().sum::<f32>();
            depths.sort_by(f32::total_cmp);
            let surface = options
                .refine_noisy_depth
                .then(|| surface_depth(depth, x, y, 0.5 * (depths[1] + depths[2])))
                .flatten();
            candidates.push((x, y, gradient, depths, mean, surface));
        }
    }
    // The sensor's noise, as a standard deviation at 1 m growing with depth squared (as a
    // structured-light sensor's does): the lower quartile over the frame's planes (the
    // strongest gradients are often on depth edges, where a window holds two surfaces).
    let mut noise_at_one_metre: Vec<f32> = candidates
        .iter()
        .filter_map(|(.., surface)| surface.as_ref().map(|s| s.noise / (s.depth * s.depth)))
        .collect();
    noise_at_one_metre.sort_by(f32::total_cmp);
    let noise_at_one_metre = noise_at_one_metre.get(noise_at_one_metre.len() / 4).copied();
    let mut samples = Vec::new();
    for (x, y, gradient, depths, mean, surface) in candidates {
        // The four on one surface (on a depth edge the brightness mixes two surfaces).
        let noisy = noise_at_one_metre.map_or(0.0, |n| n * depths[1] * depths[1]);
        let pixel = (2.0 * x as f64 + 0.5, 2.0 * y as f64 + 0.5);
        let (z, noisy_depth) = match surface {
            // Noisy readings: the plane's depth, each of the four within what the noise
            // about it allows; refined later with the neighbouring frames' readings.
            Some(Surface { depth: z, noise }) if noisy > CLEAN_NOISE_M => {
                if depths.iter().any(|d| (d - z).abs() > 0.015 * z + 0.005 + 3.0 * noise) {
                    continue;
                }
                let sensor = f64::from(noise_at_one_metre.unwrap_or(0.0));
                let refine = NoisyDepth { pixel, depth: f64::from(z), noise_at_one_metre: sensor };
                (z, Some(refine))
            }
            // Clean ones: their own mean is exact, and a plane only adds the bias of a
            // curved surface.
            _ => {
                if depths[3] > depths[0] * 1.03 + 0.01 {
                    continue;
                }
                (mean, None)
            }
        };
        let world = frame.pose * k.unproject(pixel.0, pixel.1, f64::from(z));
        let i = y * half.width + x;
        // Pixel x of a level is centred at 2x + 0.5 on the level below (`GrayImage::half`).
        let intensity_coarse = std::array::from_fn(|l| {
            let scale = (1u32 << (l + 1)) as f32;
            let offset = (scale - 1.0) / 2.0;
            let level = &coarse[l];
            let u = ((x as f32 - offset) / scale).clamp(0.0, level.width as f32 - 1.001);
            let v = ((y as f32 - offset) / scale).clamp(0.0, level.height as f32 - 1.001);
            to_byte(level.bilinear(u, v))
        });
        samples.push(Sample {
            point: [world.x as f32, world.y as f32, world.z as f32],
            intensity: to_byte(half.data[i]),
            intensity_coarse,
            detail: encode_detail(detail.data[i]),
            gradient,
            noisy_depth,
        });
    }
    samples
}

/// Bytes a feature takes in a blob: its point (3 x f32) and descriptor.
const FEATURE_BYTES: usize = 12 + DESCRIPTOR_BYTES;
/// Header bytes of the features' two tensors and the calibration's one, with room to spare.
const FEATURES_HEADER_BYTES: usize = 512;

/// The grid a map's points lie on (metres, a power of two: 0.24 mm); i16 steps of it
/// reach 8 m either way from a whole-metre origin.
const POINT_STEP_M: f32 = 1.0 / 4096.0;

/// `value` (metres) on the grid of [`POINT_STEP_M`]; exact in f32 within 4 km of the origin.
fn on_point_grid(value: f32) -> f32 {
    (value / POINT_STEP_M).round() * POINT_STEP_M
}

/// A blob's points: f32 [N, 3], or i16 [N, 3] steps of `grid` (origin f32 [3], step f32
/// [1]).
fn stored_points(
    points: &Tensor,
    grid: (Option<Tensor>, Option<Tensor>),
    origin: &Path,
) -> Result<Vec<[f32; 3]>, Error> {
    let bad = |what: String| Error::bad_file(origin, what);
    let n = points.dims().first().copied().unwrap_or(0);
    let (dtype, dims) = (points.dtype(), points.dims());
    if dims != [n, 3] {
        return Err(bad(format!("{POINTS} is {dtype:?} {dims:?}, expected [N, 3]")));
    }
    match (dtype, grid) {
        (DType::F32, (None, None)) => {
            Ok(points.to_vec2::<f32>()?.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
        }
        (DType::I16, (Some(grid_origin), Some(step))) => {
            let ok = grid_origin.dims() == [3]
                && grid_origin.dtype() == DType::F32
                && step.dims() == [1]
                && step.dtype() == DType::F32;
            if !ok {
                let message = format!("{POINTS_ORIGIN} must be f32 [3] and {POINTS_STEP} f32 [1]");
                return Err(bad(message));
            }
            let grid_origin = grid_origin.to_vec1::<f32>()?;
            let step = step.to_vec1::<f32>()?[0];
            if !(step.is_finite() && step > 0.0) {
                return Err(bad(format!("{POINTS_STEP} is {step}, expected a positive length")));
            }
            // Whole steps from the origin, as written: exact for the grid's step.
            let steps = points.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            Ok(steps
                .into_iter()
                .map(|q| std::array::from_fn(|axis| grid_origin[axis] + q[axis] * step))
                .collect())
        }
        (DType::I16, _) => {
            Err(bad(format!("i16 {POINTS} needs {POINTS_ORIGIN} and {POINTS_STEP}")))
        }
        (DType::F32, _) => {
            Err(bad(format!("f32 {POINTS} takes no {POINTS_ORIGIN} or {POINTS_STEP}")))
        }
        _ => Err(bad(format!("{POINTS} is {dtype:?} {dims:?}, expected f32 or i16 [N, 3]"))),
    }
}

/// Bytes of a stored descriptor.
const DESCRIPTOR_BYTES: usize = 32;

/// A candidate feature: surface point and descriptor.
struct FeatureSample {
    point: [f32; 3],
    descriptor: Descriptor,
}

/// One frame's corners ([`features::detect`] at its own resolution) where the depth around
/// them is on one surface: at least 7 of the 3x3 readings within 10 % of their median (a
/// corner on an object's outline has the wall behind it on one side).
fn frame_features(
    frame: &Frame,
    gray: &GrayImage,
    depth: &DepthMap,
    options: &MapOptions,
) -> Vec<FeatureSample> {
    if options.features_per_frame == 0 {
        return Vec::new();
    }
    features::detect(gray, options.features_per_frame)
        .into_iter()
        .filter_map(|keypoint| {
            let (x, y) = (keypoint.x.round() as i64, keypoint.y.round() as i64);
            let mut readings: Vec<f32> =
                (0..9).filter_map(|n| depth.get(x + n % 3 - 1, y + n / 3 - 1)).collect();
            readings.sort_by(f32::total_cmp);
            let median = *readings.get(readings.len() / 2)?;
            let agree = readings.iter().filter(|d| (*d - median).abs() <= 0.1 * median).count();
            if agree < 7 || median <= 0.0 {
                return None;
            }
            let (u, v) = (f64::from(keypoint.x), f64::from(keypoint.y));
            let world = frame.pose * frame.intrinsics.unproject(u, v, f64::from(median));
            Some(FeatureSample {
                point: [world.x as f32, world.y as f32, world.z as f32],
                descriptor: keypoint.descriptor,
            })
        })
        .collect()
}

/// All the corners of every `step`-th frame from the first, for the smallest `step` that
/// keeps at most `max` (none where the first frame alone has more); in the frames' order.
fn features_of_spaced_frames(per_frame: Vec<Vec<FeatureSample>>, max: usize) -> Vec<MapFeature> {
    let total = |step: usize| -> usize { per_frame.iter().step_by(step).map(Vec::len).sum() };
    let Some(step) = (1..=per_frame.len()).find(|&step| total(step) <= max) else {
        return Vec::new();
    };
    per_frame
        .into_iter()
        .step_by(step)
        .flatten()
        .map(|s| MapFeature { point: s.point, descriptor: s.descriptor })
        .collect()
}

/// Reads stored features: points f32 [M, 3], descriptors u8 [M, 32].
fn map_features(
    points: &Tensor,
    descriptors: &Tensor,
    origin: &Path,
) -> Result<Vec<MapFeature>, Error> {
    let m = points.dims().first().copied().unwrap_or(0);
    if points.dims() != [m, 3] || points.dtype() != DType::F32 {
        let (dtype, dims) = (points.dtype(), points.dims());
        let message = format!("{FEATURE_POINTS} is {dtype:?} {dims:?}, expected f32 [M, 3]");
        return Err(Error::bad_file(origin, message));
    }
    if descriptors.dims() != [m, DESCRIPTOR_BYTES] || descriptors.dtype() != DType::U8 {
        let (dtype, dims) = (descriptors.dtype(), descriptors.dims());
        let message = format!(
            "{FEATURE_DESCRIPTORS} is {dtype:?} {dims:?}, expected u8 [{m}, {DESCRIPTOR_BYTES}]"
        );
        return Err(Error::bad_file(origin, message));
    }
    let points = points.to_vec2::<f32>()?;
    if !points.iter().flatten().all(|v| v.is_finite()) {
        return Err(Error::bad_file(origin, format!("{FEATURE_POINTS} is not finite")));
    }
    let descriptors = descriptors.to_vec2::<u8>()?;
    Ok(points
        .into_iter()
        .zip(descriptors)
        .map(|(p, bytes)| MapFeature {
            point: [p[0], p[1], p[2]],
            descriptor: std::array::from_fn(|w| {
                u64::from_le_bytes(std::array::from_fn(|b| bytes[8 * w + b]))
            }),
        })
        .collect())
}

/// Brightness minus its local mean (Gaussian of sigma 2 pixels): what is left of an image
/// once lighting and blur are taken away.
pub fn detail_image(image: &GrayImage) -> GrayImage {
    let mean = image.blurred(2.0);
    let data = image.data.iter().zip(&mean.data).map(|(v, m)| v - m).collect();
    GrayImage { width: image.width, height: image.height, data }
}

/// A brightness in 0..1 as 0..=255.
fn to_byte(value: f32) -> u8 {
    (value * 255.0).round().clamp(0.0, 255.0) as u8
}

fn encode_detail(detail: f32) -> u8 {
    (128.0 + 254.0 * detail).round().clamp(0.0, 255.0) as u8
}

/// A stored detail ([`encode_detail`]) as the detail again.
fn decode_detail(byte: u8) -> f32 {
    (f32::from(byte) - 128.0) / 254.0
}

/// A sampled frame's detail at the map's scale (its grey image halved): what the map's
/// points store.
fn map_detail(gray: &GrayImage) -> GrayImage {
    detail_image(&gray.half())
}

/// Indices of the strongest of `candidates` (point, strength) in each voxel, the voxel
/// grown from `voxel` by a quarter at a time until at most `max` (> 0) are left; in a
/// deterministic order.
fn thinned(candidates: &[([f32; 3], f32)], mut voxel: f32, max: usize) -> Vec<usize> {
    loop {
        let mut best: HashMap<[i32; 3], usize> = HashMap::new();
        for (i, (point, strength)) in candidates.iter().enumerate() {
            let key = point.map(|v| (v / voxel).floor() as i32);
            best.entry(key)
                .and_modify(|j| {
                    if *strength > candidates[*j].1 {
                        *j = i;
                    }
                })
                .or_insert(i);
        }
        if best.len() <= max {
            let mut kept: Vec<usize> = best.into_values().collect();
            kept.sort_unstable();
            return kept;
        }
        voxel *= 1.25;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `counts[f]` corners for frame `f`, each tagged with its frame in `point[0]`.
    fn frames_of(counts: &[usize]) -> Vec<Vec<FeatureSample>> {
        counts
            .iter()
            .enumerate()
            .map(|(f, &n)| {
                let sample = || FeatureSample { point: [f as f32, 0.0, 0.0], descriptor: [0; 4] };
                (0..n).map(|_| sample()).collect()
            })
            .collect()
    }

    fn frames_kept(features: &[MapFeature]) -> Vec<usize> {
        let mut frames: Vec<usize> = features.iter().map(|f| f.point[0] as usize).collect();
        frames.dedup();
        frames
    }

    #[test]
    fn features_come_from_whole_frames_spaced_until_they_fit() {
        let counts = [3, 3, 3, 3, 3, 3, 3, 3, 3, 3];
        assert_eq!(features_of_spaced_frames(frames_of(&counts), 100).len(), 30);
        let kept = features_of_spaced_frames(frames_of(&counts), 12);
        assert_eq!(kept.len(), 12);
        assert_eq!(frames_kept(&kept), [0, 3, 6, 9]);
        // Spacing 2 would keep 15: too many.
        assert_eq!(frames_kept(&features_of_spaced_frames(frames_of(&counts), 14)), [0, 3, 6, 9]);
        assert_eq!(
            frames_kept(&features_of_spaced_frames(frames_of(&counts), 15)),
            [0, 2, 4, 6, 8]
        );
        assert!(features_of_spaced_frames(frames_of(&counts), 2).is_empty());
        assert!(features_of_spaced_frames(Vec::new(), 10).is_empty());
    }
}
