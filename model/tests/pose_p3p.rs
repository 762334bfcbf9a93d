//! Lambda Twist P3P: the true pose is always among the solutions, and every solution
//! explains the three bearings.

mod pose_support;

use nalgebra::Vector3;
use ofvl_model::pose::WorldToCamera;
use ofvl_model::pose::p3p::lambda_twist;
use pose_support::{CAMERA, HEIGHT, WIDTH, random_pose, rng};
use proptest::prelude::*;
use rand::Rng;

struct Problem {
    truth: WorldToCamera,
    bearings: [Vector3<f64>; 3],
    points: [Vector3<f64>; 3],
}

fn problem(seed: u64) -> Problem {
    let mut rng = rng(seed);
    let camera_to_world = random_pose(&mut rng);
    let world_to_camera = camera_to_world.inverse();
    let truth = WorldToCamera {
        rotation: world_to_camera.rotation.to_rotation_matrix().into_inner(),
        translation: world_to_camera.translation.vector,
    };
    let camera_points = [0; 3].map(|_| {
        let (u, v) = (rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT));
        CAMERA.unproject(u, v, rng.random_range(0.5..8.0)).coords
    });
    Problem {
        truth,
        bearings: camera_points.map(|c| c.normalize()),
        points: camera_points.map(|c| (camera_to_world * nalgebra::Point3::from(c)).coords),
    }
}

/// Frobenius distance of the rotations: about the angle in radians, and unlike acos of the
/// trace it does not lose half its digits near zero.
fn rotation_error(a: &WorldToCamera, b: &WorldToCamera) -> f64 {
    (a.rotation - b.rotation).norm()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn every_solution_explains_the_bearings(seed in any::<u64>()) {
        solutions_explain_the_bearings(seed)?;
    }
}

/// A draw whose depths Newton leaves off the distance equations: it once gave a solution with
/// `R^T R - I` at 1.2e-6 and another 0.07 off a rotation (found by the property above).
#[test]
fn a_near_degenerate_draw_gives_only_rigid_solutions() {
    solutions_explain_the_bearings(7_469_191_735_534_147_738).unwrap();
}

/// At most four solutions, each a rotation that puts the three points in front of the camera
/// on their bearings.
fn solutions_explain_the_bearings(seed: u64) -> Result<(), TestCaseError> {
    let p = problem(seed);
    let solutions = lambda_twist(&p.bearings, &p.points);
    prop_assert!(solutions.as_slice().len() <= 4);
    for s in solutions.as_slice() {
        let orthogonality =
            (s.rotation.transpose() * s.rotation - nalgebra::Matrix3::identity()).abs().max();
        prop_assert!(orthogonality < 1e-6, "R^T R - I = {orthogonality:e}");
        prop_assert!((s.rotation.determinant() - 1.0).abs() < 1e-6);
        for (y, x) in p.bearings.iter().zip(&p.points) {
            let c = s.rotation * x + s.translation;
            prop_assert!(c.z > 0.0);
            prop_assert!(c.normalize().dot(y) > 1.0 - 1e-9);
        }
    }
    Ok(())
}

/// Over many random problems the true pose is found to high precision in all but a
/// vanishing share of near-degenerate draws.
#[test]
fn true_pose_is_among_the_solutions() {
    let trials = 20_000;
    let mut missed = 0;
    for seed in 0..trials {
        let p = problem(seed);
        let scale = 1.0 + p.truth.translation.norm();
        let found = lambda_twist(&p.bearings, &p.points).as_slice().iter().any(|s| {
            rotation_error(s, &p.truth) < 1e-6
                && (s.translation - p.truth.translation).norm() < 1e-6 * scale
        });
        missed += !found as u64;
    }
    assert!(missed * 5000 <= trials, "missed the true pose in {missed} of {trials} problems");
}

#[test]
fn collinear_or_coincident_points_give_no_solution() {
    let p = problem(7);
    let mid = (p.points[0] + p.points[1]) * 0.5;
    let collinear = [p.points[0], p.points[1], mid];
    assert!(lambda_twist(&p.bearings, &collinear).as_slice().is_empty());
    let coincident = [p.points[0]; 3];
    assert!(lambda_twist(&p.bearings, &coincident).as_slice().is_empty());
}
