//! The correspondence file: layouts, per-set options and errors, ground-truth errors.

mod pose_support;

use std::io::Write;

use ofvl_model::Error;
use ofvl_model::pose::correspondences::{read_file, solve_file};
use pose_support::{CAMERA, scene};
use serde_json::json;

fn set_json(seed: u64, outliers: f64) -> serde_json::Value {
    let s = scene(seed, 300, outliers, 0.5);
    let m = s.truth.to_homogeneous();
    json!({
        "name": format!("frame-{seed}"),
        "intrinsics": CAMERA,
        "pixels": s.pixels,
        "points": s.points,
        "uncertainties": s.uncertainties,
        "ground_truth": (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
    })
}

fn file(content: &serde_json::Value) -> tempfile::NamedTempFile {
    let mut f = tempfile::NamedTempFile::new().unwrap();
    f.write_all(content.to_string().as_bytes()).unwrap();
    f
}

#[test]
fn many_sets_are_solved_in_order_with_file_and_set_options() {
    let mut refused = set_json(3, 0.0);
    refused["pixels"] = json!([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]);
    refused["points"] = json!([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0], [5.0, 6.0, 8.0]]);
    let mut strict = set_json(2, 0.5);
    strict["options"] = json!({ "min_inliers": 100000 });
    let f = file(&json!({
        "options": { "seed": 7, "inlier_threshold_px": 5.0 },
        "sets": [set_json(1, 0.3), strict, refused],
    }));
    let sets = read_file(f.path()).unwrap();
    assert_eq!(sets[0].options.as_ref().unwrap().seed, 7);
    assert_eq!(sets[1].options.as_ref().unwrap().seed, 0, "a set's own options replace the file's");

    let reports = solve_file(f.path()).unwrap();
    assert_eq!(reports.len(), 3);
    let first = reports[0].estimate.as_ref().unwrap();
    assert!(first.is_localized());
    let error = reports[0].pose_error.unwrap();
    assert!(error.translation_m < 0.01 && error.rotation_deg < 0.1, "{error:?}");
    assert!(!reports[1].estimate.as_ref().unwrap().is_localized());
    assert!(reports[1].pose_error.is_none());
    assert!(reports[2].error.as_ref().unwrap().contains("3 correspondences"));

    let line = serde_json::to_value(&reports[0]).unwrap();
    assert_eq!(line["name"], "frame-1");
    assert_eq!(line["verdict"]["status"], "localized");
    assert!(line["pose"]["quaternion_wxyz"].is_array());
    let not_localized = serde_json::to_value(&reports[1]).unwrap();
    assert_eq!(not_localized["verdict"]["reason"]["kind"], "too_few_inliers");
}

#[test]
fn a_single_set_or_an_array_is_a_file_too() {
    assert_eq!(read_file(file(&set_json(4, 0.0)).path()).unwrap().len(), 1);
    assert_eq!(
        read_file(file(&json!([set_json(4, 0.0), set_json(5, 0.0)])).path()).unwrap().len(),
        2
    );
}

#[test]
fn malformed_files_are_errors_that_name_the_fault() {
    let message = |content: &str| {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(content.as_bytes()).unwrap();
        match read_file(f.path()) {
            Err(Error::BadFile { message, .. }) => message,
            other => panic!("expected BadFile, got {other:?}"),
        }
    };
    assert!(message("{not json").contains("not JSON"));
    assert!(message("42").contains("expected a set"));
    assert!(message(r#"{"sets": 3}"#).contains("must be an array"));
    assert!(message(r#"{"sets": [], "extra": 1}"#).contains("extra"));
    assert!(message(r#"{"sets": [{"pixels": []}]}"#).contains("set 0"));
    assert!(
        message(r#"{"sets": [], "options": {"inlier_treshold_px": 3}}"#)
            .contains("inlier_treshold_px")
    );
    assert!(matches!(
        read_file(std::path::Path::new("/nonexistent/x.json")),
        Err(Error::Io { .. })
    ));
}
