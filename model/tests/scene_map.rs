//! The photometric scene map: sampled from a synthetic scene's training frames, stored in a
//! scene blob and read back, and the alignment that refines a solver's pose against it and
//! decides whether it can be trusted.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::{Dataset, Frame, Split};
use ofvl_model::localize::{
    AlignmentCheck, AlignmentStart, CellPrediction, LocalizeOptions, SceneModel, check_with_map,
    evaluate, solve,
};
use ofvl_model::net::{InferenceNet, MultiSceneNet, NetConfig, export};
use ofvl_model::pose::metrics::{PoseError, pose_error};
use ofvl_model::pose::{CameraPose, NotLocalizedReason, PoseEstimate, Verdict, WorldToCamera};
use ofvl_model::scene_map::{
    Alignment, AlignmentOptions, FeatureMatches, GrayImage, LazyViews, MapOptions, Query, SceneMap,
    Support, align, relocalize, wrong_pose_correlation,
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

/// Map options without the calibration of the far threshold: these tests align with fixed
/// thresholds, and the calibration's descents would take a minute per map.
fn uncalibrated() -> MapOptions {
    MapOptions { calibration_frames: 0, ..MapOptions::default() }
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
    // Calibrated on two frames (enough to store a measurement; the default's 24 take a minute).
    let options = MapOptions { calibration_frames: 2, ..MapOptions::default() };
    let map = SceneMap::build(&train_frames(&scenes[0]), &options).unwrap();
    assert!(map.len() > 1000, "{} points", map.len());
    assert!(map.wrong_pose_correlation.is_some(), "nothing measured");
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

    // Every point has its coarse levels' brightness; a map written before they existed
    // loads, its own brightness standing in on every level; a misshapen one is refused.
    assert_eq!(map.intensity_coarse.len(), map.len());
    assert!(map.intensity_coarse.iter().zip(&map.intensity).any(|(c, i)| c[1] != *i));
    let with = |coarse: Option<Tensor>| {
        let mut tensors = candle_core::safetensors::load_buffer(&with_map, &Device::Cpu).unwrap();
        tensors.remove("map.intensity_coarse");
        tensors.extend(coarse.map(|t| ("map.intensity_coarse".to_string(), t)));
        safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None).unwrap()
    };
    let old = SceneMap::from_blob(&with(None), origin).unwrap().unwrap();
    assert!(old.intensity_coarse.is_empty());
    assert_eq!(old.intensity_at(7, 2), old.intensity[7]);
    assert_eq!(map.intensity_at(7, 2), map.intensity_coarse[7][1]);
    let misshapen = Tensor::zeros((map.len(), 1), DType::U8, &Device::Cpu).unwrap();
    let error = SceneMap::from_blob(&with(Some(misshapen)), origin).unwrap_err().to_string();
    assert!(error.contains("map.intensity_coarse"), "{error}");

    // The points are stored as i16 steps of their grid; a map written before, with f32
    // points, loads the same points. Features come with their descriptors or not at all.
    let stored = candle_core::safetensors::load_buffer(&with_map, &Device::Cpu).unwrap();
    assert_eq!(stored["map.points"].dtype(), DType::I16);
    assert!(map.features.len() > 100, "{} features", map.features.len());
    let rewritten = |edit: &dyn Fn(&mut std::collections::HashMap<String, Tensor>)| {
        let mut tensors = stored.clone();
        edit(&mut tensors);
        let bytes =
            safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None).unwrap();
        SceneMap::from_blob(&bytes, origin)
    };
    let as_f32 = rewritten(&|tensors| {
        let flat: Vec<f32> = map.points.iter().flatten().copied().collect();
        let points = Tensor::from_vec(flat, (map.len(), 3), &Device::Cpu).unwrap();
        tensors.insert("map.points".into(), points);
        tensors.remove("map.points_origin");
        tensors.remove("map.points_step");
    });
    assert_eq!(as_f32.unwrap(), Some(map.clone()));
    let without_grid = rewritten(&|tensors| {
        tensors.remove("map.points_step");
    });
    assert!(without_grid.unwrap_err().to_string().contains("map.points_step"));
    let without_features = rewritten(&|tensors| {
        tensors.remove("map.feature_points");
        tensors.remove("map.feature_descriptors");
    });
    assert!(without_features.unwrap().unwrap().features.is_empty());
    // Which points count in the verdict: stored per point; a map written before, without
    // them, counts every point; a misshapen list is refused.
    assert_eq!(map.detail_repeatable.len(), map.len());
    let counted = map.detail_repeatable.iter().filter(|r| **r).count();
    assert!(counted > map.len() / 2 && counted < map.len(), "{counted} of {} count", map.len());
    let without_flags = rewritten(&|tensors| {
        tensors.remove("map.detail_repeatable");
    });
    let old = without_flags.unwrap().unwrap();
    assert!(old.detail_repeatable.is_empty() && (0..old.len()).all(|i| old.counts_in_verdict(i)));
    let misshapen_flags = rewritten(&|tensors| {
        let flags = Tensor::zeros(map.len() + 1, DType::U8, &Device::Cpu).unwrap();
        tensors.insert("map.detail_repeatable".into(), flags);
    });
    assert!(misshapen_flags.unwrap_err().to_string().contains("map.detail_repeatable"));
    let half_features = rewritten(&|tensors| {
        tensors.remove("map.feature_descriptors");
    });
    assert!(half_features.unwrap_err().to_string().contains("map.feature_descriptors"));
}

#[test]
fn a_map_keeps_fewer_features_to_fit_its_bytes() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let full = SceneMap::build(&frames, &uncalibrated()).unwrap();
    let bytes = full.stored_bytes().unwrap();
    assert!(bytes <= MapOptions::default().max_bytes, "{bytes} bytes");
    // Room for half the features: the points stay, every other feature goes.
    let without = SceneMap { features: Vec::new(), ..full.clone() }.stored_bytes().unwrap();
    let per_feature = (bytes - without) / full.features.len();
    let budget = bytes - full.features.len() / 2 * per_feature;
    let cut =
        SceneMap::build(&frames, &MapOptions { max_bytes: budget, ..uncalibrated() }).unwrap();
    // The calibration's measurement, stored after the features are chosen, fits too.
    let calibrated = SceneMap { wrong_pose_correlation: Some(0.3), ..cut.clone() };
    assert!(calibrated.stored_bytes().unwrap() <= budget);
    assert_eq!(cut.points, full.points);
    let kept = cut.features.len();
    assert!(kept > 0 && kept <= full.features.len() / 2, "{kept} of {}", full.features.len());

    // A shipped scene's own tensors and the fullest map fit in 2 MB.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/base/scenes/room-a0.safetensors");
    let scene_bytes = std::fs::metadata(shipped).unwrap().len() as usize;
    assert!(scene_bytes + MapOptions::default().max_bytes <= 2_000_000, "{scene_bytes}");
}

#[test]
fn a_calibration_out_of_range_is_refused() {
    let map = SceneMap {
        points: vec![[0.0, 0.0, 2.0]],
        intensity: vec![10],
        intensity_coarse: vec![[10, 10]],
        detail: vec![128],
        detail_repeatable: Vec::new(),
        focal_px: 262.5,
        keyframes: vec![WorldToCamera::default()],
        wrong_pose_correlation: Some(0.3),
        features: Vec::new(),
        views: LazyViews::default(),
    };
    let origin = std::path::Path::new("<test>");
    let blob = |tensors: &std::collections::BTreeMap<String, Tensor>| {
        safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None).unwrap()
    };
    let mut tensors = map.tensors().unwrap();
    assert_eq!(SceneMap::from_blob(&blob(&tensors), origin).unwrap(), Some(map.clone()));
    let device = &Device::Cpu;
    for bad in [
        Tensor::from_vec(vec![2.0f32], 1, device),
        Tensor::from_vec(vec![f32::NAN], 1, device),
        Tensor::from_vec(vec![0.1f32, 0.2], 2, device),
        Tensor::from_vec(vec![0.1f64], 1, device),
    ] {
        tensors.insert("map.wrong_pose_correlation".into(), bad.unwrap());
        let error = SceneMap::from_blob(&blob(&tensors), origin).unwrap_err().to_string();
        assert!(error.contains("map.wrong_pose_correlation"), "{error}");
    }
    // A map's optional part alone is a map that lost the rest, not a blob without a map.
    for part in ["map.wrong_pose_correlation", "map.intensity_coarse"] {
        let mut lone = map.tensors().unwrap();
        lone.retain(|name, _| name == part);
        let error = SceneMap::from_blob(&blob(&lone), origin).unwrap_err().to_string();
        assert!(error.contains(&format!("{part} without a map")), "{error}");
    }
}

#[test]
fn images_too_small_or_maps_too_sparse_give_no_alignment() {
    let map = SceneMap {
        points: vec![[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.0, 0.1, 2.0]],
        intensity: vec![10, 200, 90],
        intensity_coarse: Vec::new(),
        detail: vec![128, 200, 60],
        detail_repeatable: Vec::new(),
        focal_px: 262.5,
        keyframes: vec![WorldToCamera::default()],
        wrong_pose_correlation: None,
        features: Vec::new(),
        views: LazyViews::default(),
    };
    let k = Intrinsics { fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 };
    let options = AlignmentOptions::default();
    let start = WorldToCamera::default();
    for (width, height) in [(1, 1), (4, 3), (640, 480)] {
        let image = GrayImage { width, height, data: vec![0.5; width * height] };
        let query = Query::new(&map, &image, &k, &options);
        let aligned = query.as_ref().and_then(|q| align(&map, q, &start, &options));
        assert!(aligned.is_none(), "{width}x{height}");
        let found =
            query.as_ref().and_then(|q| relocalize(&map, q, &Support::default(), None, &options));
        assert!(found.is_none(), "{width}x{height}");
    }
}

#[test]
fn alignment_brings_a_rough_pose_to_the_truth() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map = SceneMap::build(&frames, &uncalibrated()).unwrap();
    let options = AlignmentOptions::default();
    // Frames the map did not sample (it takes every second one), from rough starts: all
    // but one come to within a centimetre, and their detail correlates clearly with the
    // map's (a wrong pose gives about 0; this small capture's map is sparser than a real
    // one's, so its correlations run lower; the verdict is tested in
    // `the_map_decides_the_verdict`). One may be lost, but then the verdict refuses it:
    // frame 11 (a tiled wall, a plain pillar and cylinder) lands 40 cm off since the
    // coarse levels compare the map's blurred brightness (docs/scene-map.md).
    let required = 0.2;
    let (mut tried, mut correlated, mut lost) = (0, 0, 0);
    for frame in frames.iter().skip(1).step_by(10) {
        let image = GrayImage::from_rgb(&frame.load_color().unwrap());
        let query = Query::new(&map, &image, &frame.intrinsics, &options).unwrap();
        let start = WorldToCamera::from_camera_to_world(&perturbed(&frame.pose, 0.05, 2.0));
        let aligned = align(&map, &query, &start, &options).unwrap();
        let error = pose_error(&camera_to_world(&aligned.pose), &frame.pose);
        tried += 1;
        if error.translation_m < 0.01 && error.rotation_deg < 0.5 {
            correlated += usize::from(aligned.correlation >= required);
        } else {
            lost += 1;
            assert!(
                aligned.correlation < options.min_correlation,
                "{} is {error:?} off at {}",
                frame.color_path.display(),
                aligned.correlation
            );
        }
    }
    assert!(tried >= 5 && lost <= 1, "{lost} of {tried} lost");
    assert!(correlated + 1 >= tried, "{correlated} of {tried} correlate");
}

#[test]
fn a_frame_is_found_from_the_keyframes_alone() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map =
        SceneMap::build(&frames, &MapOptions { max_keyframes: 30, ..uncalibrated() }).unwrap();
    assert_eq!(map.keyframes.len(), 30);
    // A frame between keyframes (they are every 2nd of 60), with no start pose at all.
    let frame = &frames[27];
    let image = GrayImage::from_rgb(&frame.load_color().unwrap());
    let options = AlignmentOptions::default();
    let query = Query::new(&map, &image, &frame.intrinsics, &options).unwrap();
    let found = relocalize(&map, &query, &Support::default(), None, &options).unwrap();
    let error = pose_error(&camera_to_world(&found.pose), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
}

/// The map of `frames` whose only keyframes stand beside `frame`'s camera looking elsewhere
/// (turned about the rooms' up, +z).
fn map_looking_away_from(frames: &[Frame], frame: &Frame) -> SceneMap {
    let keyframes = [90.0f64, 180.0].map(|deg| {
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians());
        let centre = frame.pose.translation.vector + Vector3::new(0.2, -0.15, 0.05);
        let pose = Isometry3::from_parts(Translation3::from(centre), turn * frame.pose.rotation);
        WorldToCamera::from_camera_to_world(&pose)
    });
    SceneMap { keyframes: keyframes.to_vec(), ..SceneMap::build(frames, &uncalibrated()).unwrap() }
}

#[test]
fn a_frame_that_no_keyframe_looks_like_is_found_from_the_maps_views() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let frame = &frames[27];
    // The only keyframes stand beside the frame's camera looking elsewhere: a search about
    // them alone does not reach the frame's view.
    let map = map_looking_away_from(&frames, frame);
    let options = AlignmentOptions::default();
    let no_views = AlignmentOptions { retrieved_views: 0, free_space_views: 0, ..options.clone() };
    let missed = relocalized(&map, frame, &no_views);
    assert!(missed.is_none_or(|e| e.translation_m > 0.1), "{missed:?}");
    // Found from a view of the map at a keyframe's position (whether the image alone carries
    // it is the verdict's business: this frame's true pose scores 0.23).
    let keyframes_views = AlignmentOptions { free_space_views: 0, ..options.clone() };
    for options in [keyframes_views, options] {
        let error = relocalized(&map, frame, &options).unwrap();
        assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
    }
}

/// The error of the pose `map` relocalizes `frame` to from no support but its own starts
/// (keyframes, views), if it aligns any.
fn relocalized(map: &SceneMap, frame: &Frame, options: &AlignmentOptions) -> Option<PoseError> {
    let image = GrayImage::from_rgb(&frame.load_color().unwrap());
    let query = Query::new(map, &image, &frame.intrinsics, options).unwrap();
    let found = relocalize(map, &query, &Support::default(), None, options)?;
    Some(pose_error(&camera_to_world(&found.pose), &frame.pose))
}

#[test]
fn a_frame_far_from_every_keyframe_is_found_from_views_across_the_room() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let frame = &frames[27];
    // The only keyframes stand at the training camera farthest from the frame's, looking
    // two ways (turned about the rooms' up, +z): views from there are too far away to climb
    // to the frame's; views from positions across the room are not.
    let centre = |f: &Frame| f.pose.translation.vector;
    let distance = |f: &Frame| (centre(f) - centre(frame)).norm();
    let farthest = frames.iter().max_by(|a, b| distance(a).total_cmp(&distance(b))).unwrap();
    assert!(distance(farthest) > 1.5, "the farthest camera is {:.2} m away", distance(farthest));
    let keyframes = [0.0f64, 90.0].map(|deg| {
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians());
        let pose = Isometry3::from_parts(
            Translation3::from(centre(farthest)),
            turn * farthest.pose.rotation,
        );
        WorldToCamera::from_camera_to_world(&pose)
    });
    let map = SceneMap {
        keyframes: keyframes.to_vec(),
        ..SceneMap::build(&frames, &uncalibrated()).unwrap()
    };
    let options = AlignmentOptions::default();
    let keyframes_views = AlignmentOptions { free_space_views: 0, ..options.clone() };
    let missed = relocalized(&map, frame, &keyframes_views);
    assert!(missed.is_none_or(|e| e.translation_m > 0.1), "{missed:?}");
    let error = relocalized(&map, frame, &options).unwrap();
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
}

#[test]
fn a_frame_whose_views_no_start_reaches_is_found_from_the_maps_features() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let frame = &frames[27];
    // The only keyframes look elsewhere, and no view of the map is tried: no start of the
    // search reaches the frame's view.
    let map = map_looking_away_from(&frames, frame);
    let image = GrayImage::from_rgb(&frame.load_color().unwrap());
    let options =
        AlignmentOptions { retrieved_views: 0, free_space_views: 0, ..Default::default() };
    let query = Query::new(&map, &image, &frame.intrinsics, &options).unwrap();
    let error = |pose: &WorldToCamera| pose_error(&camera_to_world(pose), &frame.pose);
    let missed = relocalize(&map, &query, &Support::default(), None, &options);
    assert!(missed.is_none_or(|a| error(&a.pose).translation_m > 0.1), "{missed:?}");

    // The frame's corners matched to the map's (the map samples every 2nd frame, not this
    // one) put the camera within centimetres, and the descent from there to the truth.
    let features = FeatureMatches::new(&map, &image, &frame.intrinsics);
    let matched = features.pose().expect("a matched pose");
    assert!(error(&matched).translation_m < 0.05, "{:?}", error(&matched));
    let support =
        Support { matched: Some(&matched), features: Some(&features), ..Support::default() };
    let found = relocalize(&map, &query, &support, None, &options).unwrap();
    let found_error = error(&found.pose);
    assert!(found_error.translation_m < 0.01 && found_error.rotation_deg < 0.5, "{found_error:?}");
    // Near the matched pose the hypotheses' threshold applies, and with this many of the
    // matched corners agreeing the lower one of a corroborated pose.
    assert_eq!(found.required, options.min_correlation_corroborated);
    // The matched corners agree with the pose found, and few with the camera 0.3 m aside
    // (what would single out the pose against such a copy of the view).
    let aside = WorldToCamera {
        translation: found.pose.translation - Vector3::new(0.3, 0.0, 0.0),
        ..found.pose
    };
    let agreeing = found.agreeing.expect("the corners were matched");
    assert!(agreeing >= 15, "{agreeing} corners agree");
    assert!(features.agreeing(&aside) * 3 <= agreeing, "{}", features.agreeing(&aside));
    // So the corners speak against the pose aside (which a settling pose is checked
    // against), not against the one found, nor against the pose aside where it would take
    // more of them than agree.
    let distinct = |a: &WorldToCamera, b: &WorldToCamera| options.distinct(a, b);
    assert!(features.contradict(&matched, &aside, agreeing / 2, distinct));
    assert!(!features.contradict(&matched, &found.pose, agreeing / 2, distinct));
    assert!(!features.contradict(&matched, &aside, 1000, distinct));

    // A map without features gives no matched pose.
    let plain = SceneMap { features: Vec::new(), ..map.clone() };
    assert!(FeatureMatches::new(&plain, &image, &frame.intrinsics).pose().is_none());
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

/// `prediction` solved and checked against `map` with `frame`'s image `rgb`, no deadline.
fn solve_and_check(
    prediction: &CellPrediction,
    map: &SceneMap,
    rgb: &image::RgbImage,
    frame: &Frame,
    options: &LocalizeOptions,
) -> (PoseEstimate, AlignmentCheck) {
    let mut estimate = solve(prediction, options).unwrap();
    let check =
        check_with_map(&mut estimate, prediction, map, rgb, &frame.intrinsics, options, None)
            .unwrap()
            .expect("a query of enough pixels");
    (estimate, check)
}

#[test]
fn the_map_decides_the_verdict() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    let map = SceneMap::build(&frames, &uncalibrated()).unwrap();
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
    let check =
        check_with_map(&mut estimate, &prediction, &map, &rgb, &frame.intrinsics, &options, None)
            .unwrap()
            .unwrap();
    assert_eq!(estimate.verdict, Verdict::Localized, "{check:?}");
    let error = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");
    assert_eq!((check.start, check.corners_agreeing), (AlignmentStart::Solver, None));

    // With a settle bar no pose reaches, the solver's pass is weak: the search runs too (it
    // matches the corners), finds nothing distinct from it, and the pose stays the solver's.
    let unsettled = AlignmentOptions { settle_correlation: 1.01, ..options.alignment.clone() };
    let weak = LocalizeOptions { alignment: unsettled, ..options.clone() };
    let (estimate, check) = solve_and_check(&prediction, &map, &rgb, frame, &weak);
    assert_eq!(
        (estimate.verdict.clone(), check.start),
        (Verdict::Localized, AlignmentStart::Solver)
    );
    assert!(check.corners_agreeing.is_some(), "{check:?}");
    let weak_error = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert!(weak_error.translation_m < 0.01 && weak_error.rotation_deg < 0.5, "{weak_error:?}");

    // The same coordinates with another room's image: no pose.
    let other = &train_frames(&scenes[1])[15];
    let other_rgb = other.load_color().unwrap();
    let mut estimate = solve(&prediction, &options).unwrap();
    let check = check_with_map(
        &mut estimate,
        &prediction,
        &map,
        &other_rgb,
        &frame.intrinsics,
        &options,
        None,
    )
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
fn a_pose_the_solver_missed_is_found_among_the_other_hypotheses_within_the_time_budget() {
    let (_dir, scenes) = rooms();
    let frames = train_frames(&scenes[0]);
    // No keyframes: only the network's other hypotheses can lead the search to the truth.
    let map =
        SceneMap { keyframes: Vec::new(), ..SceneMap::build(&frames, &uncalibrated()).unwrap() };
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
    let (estimate, check) = solve_and_check(&prediction, &map, &rgb, frame, &options);
    let solver = camera_to_world(&estimate.candidate.unwrap());
    assert!(pose_error(&solver, &frame.pose).translation_m > 0.5, "the solver follows the shift");
    assert_eq!(
        (estimate.verdict.clone(), check.start),
        (Verdict::Localized, AlignmentStart::Search)
    );
    let error = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.5, "{error:?}");

    // A deadline that has passed stops the search before it starts: out of time, no pose.
    let budget = LocalizeOptions { time_budget_ms: Some(0), ..options.clone() };
    let mut estimate = solve(&prediction, &budget).unwrap();
    let deadline = budget.deadline(Instant::now());
    check_with_map(&mut estimate, &prediction, &map, &rgb, &frame.intrinsics, &budget, deadline)
        .unwrap();
    assert!(estimate.pose.is_none());
    assert_eq!(
        estimate.verdict,
        Verdict::NotLocalized { reason: NotLocalizedReason::OutOfTime { budget_ms: 0 } }
    );
    // A budget the search fits in changes nothing.
    let budget = LocalizeOptions { time_budget_ms: Some(600_000), ..options };
    let mut estimate = solve(&prediction, &budget).unwrap();
    let deadline = budget.deadline(Instant::now());
    check_with_map(&mut estimate, &prediction, &map, &rgb, &frame.intrinsics, &budget, deadline)
        .unwrap();
    assert_eq!(estimate.verdict, Verdict::Localized);
    let within = pose_error(&estimate.pose.unwrap().isometry(), &frame.pose);
    assert_eq!(within, error);
}

/// What the test wall shows: a wall at z = 4 m, 16 m wide and 3 m high, of 5 cm squares of
/// random brightness.
#[derive(Debug, Clone, Copy)]
enum Wall {
    /// Squares that never repeat.
    Unique,
    /// Wallpaper: the squares repeat every 10 along x (0.5 m).
    Wallpaper,
    /// The wallpaper with a picture on it, 0.6 m square, whose squares do not repeat.
    WallpaperWithPicture,
}

fn wall_brightness(x: f64, y: f64, wall: Wall) -> f32 {
    let (mut column, row) = ((x / 0.05).floor() as i64, (y / 0.05).floor() as i64);
    let on_picture = (0.4..1.0).contains(&x) && (-0.7..-0.1).contains(&y);
    match wall {
        Wall::Wallpaper => column = column.rem_euclid(10),
        Wall::WallpaperWithPicture if !on_picture => column = column.rem_euclid(10),
        _ => {}
    }
    let hash = (column.wrapping_mul(73_856_093) ^ row.wrapping_mul(19_349_663)) as u64;
    let mixed = hash.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    0.15 + 0.7 * (mixed % 1000) as f32 / 1000.0
}

/// The wall seen by an upright camera at `(x, 0, 0)` looking along +z.
fn wall_view(x: f64, k: &Intrinsics, wall: Wall) -> image::RgbImage {
    image::RgbImage::from_fn(320, 240, |u, v| {
        let (dx, dy) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
        let value = (255.0 * wall_brightness(x + 4.0 * dx, 4.0 * dy, wall)).round() as u8;
        image::Rgb([value; 3])
    })
}

/// The wall's map: a point every 2 cm, its detail taken from a view straight at it (one
/// camera every 2 m along the wall).
fn wall_map(k: &Intrinsics, wall: Wall) -> SceneMap {
    let views: Vec<GrayImage> = (-4..=4)
        .map(|c| {
            let view = GrayImage::from_rgb(&wall_view(f64::from(c) * 2.0, k, wall));
            ofvl_model::scene_map::detail_image(&view)
        })
        .collect();
    let mut map = SceneMap {
        points: Vec::new(),
        intensity: Vec::new(),
        intensity_coarse: Vec::new(),
        detail: Vec::new(),
        detail_repeatable: Vec::new(),
        focal_px: k.fx as f32,
        keyframes: Vec::new(),
        wrong_pose_correlation: None,
        features: Vec::new(),
        views: LazyViews::default(),
    };
    for i in -400..400 {
        for j in -75..75 {
            let (x, y) = (f64::from(i) * 0.02 + 0.01, f64::from(j) * 0.02 + 0.01);
            let camera = (x / 2.0).round();
            let detail = &views[(camera + 4.0) as usize];
            let (u, v) = (k.fx * (x - 2.0 * camera) / 4.0 + k.cx, k.fy * y / 4.0 + k.cy);
            map.points.push([x as f32, y as f32, 4.0]);
            map.intensity.push((255.0 * wall_brightness(x, y, wall)).round() as u8);
            let d = detail.bilinear(u as f32, v as f32);
            map.detail.push((128.0 + 254.0 * d).round().clamp(0.0, 255.0) as u8);
        }
    }
    map
}

#[test]
fn a_view_of_wallpaper_that_repeats_is_ambiguous() {
    let k = Intrinsics { fx: 262.0, fy: 262.0, cx: 159.5, cy: 119.5 };
    // One descent: the rival can only come from the search beside the aligned pose.
    let options = AlignmentOptions { starts: 1, ..AlignmentOptions::default() };
    let truth = WorldToCamera::from_camera_to_world(&Isometry3::translation(0.2, 0.0, 0.0));
    // The network's hypothesis: 5 cm and a degree off.
    let hypothesis = WorldToCamera::from_camera_to_world(&perturbed(
        &Isometry3::translation(0.2, 0.0, 0.0),
        0.05,
        1.0,
    ));
    let hypotheses = std::slice::from_ref(&hypothesis);
    let support = Support { hypotheses, ..Support::default() };
    let align_view = |wall, support: &Support<'_>| {
        let map = wall_map(&k, wall);
        let image = GrayImage::from_rgb(&wall_view(0.2, &k, wall));
        let query = Query::new(&map, &image, &k, &options).unwrap();
        relocalize(&map, &query, support, None, &options).unwrap()
    };

    // A wall that never repeats: the pose is found and trusted (one plane seen head-on
    // leaves a shift along it and a turn about the other axis nearly interchangeable, so
    // centimetres, not millimetres).
    let unique = align_view(Wall::Unique, &support);
    assert!(unique.trusted(), "{unique:?}");
    let error = pose_error(&camera_to_world(&unique.pose), &camera_to_world(&truth));
    assert!(error.translation_m < 0.04 && error.rotation_deg < 0.5, "{error:?}");

    // Wallpaper that repeats every 0.5 m: the view fits each copy as well, and is refused.
    // So too when the search's pose is near the solver's and scores high: a pose found by
    // the search is always looked beside, never settled at once.
    let near_solver = Support { solver: Some(&hypothesis), hypotheses, ..Support::default() };
    for support in [&support, &near_solver] {
        let repeating = align_view(Wall::Wallpaper, support);
        assert!(repeating.passes(), "{repeating:?}");
        let rival = repeating.rival.expect("a copy a period along");
        let periods = rival.distance_m / 0.5;
        assert!(periods > 0.5 && (periods - periods.round()).abs() < 0.1, "{rival:?}");
        assert!(!repeating.trusted());
    }

    // A picture on the wallpaper: the copies a period along match the stripes but not the
    // picture's region of the view, and the pose that matches the whole view is trusted.
    let pictured = align_view(Wall::WallpaperWithPicture, &support);
    assert!(pictured.trusted(), "{pictured:?}");
    let error = pose_error(&camera_to_world(&pictured.pose), &camera_to_world(&truth));
    assert!(error.translation_m < 0.04 && error.rotation_deg < 0.5, "{error:?}");
}

#[test]
fn a_weak_pass_near_the_solvers_pose_competes_with_the_search() {
    let k = Intrinsics { fx: 262.0, fy: 262.0, cx: 159.5, cy: 119.5 };
    let options = AlignmentOptions::default();
    let map = wall_map(&k, Wall::Unique);
    let image = GrayImage::from_rgb(&wall_view(0.2, &k, Wall::Unique));
    let query = Query::new(&map, &image, &k, &options).unwrap();
    let at = |x: f64| WorldToCamera::from_camera_to_world(&Isometry3::translation(x, 0.0, 0.0));
    let truth = at(0.2);
    // What the solver's descents passed at: a pose just over the threshold near the
    // solver's, below the settle bar.
    let weak_at = |pose: WorldToCamera| Alignment {
        pose,
        correlation: 0.26,
        worst_region: 0.26,
        required: 0.25,
        points: 20_000,
        agreeing: None,
        required_points: 1000,
        near_solver: true,
        rival: None,
        cut_short: false,
    };
    let error =
        |found: &Alignment| pose_error(&camera_to_world(&found.pose), &camera_to_world(&truth));

    // A near miss 30 cm along the wall, the network's other hypothesis near the truth:
    // the search's pose matches far better and is the answer.
    let solver = at(0.5);
    let hypothesis =
        WorldToCamera::from_camera_to_world(&perturbed(&camera_to_world(&truth), 0.05, 1.0));
    let support = Support {
        solver: Some(&solver),
        hypotheses: std::slice::from_ref(&hypothesis),
        ..Support::default()
    };
    let found = relocalize(&map, &query, &support, Some(weak_at(solver)), &options).unwrap();
    assert!(found.trusted() && found.correlation > 0.5, "{found:?}");
    assert!(error(&found).translation_m < 0.04, "{:?}", error(&found));

    // A weak pass at the truth with no other start (no hypotheses, keyframes, views or
    // features): still the answer.
    let alone = Support { solver: Some(&truth), ..Support::default() };
    let no_views = AlignmentOptions { retrieved_views: 0, free_space_views: 0, ..options.clone() };
    let found = relocalize(&map, &query, &alone, Some(weak_at(truth)), &no_views).unwrap();
    assert!(found.trusted(), "{found:?}");
    assert!(error(&found).translation_m < 0.04, "{:?}", error(&found));
    assert!(relocalize(&map, &query, &alone, None, &no_views).is_none());
}

#[test]
fn the_truth_beside_a_refused_pose_of_the_search_is_found() {
    let k = Intrinsics { fx: 262.0, fy: 262.0, cx: 159.5, cy: 119.5 };
    let options =
        AlignmentOptions { retrieved_views: 0, free_space_views: 0, ..Default::default() };
    let map = wall_map(&k, Wall::Unique);
    let image = GrayImage::from_rgb(&wall_view(0.2, &k, Wall::Unique));
    let query = Query::new(&map, &image, &k, &options).unwrap();
    let at = |x: f64| WorldToCamera::from_camera_to_world(&Isometry3::translation(x, 0.0, 0.0));
    // The only start, 1.2 m along the wall from the truth: farther than its search turns
    // reach, so its descents end on the wall away from the truth, where nothing matches.
    let start = at(1.4);
    let support = Support { hypotheses: std::slice::from_ref(&start), ..Support::default() };
    let found = relocalize(&map, &query, &support, None, &options).unwrap();
    // The descents from around that refused pose reach the truth, which passes the bar of
    // a pose found so.
    assert!(found.trusted() && found.required >= options.min_correlation_around, "{found:?}");
    let error = pose_error(&camera_to_world(&found.pose), &camera_to_world(&at(0.2)));
    assert!(error.translation_m < 0.04 && error.rotation_deg < 0.5, "{error:?}");
    // Under a bar that no pose found around reaches, nothing the search found passes (nor
    // stands alone).
    let unreachable = AlignmentOptions {
        min_correlation_around: 2.0,
        min_correlation_alone: 2.0,
        ..options.clone()
    };
    let refused = relocalize(&map, &query, &support, None, &unreachable).unwrap();
    assert!(!refused.passes(), "{refused:?}");
}

#[test]
fn a_pose_most_descents_return_to_passes_where_nothing_else_matches_as_well() {
    let k = Intrinsics { fx: 262.0, fy: 262.0, cx: 159.5, cy: 119.5 };
    // Bars that no pose reaches, but the lowest: that of a pose that stands alone.
    let options = AlignmentOptions {
        retrieved_views: 0,
        free_space_views: 0,
        min_correlation_hypothesis: 2.0,
        min_correlation_far: 2.0,
        min_correlation_around: 2.0,
        ..Default::default()
    };
    let at =
        |x: f64, y: f64| WorldToCamera::from_camera_to_world(&Isometry3::translation(x, y, 0.0));
    // Twelve of the network's hypotheses within 9 cm of a camera at (x, 0, 0).
    let near = |x: f64| -> Vec<WorldToCamera> {
        [-0.08, -0.04, 0.04, 0.08]
            .into_iter()
            .flat_map(|dx| [-0.04, 0.0, 0.04].map(|dy| at(x + dx, dy)))
            .collect()
    };
    let relocalized = |wall, hypotheses: &[WorldToCamera]| {
        let map = wall_map(&k, wall);
        let image = GrayImage::from_rgb(&wall_view(0.2, &k, wall));
        let query = Query::new(&map, &image, &k, &options).unwrap();
        let support = Support { hypotheses, ..Support::default() };
        relocalize(&map, &query, &support, None, &options).unwrap()
    };
    // A wall that never repeats: the descents come back to the truth, and nowhere else on
    // the wall matches the view.
    let unique = relocalized(Wall::Unique, &near(0.2));
    assert!(unique.trusted() && unique.required == options.min_correlation_alone, "{unique:?}");
    let error = pose_error(&camera_to_world(&unique.pose), &camera_to_world(&at(0.2, 0.0)));
    assert!(error.translation_m < 0.04 && error.rotation_deg < 0.5, "{error:?}");
    // Wallpaper, with as many hypotheses near a copy of the view one period along: that
    // copy matches as well, so neither stands alone.
    let both: Vec<WorldToCamera> = near(0.2).into_iter().chain(near(0.7)).collect();
    let copies = relocalized(Wall::Wallpaper, &both);
    assert!(!copies.passes(), "{copies:?}");
}

#[test]
fn wrong_poses_match_well_only_where_the_wallpaper_repeats() {
    let k = Intrinsics { fx: 262.0, fy: 262.0, cx: 159.5, cy: 119.5 };
    let options = AlignmentOptions::default();
    let truth = WorldToCamera::from_camera_to_world(&Isometry3::translation(0.2, 0.0, 0.0));
    let wrong = |wall| {
        let map = wall_map(&k, wall);
        let image = GrayImage::from_rgb(&wall_view(0.2, &k, wall));
        wrong_pose_correlation(&map, &image, &k, &truth, &options).expect("descents in view")
    };
    let (unique, repeating) = (wrong(Wall::Unique), wrong(Wall::Wallpaper));
    // Some descent lands away from the truth on the unique wall too (a shift along it and
    // a turn are nearly interchangeable), but it does not match.
    assert!(unique > -1.0, "{unique}");
    // A copy of the view a period along fits as well as the truth.
    assert!(repeating > options.min_correlation_far, "{repeating}");
    assert!(unique < options.min_correlation, "{unique}");
}

#[test]
fn an_evaluation_ends_where_its_caller_stops_it() {
    let dir = tempfile::tempdir().unwrap();
    let config =
        SynthConfig { width: 96, height: 64, frames_per_sequence: 4, ..SynthConfig::default() };
    let scene = write_dataset(dir.path(), 1, 7, &config, &|| {}).unwrap().remove(0);
    let frames = Dataset::open(&scene, Split::Test).unwrap().frames;
    assert!(frames.len() >= 3);
    let net = MultiSceneNet::new(NetConfig::tiny(), &["room"], 0, &Device::Cpu).unwrap();
    let net = InferenceNet::new(&net, 0, DType::F32).unwrap();
    let model = SceneModel { net: &net, map: None };
    let options = LocalizeOptions::default();
    let mut seen = Vec::new();
    let evaluation = evaluate(&model, &frames, &options, &[], |index, _| {
        seen.push(index);
        if index == 1 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
    })
    .unwrap();
    assert_eq!(seen, [0, 1]);
    assert_eq!((evaluation.frames.len(), evaluation.summary.frames), (2, 2));
}
