//! The localization verdict on network-like predictions: exact coordinates localize, the same
//! coordinates with a high predicted uncertainty do not (the network doubts them).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use ofvl_model::camera::Intrinsics;
use ofvl_model::localize::{CellPrediction, LocalizeOptions, solve};
use ofvl_model::pose::{NotLocalizedReason, Verdict};

/// A 40x30 cell grid looking at a wavy wall from `pose`, with every coordinate exact.
fn prediction(pose: &Isometry3<f64>, sigma: f32) -> CellPrediction {
    let intrinsics = Intrinsics { fx: 262.5, fy: 262.5, cx: 160.0, cy: 120.0 };
    let (rows, cols) = (30, 40);
    let mut coords = Vec::new();
    for y in 0..rows {
        for x in 0..cols {
            let (u, v) = ((8 * x + 4) as f64, (8 * y + 4) as f64);
            let depth = 2.0 + 0.5 * (u / 40.0).sin() + 0.3 * (v / 30.0).cos();
            let world = pose * intrinsics.unproject(u, v, depth);
            coords.push([world.x as f32, world.y as f32, world.z as f32]);
        }
    }
    CellPrediction { intrinsics, rows, cols, sigma: vec![sigma; coords.len()], coords }
}

fn pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(1.0, 1.5, -0.5),
        UnitQuaternion::from_euler_angles(0.1, -0.4, 0.05),
    )
}

#[test]
fn exact_confident_coordinates_localize() {
    let estimate = solve(&prediction(&pose(), 0.05), &LocalizeOptions::default()).unwrap();
    assert_eq!(estimate.verdict, Verdict::Localized);
    let found = estimate.pose.unwrap().isometry();
    let centre = found.transform_point(&Point3::origin());
    let truth = pose().transform_point(&Point3::origin());
    assert!((centre - truth).norm() < 1e-3, "centre off by {}", (centre - truth).norm());
}

#[test]
fn doubted_coordinates_do_not_localize() {
    let estimate = solve(&prediction(&pose(), 0.6), &LocalizeOptions::default()).unwrap();
    assert!(estimate.pose.is_none());
    match estimate.verdict {
        Verdict::NotLocalized {
            reason: NotLocalizedReason::UncertainCoordinates { median_sigma_m, limit_m },
        } => {
            assert!((median_sigma_m - 0.6).abs() < 1e-6);
            assert_eq!(limit_m, LocalizeOptions::default().max_inlier_sigma_m);
        }
        other => panic!("expected uncertain coordinates, got {other:?}"),
    }
}
