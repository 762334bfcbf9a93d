//! Forward-pass speed, parameter counts and blob sizes per preset, and the training step
//! times (joint, and adding a scene), optionally split into phases.
//! `cargo bench -p ofvl-model --bench net_forward -- [PRESET...] [--train] [--parts]`
//! (presets: default, resnet18, resnet34, tiny; default: `default`).

use std::ops::ControlFlow;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use ofvl_model::net::data::{Batch, Sample, SampleSource};
use ofvl_model::net::finetune::{FinetuneConfig, add_scene};
use ofvl_model::net::loss::coord_loss;
use ofvl_model::net::optim::{AdamW, AdamWConfig};
use ofvl_model::net::{
    InferenceNet, JointTrainer, MultiSceneNet, NetConfig, SceneInit, TrainConfig, export,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Random images with a constant coordinate grid: enough to time a training step.
struct Noise {
    h: usize,
    w: usize,
}

impl SampleSource for Noise {
    fn sample(&mut self, _: &mut ChaCha8Rng) -> Result<Sample, ofvl_model::Error> {
        let d = Device::Cpu;
        Ok(Sample {
            image: Tensor::rand(-1f32, 1f32, (3, self.h, self.w), &d)?,
            coords: Tensor::ones((3, self.h / 8, self.w / 8), DType::F32, &d)?,
            mask: Tensor::ones((1, self.h / 8, self.w / 8), DType::F32, &d)?,
        })
    }
}

fn median_ms(mut f: impl FnMut(), runs: usize) -> f64 {
    f();
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() -> Result<(), ofvl_model::Error> {
    // SAFETY: first statement of main, no other thread exists yet.
    unsafe { ofvl_model::net::threads::single_threaded_elementwise() };
    let args: Vec<String> =
        std::env::args().skip(1).filter(|a| !a.starts_with("--bench")).collect();
    let train = args.iter().any(|a| a == "--train");
    let parts = args.iter().any(|a| a == "--parts");
    let mut presets: Vec<&str> =
        args.iter().filter(|a| !a.starts_with("--")).map(String::as_str).collect();
    if presets.is_empty() {
        presets.push("default");
    }
    let d = Device::Cpu;
    for name in presets {
        let config = NetConfig::preset(name)?;
        let c = config.param_counts()?;
        println!(
            "{name}: input {}x{}, backbone convs {}, head {}, SE {}, backbone BN {}, scores {}, per scene {}..{}",
            config.input_width,
            config.input_height,
            c.backbone_convs,
            c.head,
            c.se,
            c.backbone_bn,
            c.scores,
            c.per_scene_min(config.sharing),
            c.per_scene_max(config.sharing)
        );
        let net = MultiSceneNet::new(config.clone(), &["a"], 1, &d)?;
        let shared = export::shared_blob(&net)?;
        let scene32 = export::scene_blob(&net, 0, DType::F32, None)?;
        let scene16 = export::scene_blob(&net, 0, DType::F16, None)?;
        println!(
            "  blobs at random scores ({:.0} % shared): shared {} B, scene f32 {} B, scene f16 {} B",
            net.shared_fraction()? * 100.0,
            shared.len(),
            scene32.len(),
            scene16.len()
        );
        let infer = InferenceNet::new(&net, 0, DType::F32)?;
        let x = Tensor::rand(-1f32, 1f32, (1, 3, config.input_height, config.input_width), &d)?;
        let runs = if name.starts_with("resnet") { 5 } else { 30 };
        let ms = median_ms(|| drop(infer.forward(&x).expect("forward")), runs);
        println!("  forward (folded BN, batch 1): {ms:.1} ms median of {runs}");
        if train {
            let names = ["a", "b"];
            let net = MultiSceneNet::new(config.clone(), &names, 1, &d)?;
            let mut trainer =
                JointTrainer::new(net, TrainConfig { batch_size: 4, ..TrainConfig::default() });
            let (h, w) = (config.input_height, config.input_width);
            let (mut s0, mut s1) = (Noise { h, w }, Noise { h, w });
            let ms = median_ms(
                || {
                    trainer.step(&mut [&mut s0, &mut s1]).expect("step");
                },
                5,
            );
            println!("  joint training step, 2 scenes x batch 4: {ms:.0} ms median of 5");
            let mut net = trainer.net;
            let mut source = Noise { h, w };
            let steps = 5;
            let config = FinetuneConfig { max_steps: steps, eval_every: 0, ..Default::default() };
            let mut times = Vec::new();
            let mut last = Instant::now();
            add_scene(
                &mut net,
                "c",
                SceneInit::FromScene(0),
                [0.0; 3],
                &mut source,
                &[],
                &config,
                |_| {
                    times.push(last.elapsed().as_secs_f64() * 1e3);
                    last = Instant::now();
                    ControlFlow::Continue(())
                },
            )?;
            times.sort_by(f64::total_cmp);
            println!("  add-scene step, batch 4: {:.0} ms median of {steps}", times[steps / 2]);
        }
        if parts {
            phases(&config)?;
        }
    }
    Ok(())
}

/// Median time of each phase of one scene's share of a joint step (batch 4).
fn phases(config: &NetConfig) -> Result<(), ofvl_model::Error> {
    let d = Device::Cpu;
    let net = MultiSceneNet::new(config.clone(), &["a"], 1, &d)?;
    let (h, w) = (config.input_height, config.input_width);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = Batch::draw(&mut Noise { h, w }, 4, &mut rng)?;
    let forward = || {
        let p = net.forward(&batch.image, 0, true).expect("forward");
        coord_loss(&p.coords, &p.sigma, &batch.coords, &batch.mask).expect("loss").loss
    };
    let fwd = median_ms(|| drop(forward()), 7);
    let loss = forward();
    let total = median_ms(|| drop(forward().backward().expect("backward")), 7);
    let grads = loss.backward()?;
    let mut opt = AdamW::new(AdamWConfig::default());
    let params: Vec<_> =
        net.store.iter().filter_map(|(k, p)| Some((k, p, grads.get(p.var.as_tensor())?))).collect();
    let adam = median_ms(
        || {
            for (k, p, g) in &params {
                opt.update(k, p, g, 1e-3).expect("update");
            }
        },
        7,
    );
    println!(
        "  one scene, batch 4: forward (train) {fwd:.0} ms, backward {:.0} ms, AdamW over {} tensors {adam:.1} ms",
        total - fwd,
        params.len()
    );
    Ok(())
}
