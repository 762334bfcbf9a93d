//! Pose accuracy against ground truth, as the localization literature reports it: distance
//! between camera centres, angle of the relative rotation, medians, the share of frames
//! within thresholds and cumulative error curves. A frame that was not localized counts as an
//! infinite error, so it lowers every share and can raise the medians.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

/// Error of one estimated camera-to-world pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    /// Distance between the camera centres (world units, metres).
    pub translation_m: f64,
    /// Angle of `R_est^T R_true` (degrees).
    pub rotation_deg: f64,
}

/// Compares two camera-to-world poses.
pub fn pose_error(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> PoseError {
    let translation_m = (estimate.translation.vector - truth.translation.vector).norm();
    // 2 atan2(|v|, |w|) of the relative quaternion stays accurate near zero, unlike acos.
    let relative = estimate.rotation.inverse() * truth.rotation;
    let rotation = 2.0 * relative.imag().norm().atan2(relative.w.abs());
    PoseError { translation_m, rotation_deg: rotation.to_degrees() }
}

/// A frame passes when both its errors are at most these.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Threshold {
    pub translation_m: f64,
    pub rotation_deg: f64,
}

impl Threshold {
    /// The usual indoor criterion.
    pub const FIVE_CM_FIVE_DEG: Threshold = Threshold { translation_m: 0.05, rotation_deg: 5.0 };

    pub fn admits(&self, error: &PoseError) -> bool {
        error.translation_m <= self.translation_m && error.rotation_deg <= self.rotation_deg
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub frames: usize,
    pub localized: usize,
    /// Infinite when most frames were not localized; `null` in JSON.
    #[serde(with = "infinite_as_null")]
    pub median_translation_m: f64,
    #[serde(with = "infinite_as_null")]
    pub median_rotation_deg: f64,
    /// Share of all frames within each threshold: 5 cm / 5 deg first, then the caller's.
    pub within: Vec<Within>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Within {
    pub threshold: Threshold,
    pub share: f64,
}

/// Summarises per-frame errors; `None` marks a frame that was not localized.
pub fn summarize(errors: &[Option<PoseError>], extra_thresholds: &[Threshold]) -> Summary {
    let mut translation = one_error(errors, |e| e.translation_m);
    let mut rotation = one_error(errors, |e| e.rotation_deg);
    let within = std::iter::once(Threshold::FIVE_CM_FIVE_DEG)
        .chain(extra_thresholds.iter().copied())
        .map(|threshold| Within {
            threshold,
            share: share(
                errors.iter().filter(|e| e.is_some_and(|e| threshold.admits(&e))).count(),
                errors.len(),
            ),
        })
        .collect();
    Summary {
        frames: errors.len(),
        localized: errors.iter().flatten().count(),
        median_translation_m: median(&mut translation),
        median_rotation_deg: median(&mut rotation),
        within,
    }
}

/// One point of a cumulative error curve: the share of frames with error <= `threshold`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub threshold: f64,
    pub share: f64,
}

/// The cumulative distribution of `errors` (one kind, e.g. translation in metres; use
/// infinity for frames not localized) at each of `thresholds`.
pub fn cumulative_curve(
    errors: &[f64],
    thresholds: impl IntoIterator<Item = f64>,
) -> Vec<CurvePoint> {
    let mut sorted = errors.to_vec();
    sorted.sort_by(f64::total_cmp);
    thresholds
        .into_iter()
        .map(|threshold| CurvePoint {
            threshold,
            share: share(sorted.partition_point(|e| *e <= threshold), sorted.len()),
        })
        .collect()
}

/// `steps + 1` evenly spaced thresholds from 0 to `max`, for [`cumulative_curve`].
pub fn even_thresholds(max: f64, steps: usize) -> impl Iterator<Item = f64> {
    let steps = steps.max(1);
    (0..=steps).map(move |i| max * i as f64 / steps as f64)
}

/// Translation (metres) or rotation (degrees) errors with infinity for frames not localized.
pub fn one_error(errors: &[Option<PoseError>], pick: impl Fn(&PoseError) -> f64) -> Vec<f64> {
    errors.iter().map(|e| e.as_ref().map_or(f64::INFINITY, &pick)).collect()
}

/// Median (mean of the middle two for even length); NaN for no values. Reorders `values`.
pub fn median(values: &mut [f64]) -> f64 {
    let n = values.len();
    if n == 0 {
        return f64::NAN;
    }
    let (_, upper, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    let upper = *upper;
    if n % 2 == 1 {
        return upper;
    }
    let lower = values[..n / 2].iter().copied().max_by(f64::total_cmp).unwrap_or(upper);
    0.5 * (lower + upper)
}

fn share(count: usize, total: usize) -> f64 {
    if total == 0 { 0.0 } else { count as f64 / total as f64 }
}

/// JSON has no infinity: an error that is infinite (a median over mostly unlocalized frames)
/// is written as `null` and read back as infinity.
mod infinite_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            serializer.serialize_f64(*value)
        } else {
            serializer.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::INFINITY))
    }
}
