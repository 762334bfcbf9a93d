//! The 12-Scenes loader: `info.txt` by key, the split from `split.txt`, colour resized to
//! 640x480 with the intrinsics scaled, INF poses skipped, ground truth against a plane.

mod dataset_fixtures;

use std::fs;
use std::path::Path;

use dataset_fixtures::{
    assert_plane_coordinates, test_pose, write_jpeg, write_plane_depth, write_pose,
};
use ofvl_model::dataset::{Dataset, Layout, Split};

/// Keys in another order than the real files, with extra keys, to show parsing is by key.
const INFO: &str = "m_versionNumber = 4
m_calibrationColorIntrinsic = 290 0 160.2 0 0 292 119.7 0 0 0 1 0 0 0 0 1 
m_sensorName = StructureSensor
m_depthShift = 1000
m_colorHeight = 240
m_colorWidth = 320
m_depthWidth = 640
m_depthHeight = 480
m_calibrationDepthIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1 
m_frames.size = 5
";

fn write_sample(root: &Path) {
    fs::write(root.join("info.txt"), INFO).unwrap();
    fs::write(
        root.join("split.txt"),
        "sequence0 [frames=2]  [start=0 ; end=1]\nsequence1 [frames=3]  [start=2 ; end=4]\n",
    )
    .unwrap();
    let data = root.join("data");
    fs::create_dir_all(&data).unwrap();
    for frame in 0..5 {
        let path = |suffix: &str| data.join(format!("frame-{frame:06}.{suffix}"));
        write_jpeg(&path("color.jpg"), 320, 240);
        write_plane_depth(&path("depth.png"), 640, 480, 1500);
        write_pose(&path("pose.txt"), &test_pose(frame));
    }
    // Tracking lost on frame 3: the published files then hold INF.
    fs::write(
        data.join("frame-000003.pose.txt"),
        "-INF -INF -INF -INF\n-INF -INF -INF -INF\n-INF -INF -INF -INF\n0 0 0 1\n",
    )
    .unwrap();
}

#[test]
fn reads_split_intrinsics_and_skips_lost_frames() {
    let dir = tempfile::tempdir().unwrap();
    write_sample(dir.path());
    let test = Dataset::open(dir.path(), Split::Test).unwrap();
    assert_eq!(test.layout, Layout::TwelveScenes);
    let names: Vec<_> =
        test.frames.iter().map(|f| f.color_path.file_name().unwrap().to_owned()).collect();
    assert_eq!(names, ["frame-000000.color.jpg", "frame-000001.color.jpg"]);
    let train = Dataset::open(dir.path(), Split::Train).unwrap();
    let names: Vec<_> =
        train.frames.iter().map(|f| f.color_path.file_name().unwrap().to_owned()).collect();
    assert_eq!(names, ["frame-000002.color.jpg", "frame-000004.color.jpg"]);

    let frame = &train.frames[1];
    let k = frame.intrinsics;
    assert_eq!((frame.width, frame.height), (640, 480));
    assert!((k.fx - 580.0).abs() < 1e-9 && (k.fy - 584.0).abs() < 1e-9);
    assert!((k.cx - 320.9).abs() < 1e-9 && (k.cy - 239.9).abs() < 1e-9);
    assert_eq!(frame.load_color().unwrap().dimensions(), (640, 480));
    assert_plane_coordinates(
        &frame.scene_coordinates().unwrap(),
        &k,
        &test_pose(4),
        1.5,
        (640, 480),
    );
}
