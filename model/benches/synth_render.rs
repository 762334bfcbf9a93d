//! Frames per second of `ofvl synth` at 640x480: rendering alone, and rendering plus PNG
//! encoding and writing, on all cores (set RAYON_NUM_THREADS to change). The issue asks for
//! at least 25 frames per second on 2 cores, writing included.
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
        let start = Instant::now();
        write_scene(&scene, dir.path(), &|| {}).expect("scene written");
        let seconds = start.elapsed().as_secs_f64();
        write_fps.push(frames as f64 / seconds);
        let bytes: u64 = walk_size(&dir.path().join("seq-01"));
        println!(
            "  scene seed {seed}: render {:.1} fps, render + PNG + write {:.1} fps, {:.0} KiB per frame (checksum {checksum})",
            render_fps[seed as usize],
            write_fps[seed as usize],
            bytes as f64 / frames as f64 / 1024.0
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "mean: render {:.1} fps, render + PNG + write {:.1} fps",
        mean(&render_fps),
        mean(&write_fps)
    );
}

fn walk_size(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .expect("listing")
        .map(|e| e.expect("entry").metadata().expect("metadata").len())
        .sum()
}
