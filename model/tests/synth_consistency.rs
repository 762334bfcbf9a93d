//! Rendered depth is consistent across views: a world point seen in two frames of a scene
//! gets the same scene coordinate within 1 cm. Goes through the files, so it also checks the
//! writer's depth and pose formats and the loader's reading of them.

use nalgebra::{Point3, Vector3};
use ofvl_model::dataset::{Dataset, DepthMap, Frame, Split};
use ofvl_model::synth::{SynthConfig, write_dataset};

/// Only pixels of frame A that land this close to a pixel centre of frame B are compared,
/// so B's depth is read where A's point is, not half a pixel away.
const SUBPIXEL: f64 = 0.05;

fn world_point(frame: &Frame, depth: &DepthMap, x: i64, y: i64) -> Option<Point3<f64>> {
    let z = depth.get(x, y)? as f64;
    Some(frame.pose * frame.intrinsics.unproject(x as f64, y as f64, z))
}

/// (points compared, points within 1 cm) between frames `a` and `b`.
fn compare(a: &Frame, b: &Frame) -> (usize, usize) {
    let (depth_a, depth_b) = (a.load_depth().unwrap(), b.load_depth().unwrap());
    let (mut compared, mut agreeing) = (0, 0);
    for y in 0..a.height as i64 {
        for x in 0..a.width as i64 {
            let Some(point) = world_point(a, &depth_a, x, y) else { continue };
            let in_b = b.pose.inverse() * point;
            let Some(pixel) = b.intrinsics.project(&in_b) else { continue };
            let (u, v) = (pixel.x.round(), pixel.y.round());
            if (pixel.x - u).abs() > SUBPIXEL || (pixel.y - v).abs() > SUBPIXEL {
                continue;
            }
            let Some(seen) = world_point(b, &depth_b, u as i64, v as i64) else { continue };
            let depth_seen = (b.pose.inverse() * seen).z;
            if depth_seen < in_b.z - 0.05 {
                continue; // B sees something in front of A's point: occluded, not comparable.
            }
            compared += 1;
            let error: Vector3<f64> = seen - point;
            agreeing += usize::from(error.norm() < 0.01);
        }
    }
    (compared, agreeing)
}

#[test]
fn a_world_point_gets_the_same_coordinate_in_two_views() {
    let dir = tempfile::tempdir().unwrap();
    let config =
        SynthConfig { width: 160, height: 120, frames_per_sequence: 40, ..Default::default() };
    let scenes = write_dataset(dir.path(), 1, 11, &config, &|| {}).unwrap();
    let train = Dataset::open(&scenes[0], Split::Train).unwrap();
    let test = Dataset::open(&scenes[0], Split::Test).unwrap();
    assert_eq!((train.len(), test.len()), (80, 40));

    // Neighbouring frames of a path, and the closest train frame of a test frame.
    let mut pairs: Vec<(&Frame, &Frame)> =
        (0..train.len() - 1).step_by(7).map(|i| (&train.frames[i], &train.frames[i + 1])).collect();
    for test_frame in test.frames.iter().step_by(10) {
        let distance =
            |f: &&Frame| (f.pose.translation.vector - test_frame.pose.translation.vector).norm();
        let nearest =
            train.frames.iter().min_by(|p, q| distance(p).total_cmp(&distance(q))).unwrap();
        pairs.push((test_frame, nearest));
    }
    let (mut compared, mut agreeing) = (0, 0);
    for (a, b) in pairs {
        let (c, g) = compare(a, b);
        compared += c;
        agreeing += g;
    }
    assert!(compared > 500, "only {compared} points seen in both views");
    let share = agreeing as f64 / compared as f64;
    assert!(share > 0.97, "{agreeing} of {compared} points agree within 1 cm");
}
