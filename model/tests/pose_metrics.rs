//! Pose error metrics: known offsets give known errors; failures count as infinite.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::pose::metrics::{
    PoseError, Threshold, cumulative_curve, even_thresholds, median, one_error, pose_error,
    summarize,
};

fn pose(t: [f64; 3], axis_angle: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
    )
}

#[test]
fn errors_are_centre_distance_and_relative_angle() {
    let truth = pose([1.0, 2.0, 3.0], [0.3, -0.2, 0.1]);
    let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 2f64.to_radians()));
    let estimate = Isometry3::from_parts(Translation3::new(1.03, 2.0, 3.04), truth.rotation * turn);
    let e = pose_error(&estimate, &truth);
    assert!((e.translation_m - 0.05).abs() < 1e-12, "{e:?}");
    assert!((e.rotation_deg - 2.0).abs() < 1e-9, "{e:?}");
    // Accurate near zero, where acos of the trace would give ~1e-6 deg of noise.
    let tiny = Isometry3::from_parts(
        truth.translation,
        truth.rotation * UnitQuaternion::from_scaled_axis(Vector3::new(1e-10, 0.0, 0.0)),
    );
    let expected = 1e-10f64.to_degrees();
    assert!((pose_error(&tiny, &truth).rotation_deg - expected).abs() < 1e-4 * expected);
}

#[test]
fn summary_counts_failures_as_infinite() {
    let e = |t: f64, r: f64| Some(PoseError { translation_m: t, rotation_deg: r });
    let errors = [e(0.01, 1.0), e(0.04, 6.0), e(0.2, 0.5), None, e(0.03, 2.0)];
    let strict = Threshold { translation_m: 0.02, rotation_deg: 2.0 };
    let s = summarize(&errors, &[strict]);
    assert_eq!((s.frames, s.localized), (5, 4));
    assert_eq!(s.within[0].threshold, Threshold::FIVE_CM_FIVE_DEG);
    assert!((s.within[0].share - 0.4).abs() < 1e-12);
    assert!((s.within[1].share - 0.2).abs() < 1e-12);
    assert!((s.median_translation_m - 0.04).abs() < 1e-12);
    assert!((s.median_rotation_deg - 2.0).abs() < 1e-12);
    assert!(summarize(&[None, None], &[]).median_translation_m.is_infinite());
}

#[test]
fn cumulative_curve_is_the_empirical_distribution() {
    let errors = [
        Some(PoseError { translation_m: 0.1, rotation_deg: 1.0 }),
        None,
        Some(PoseError { translation_m: 0.3, rotation_deg: 3.0 }),
    ];
    let translation = one_error(&errors, |e| e.translation_m);
    let curve = cumulative_curve(&translation, even_thresholds(0.4, 4));
    let shares: Vec<f64> = curve.iter().map(|p| p.share).collect();
    let thirds = [0.0, 1.0 / 3.0, 1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0];
    assert!(shares.iter().zip(thirds).all(|(a, b)| (a - b).abs() < 1e-12), "{curve:?}");
    assert!((curve[4].threshold - 0.4).abs() < 1e-12);
}

#[test]
fn median_of_even_and_odd_counts() {
    assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
    assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
    assert!(median(&mut []).is_nan());
}
