//! The photometric scene map: sampled from a synthetic scene's training frames, stored in a
//! scene blob and read back, and the alignment that refines a solver's pose against it and
//! decides whether it can be trusted.

use std::path::PathBuf;

use candle_core::{DType, Device};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::{Dataset, Frame, Split};
use ofvl_model::localize::{
    AlignmentStart, CellPrediction, LocalizeOptions, check_with_map, solve,
};
use ofvl_model::net::{MultiSceneNet, NetConfig, export};
use ofvl_model::pose::metrics::pose_error;
use ofvl_model::pose::{CameraPose, NotLocalizedReason, Verdict, WorldToCamera};
use ofvl_model::scene_map::{
    AlignmentOptions, GrayImage, MapOptions, Query, SceneMap, align, relocalize,
};
use ofvl_model::synth::{SynthConfig, write_dataset};
use tempfile::TempDir;

/// Two synthetic rooms of 640x480 (two training sequences and a test sequence of 30 frames).
fn rooms() -> (TempDir, Vec<PathBuf>) {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { frames_per_sequence: 30, ..SynthConfig::default() };
    let scenes = write_dataset(dir.path(), 2, 41, &config, &|| {}).unwrap();
    (dir, scenes)
}

fn train_frames(scene: &PathBuf) -> Vec<Frame> {
    Dataset::open(scene, Split::Train).unwrap().frames
}

fn camera_to_world(motion: &WorldToCamera) -> Isometry3<f64> {
    CameraPose::from_world_to_camera(motion).isometry()
}

/// `pose` moved by `shift_m` along a fixed direction and turned by `turn_deg` about a fixed
/// axis (both in the camera's frame).
fn perturbed(pose: &Isometry3<f64>, shift_m: f64, turn_deg: f64) -> Isometry3<f64> {
    let axis = Vector3::new(0.3, 1.0, 0.2).normalize() * turn_deg.to_radians();
    let shift = Vector3::new(1.0, -0.4, 0.6).normalize() * shift_m;
    pose * Isometry3::from_parts(Translation3::from(shift), UnitQuaternion::new(axis))
}

#[test]
fn a_map_survives_its_blob() {
    let (_dir, scenes) = rooms();
    let map = SceneMap::build(&train_frames(&scenes[0]), &MapOptions::default()).unwrap();
    assert!(map.len() > 1000, "{} points", map.len());
    let net = MultiSceneNet::new(NetConfig::tiny(), &["room"], 0, &Device::Cpu).unwrap();
    let plain = export::scene_blob(&net, 0, DType::F32, None).unwrap();
    let with_map = export::scene_blob(&net, 0, DType::F32, Some(&map)).unwrap();
    let origin = std::path::Path::new("<test>");

    assert_eq!(SceneMap::from_blob(&with_map, origin).unwrap(), Some(map.clone()));
    assert_eq!(SceneMap::from_blob(&plain, origin).unwrap(), None);
    // The map is not network parameters, and the network loads the same from either blob.
    let count = |b: &[u8]| export::parameter_count(b, origin).unwrap();
    assert_eq!(count(&with_map), count(&plain));
    let shared = export::shared_blob(&net).unwrap();
    for blob in [&plain, &with_map] {
        let loaded =
            export::load((&shared, origin), &[("room", blob, origin)], &Device::Cpu).unwrap();
        assert_eq!(export::scene_blob(&loaded, 0, DType::F32, None).unwrap(), plain);
    }

    // A map with a part missing is refused, by the network loader too.
    let mut broken = map.tensors().unwrap();
    broken.remove("map.detail");
    let mut tensors = candle_core::safetensors::load_buffer(&plain, &Device::Cpu).unwrap();
    tensors.extend(broken);
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None).unwrap();
    let error = SceneMap::from_blob(&bytes, origin).unwrap_err().to_string();
    assert!(error.contains("incomplete map"), "{error}");
    let refused = export::load((&shared, origin), &[("room", &bytes, origin)], &Device::Cpu);
    assert!(refused.is_err());
}

#[test]
fn images_too_small_or_maps_too_sparse_give_no_alignment() {
    let map = SceneMap {
        points: vec![[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.0, 0.1, 2.0]],
        intensity: vec![10, 200, 90],
        detail: vec![128, 200, 60],
        focal_px: 262.5,
        keyframes: vec![WorldToCamera::default()],
    };
    let k = Intrinsics { fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 };
    let options = AlignmentOptions::default();
    let start = WorldToCamera::default();
    for (width, height) in [(1, 1), (4, 3), (640, 480)] {
        let image = GrayImage { width, height, data: vec![0.5; width * height] };
        let query = Query::new(&map, &image, &k, &options);
        let aligned = query.as_ref().and_then(|q| align(&map, q, &start, &options));
        assert!(aligned.is_none(), "{width}x{height}");
        let found = query.as_ref().and_then(|q| relocalize(&map, q, &[], &options));
        assert!(found.is_none(), "{width}x{height}");
    }
}

#[test]
fn alignment_brings_a_rough_pose_to_the_truth() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map = SceneMap::build(&frames, &MapOptions::default()).unwrap();
    let options = AlignmentOptions::default();
    // Frames the map did not sample (it takes every second one), from rough starts: each
    // comes to within a centimetre, and its detail correlates clearly with the map's (a
    // wrong pose gives about 0; this small capture's map is sparser than a real one's, so
    // its correlations run lower; the verdict is tested in `the_map_decides_the_verdict`).
    let required = 0.2;
    let (mut tried, mut correlated) = (0, 0);
    for frame in frames.iter().skip(1).step_by(10) {
        let image = GrayImage::from_rgb(&frame.load_color().unwrap());
        let query = Query::new(&map, &image, &frame.intrinsics, &options).unwrap();
        let start = WorldToCamera::from_camera_to_world(&perturbed(&frame.pose, 0.05, 2.0));
        let aligned = align(&map, &query, &start, &options).unwrap();
        let error = pose_error(&camera_to_world(&aligned.pose), &frame.pose);
        assert!(
            error.translation_m < 0.01 && error.rotation_deg < 0.5,
            "{}: {error:?}",
            frame.color_path.display()
        );
        tried += 1;
        correlated += usize::from(aligned.correlation >= required);
    }
    assert!(tried >= 5 && correlated + 1 >= tried, "{correlated} of {tried} correlate");
}

#[test]
fn a_frame_is_found_from_the_keyframes_alone() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map = SceneMap::build(&frames, &MapOptions { max_keyframes: 30, ..MapOptions::default() })
        .unwrap();
    assert_eq!(map.keyframes.len(), 30);
    // A frame between keyframes (they are every 2nd of 60), with no start pose at all.
    let frame = &frames[27];
    let image = GrayImage::from_rgb(&frame.load_color().unwrap());
    let options = AlignmentOptions::default();
    let query = Query::new(&map, &image, &frame.intrinsics, &options).unwrap();
    let found = relocalize(&map, &query, &[], &options).unwrap();
    let error = pose_error(&camera_to_world(&found.pose), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
}

/// The network's output for `frame` as if it were exact: its ground-truth coordinates, with
/// an uncertainty so high that the solver's own check refuses the pose.
fn doubted_prediction(frame: &Frame) -> CellPrediction {
    let grid = frame.scene_coordinates().unwrap();
    let coords = grid
        .coords
        .iter()
        .zip(&grid.valid)
        .map(|(c, &valid)| if valid { *c } else { [f32::NAN; 3] })
        .collect::<Vec<_>>();
    CellPrediction {
        intrinsics: frame.intrinsics,
        rows: grid.height,
        cols: grid.width,
        sigma: vec![0.6; coords.len()],
        coords,
    }
}

#[test]
fn the_map_decides_the_verdict() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map = SceneMap::build(&frames, &MapOptions::default()).unwrap();
    let options = LocalizeOptions::default();
    let frame = &frames[15];
    let rgb = frame.load_color().unwrap();

    // The solver doubts the coordinates; the map's evidence localizes the frame.
    let prediction = doubted_prediction(frame);
    let mut estimate = solve(&prediction, &options).unwrap();
    assert!(matches!(
        estimate.verdict,
        Verdict::NotLocalized { reason: NotLocalizedReason::UncertainCoordinates { .. } }
    ));
    let check = check_with_map(&mut estimate, &prediction, &map, &rgb, &frame.intrinsics, &options)
        .unwrap()
        .unwrap();
    assert_eq!(estimate.verdict, Verdict::Localized, "{check:?}");
    let error = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");

    // The same coordinates with another room's image: no pose.
    let other = &train_frames(&scenes[1])[15];
    let other_rgb = other.load_color().unwrap();
    let mut estimate = solve(&prediction, &options).unwrap();
    let check =
        check_with_map(&mut estimate, &prediction, &map, &other_rgb, &frame.intrinsics, &options)
            .unwrap();
    assert!(estimate.pose.is_none(), "{check:?}");
    assert!(matches!(
        estimate.verdict,
        Verdict::NotLocalized {
            reason: NotLocalizedReason::ImageMismatch { .. }
                | NotLocalizedReason::MapNotVisible { .. }
        }
    ));
}

#[test]
fn a_pose_the_solver_missed_is_found_among_the_other_hypotheses() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    // No keyframes: only the network's other hypotheses can lead the search to the truth.
    let map = SceneMap {
        keyframes: Vec::new(),
        ..SceneMap::build(&frames, &MapOptions::default()).unwrap()
    };
    let options = LocalizeOptions::default();
    let frame = &frames[15];
    let rgb = frame.load_color().unwrap();
    // The left 60 % of the columns predict coordinates a metre off, all consistently (one
    // rigid shift): RANSAC's best pose follows them; the right 40 % are exact.
    let mut prediction = doubted_prediction(frame);
    prediction.sigma.fill(0.05);
    let shifted_columns = prediction.cols * 3 / 5;
    for (index, point) in prediction.coords.iter_mut().enumerate() {
        if index % prediction.cols < shifted_columns {
            point[0] += 1.0;
        }
    }
    let mut estimate = solve(&prediction, &options).unwrap();
    let solver = camera_to_world(&estimate.candidate.unwrap());
    assert!(pose_error(&solver, &frame.pose).translation_m > 0.5, "the solver follows the shift");
    let check = check_with_map(&mut estimate, &prediction, &map, &rgb, &frame.intrinsics, &options)
        .unwrap()
        .unwrap();
    assert_eq!(
        (estimate.verdict.clone(), check.start),
        (Verdict::Localized, AlignmentStart::Search)
    );
    let error = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
}
