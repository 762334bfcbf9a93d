//! Frames per second of `ofvl synth` at 640x480: rendering alone, and rendering plus PNG
//! encoding and writing, on all cores (set RAYON_NUM_THREADS to change). The issue asks for
//! at least 25 frames per second on 2 cores, writing included.
//!
//! On a shared machine wall-clock rates depend on the neighbours, so the CPU time per frame
//! (user + system, all threads) is printed too, with the rate two idle cores would reach.
//!
//! `cargo bench -p ofvl-model --bench synth_render` (BENCH_FRAMES frames per run, default 150)

use std::time::Instant;

use ofvl_model::synth::{SynthConfig, SyntheticScene, write_scene};
use rayon::prelude::*;

fn main() {
    let frames: usize =
        std::env::var("BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(150);
    let config = SynthConfig {
        frames_per_sequence: frames,
        train_sequences: 1,
        test_sequences: 0,
        ..Default::default()
    };
    let threads = rayon::current_num_threads();
    println!(
        "synth_render: {frames} frames at {}x{}, {threads} threads",
        config.width, config.height
    );

    let mut render_fps = Vec::new();
    let mut write_fps = Vec::new();
    let mut cpu_per_frame = Vec::new();
    for seed in 0..3u64 {
        let scene = SyntheticScene::generate(seed, &config).expect("valid config");
        let start = Instant::now();
        let checksum: u64 = (0..frames)
            .into_par_iter()
            .map(|i| scene.render_frame(0, i).rgb.iter().map(|&v| v as u64).sum::<u64>())
            .sum();
        let seconds = start.elapsed().as_secs_f64();
        render_fps.push(frames as f64 / seconds);

        let dir = tempfile::tempdir().expect("temporary folder");
        let (start, cpu_start) = (Instant::now(), cpu_seconds());
        write_scene(&scene, dir.path(), &|| {}).expect("scene written");
        let seconds = start.elapsed().as_secs_f64();
        write_fps.push(frames as f64 / seconds);
        cpu_per_frame.push((cpu_seconds() - cpu_start) / frames as f64);
        let bytes: u64 = walk_size(&dir.path().join("seq-01"));
        println!(
            "  scene seed {seed}: render {:.1} fps, render + PNG + write {:.1} fps ({:.1} ms CPU per frame), \
             {:.0} KiB per frame (checksum {checksum})",
            render_fps[seed as usize],
            write_fps[seed as usize],
            cpu_per_frame[seed as usize] * 1000.0,
            bytes as f64 / frames as f64 / 1024.0
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "mean: render {:.1} fps, render + PNG + write {:.1} fps",
        mean(&render_fps),
        mean(&write_fps)
    );
    let cpu = mean(&cpu_per_frame);
    if cpu > 0.0 {
        println!(
            "render + PNG + write: {:.1} ms CPU per frame, {:.1} fps on 2 idle cores",
            cpu * 1000.0,
            2.0 / cpu
        );
    }
}

/// User + system CPU time of the whole process from /proc (Linux; 0 elsewhere), assuming the
/// usual 100 clock ticks per second.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after_name = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    // After the name come the state (skipped: not a number) and fields 4.. of proc(5); utime
    // and stime are fields 14 and 15.
    let fields: Vec<f64> = after_name.split_whitespace().filter_map(|f| f.parse().ok()).collect();
    match (fields.get(10), fields.get(11)) {
        (Some(user), Some(system)) => (user + system) / 100.0,
        _ => 0.0,
    }
}

fn walk_size(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .expect("listing")
        .map(|e| e.expect("entry").metadata().expect("metadata").len())
        .sum()
}
