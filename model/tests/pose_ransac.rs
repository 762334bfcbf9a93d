//! The full solver on synthetic frames: accuracy, robustness to outliers, refusal of
//! degenerate input, honest "not localized", and determinism.

mod pose_support;

use ofvl_model::Error;
use ofvl_model::camera::Intrinsics;
use ofvl_model::pose::metrics::pose_error;
use ofvl_model::pose::{Correspondences, NotLocalizedReason, RansacOptions, Verdict, solve_pose};
use pose_support::{CAMERA, scene};
use proptest::prelude::*;

fn solve(s: &pose_support::Scene, with_uncertainties: bool) -> ofvl_model::pose::PoseEstimate {
    solve_pose(&s.correspondences(with_uncertainties), &CAMERA, &RansacOptions::default()).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn noise_free_frames_are_solved_exactly(seed in any::<u64>(), n in 4usize..400) {
        let s = scene(seed, n.max(30), 0.0, 0.0);
        let estimate = solve(&s, false);
        prop_assert!(estimate.is_localized(), "{:?}", estimate.verdict);
        let error = pose_error(&estimate.pose.unwrap().isometry(), &s.truth);
        prop_assert!(error.rotation_deg < 1e-6 && error.translation_m < 1e-7, "{error:?}");
        prop_assert_eq!(estimate.inliers, s.pixels.len());
    }

    #[test]
    fn noisy_frames_are_solved_accurately(seed in any::<u64>(), noise in 0.2f64..2.0) {
        let s = scene(seed, 1200, 0.0, noise);
        let estimate = solve(&s, false);
        prop_assert!(estimate.is_localized(), "{:?}", estimate.verdict);
        let error = pose_error(&estimate.pose.unwrap().isometry(), &s.truth);
        prop_assert!(error.rotation_deg < 0.1 && error.translation_m < 0.01, "{error:?}");
        let median = estimate.reprojection_error_px.unwrap().median;
        prop_assert!(median < 1.5 * noise, "median error {median} px at noise {noise} px");
    }

    #[test]
    fn inliers_are_found_among_outliers(
        seed in any::<u64>(),
        outliers in 0.5f64..0.85,
        with_uncertainties in any::<bool>(),
    ) {
        let s = scene(seed, 1200, outliers, 1.0);
        let estimate = solve(&s, with_uncertainties);
        prop_assert!(estimate.is_localized(), "{:?}", estimate.verdict);
        let error = pose_error(&estimate.pose.unwrap().isometry(), &s.truth);
        prop_assert!(error.rotation_deg < 0.2 && error.translation_m < 0.02, "{error:?}");
        let true_inliers = s.inlier.iter().filter(|i| **i).count();
        // The 6 px threshold misses few noisy inliers and admits few chance outliers.
        let found = estimate.inliers as f64 / true_inliers as f64;
        prop_assert!((0.97..1.03).contains(&found), "{} inliers found of {true_inliers}", estimate.inliers);
    }

    #[test]
    fn pure_outliers_are_not_localized(seed in any::<u64>(), n in 100usize..2000) {
        let s = scene(seed, n, 1.0, 0.0);
        let estimate = solve(&s, false);
        prop_assert!(!estimate.is_localized(), "{:?}", estimate);
        prop_assert!(estimate.pose.is_none());
    }
}

#[test]
fn same_seed_same_result_on_any_thread_count() {
    let s = scene(11, 2400, 0.7, 1.0);
    let run = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let options = RansacOptions { seed, ..RansacOptions::default() };
        pool.install(|| solve_pose(&s.correspondences(false), &CAMERA, &options).unwrap())
    };
    let one = run(1, 3);
    let mut two = run(2, 3);
    let mut again = run(4, 3);
    // Everything but the timings must agree bit for bit.
    two.time_ms = one.time_ms;
    again.time_ms = one.time_ms;
    assert_eq!(one, two);
    assert_eq!(one, again);
    assert_ne!(one.iterations, 0);
}

#[test]
fn few_inliers_in_a_patch_are_not_trusted() {
    // 40 correct correspondences squeezed into a 6x6 px patch, far from everything else.
    let mut s = scene(5, 400, 0.9, 0.0);
    let keep: Vec<usize> = (0..s.pixels.len()).filter(|&i| s.inlier[i]).collect();
    for &i in &keep {
        let world = nalgebra::Point3::from(s.points[i]);
        let camera = s.truth.inverse() * world;
        let depth = camera.z;
        let (u, v) = (320.0 + (i % 6) as f64, 240.0 + ((i / 6) % 6) as f64);
        let moved = s.truth * CAMERA.unproject(u, v, depth);
        s.pixels[i] = [u, v];
        s.points[i] = [moved.x, moved.y, moved.z];
    }
    let estimate = solve(&s, false);
    assert!(
        matches!(
            estimate.verdict,
            Verdict::NotLocalized { reason: NotLocalizedReason::ClusteredInliers { .. } }
        ),
        "{estimate:?}"
    );
    assert!(estimate.pose.is_none());
}

fn refused(pixels: &[[f64; 2]], points: &[[f64; 3]], intrinsics: &Intrinsics) -> String {
    let input = Correspondences { pixels, points, uncertainties: None };
    match solve_pose(&input, intrinsics, &RansacOptions::default()) {
        Err(Error::InvalidInput(message)) => message,
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

#[test]
fn unusable_input_is_an_error() {
    let s = scene(1, 50, 0.0, 0.0);
    let (px, pt) = (&s.pixels[..], &s.points[..]);
    assert!(refused(&px[..3], &pt[..3], &CAMERA).contains("3 correspondences"));
    assert!(refused(px, &pt[..40], &CAMERA).contains("50 pixels but 40"));

    let mut nan = s.pixels.clone();
    nan[7][1] = f64::NAN;
    assert!(refused(&nan, pt, &CAMERA).contains("pixel 7"));
    let mut inf = s.points.clone();
    inf[9][2] = f64::INFINITY;
    assert!(refused(px, &inf, &CAMERA).contains("scene point 9"));

    for bad in [0.0, -525.0, f64::NAN] {
        let intrinsics = Intrinsics { fx: bad, ..CAMERA };
        assert!(
            refused(px, pt, &intrinsics).contains("intrinsics")
                || refused(px, pt, &intrinsics).contains("focal")
        );
    }

    let coincident = vec![[1.0, 2.0, 3.0]; 50];
    assert!(refused(px, &coincident, &CAMERA).contains("coincide"));
    let collinear: Vec<[f64; 3]> =
        (0..50).map(|i| [i as f64 * 0.1, 1.0 + i as f64 * 0.05, -2.0]).collect();
    assert!(refused(px, &collinear, &CAMERA).contains("collinear"));
    let same_pixel = vec![[100.0, 100.0]; 50];
    assert!(refused(&same_pixel, pt, &CAMERA).contains("pixels coincide"));
    let pixel_line: Vec<[f64; 2]> = (0..50).map(|i| [i as f64 * 3.0, 10.0 + i as f64]).collect();
    assert!(refused(&pixel_line, pt, &CAMERA).contains("pixels are collinear"));

    let sigma = vec![-1.0; 50];
    let input = Correspondences { pixels: px, points: pt, uncertainties: Some(&sigma) };
    assert!(matches!(
        solve_pose(&input, &CAMERA, &RansacOptions::default()),
        Err(Error::InvalidInput(_))
    ));
    let options = RansacOptions { confidence: 1.0, ..RansacOptions::default() };
    assert!(matches!(
        solve_pose(&s.correspondences(false), &CAMERA, &options),
        Err(Error::InvalidInput(_))
    ));
}

#[test]
fn too_few_inliers_is_the_reason_for_noise() {
    let s = scene(2, 1000, 1.0, 0.0);
    let estimate = solve(&s, false);
    assert!(
        matches!(
            estimate.verdict,
            Verdict::NotLocalized { reason: NotLocalizedReason::TooFewInliers { .. } }
        ),
        "{:?}",
        estimate.verdict
    );
}

#[test]
fn uncertainty_order_cuts_the_hypotheses_at_high_outlier_ratios() {
    let s = scene(21, 1200, 0.9, 1.0);
    let ordered = solve(&s, true);
    let uniform = solve(&s, false);
    assert!(ordered.is_localized() && uniform.is_localized());
    assert!(
        ordered.iterations * 5 < uniform.iterations,
        "{} vs {}",
        ordered.iterations,
        uniform.iterations
    );
}

#[test]
fn misleading_uncertainties_slow_the_search_but_do_not_break_it() {
    let mut s = scene(22, 1200, 0.6, 1.0);
    // Inliers now look the least trustworthy.
    for (sigma, inlier) in s.uncertainties.iter_mut().zip(&s.inlier) {
        *sigma = if *inlier { 1.0 + *sigma } else { *sigma };
    }
    let estimate = solve(&s, true);
    assert!(estimate.is_localized(), "{:?}", estimate.verdict);
    let error = pose_error(&estimate.pose.unwrap().isometry(), &s.truth);
    assert!(error.rotation_deg < 0.2 && error.translation_m < 0.02, "{error:?}");
}
