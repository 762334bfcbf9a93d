//! Training, checkpoints, export/load and adding a scene, on tiny networks and scenes.

mod net_common;

use std::ops::ControlFlow;

use candle_core::{DType, Device, Tensor};
use net_common::Views;
use ofvl_model::Error;
use ofvl_model::net::data::{Batch, Sample, mean_coordinate};
use ofvl_model::net::export::{load, scene_blob, shared_blob};
use ofvl_model::net::finetune::{
    BufferConfig, FinetuneConfig, FinetuneEvent, FinetuneReport, add_scene, heldout_error,
};
use ofvl_model::net::params::Key;
use ofvl_model::net::{
    InferenceNet, JointTrainer, MultiSceneNet, NetConfig, SceneInit, Sharing, TrainConfig,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

const H: usize = 32;
const W: usize = 48;

fn trained(sharing: Sharing, steps: usize) -> (MultiSceneNet, Vec<Views>) {
    let config = NetConfig { sharing, ..NetConfig::tiny() };
    let mut views = vec![Views::wall(H, W, 4, 0.0), Views::wall(H, W, 4, 1.5)];
    let net = MultiSceneNet::new(config, &["a", "b"], 11, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for (i, v) in views.iter_mut().enumerate() {
        net.set_centre(i, mean_coordinate(v, 8, &mut rng).unwrap()).unwrap();
    }
    let mut trainer = JointTrainer::new(
        net,
        TrainConfig { steps, batch_size: 2, warmup: 5, lr: 3e-3, ..TrainConfig::default() },
    );
    let mut sources: Vec<&mut dyn ofvl_model::net::SampleSource> =
        views.iter_mut().map(|v| v as _).collect();
    trainer.train(&mut sources, |_| ControlFlow::Continue(())).unwrap();
    (trainer.net, views)
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// A tiny network learns a tiny scene's coordinates to within a few centimetres.
#[test]
fn tiny_network_overfits_a_tiny_scene() {
    let mut views = Views::wall(H, W, 4, 0.0);
    let config = NetConfig {
        widths: vec![16, 16, 32, 32],
        head_widths: vec![64],
        branch_width: 32,
        ..NetConfig::tiny()
    };
    let net = MultiSceneNet::new(config, &["a"], 1, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    net.set_centre(0, mean_coordinate(&mut views, 8, &mut rng).unwrap()).unwrap();
    let config =
        TrainConfig { steps: 500, batch_size: 4, warmup: 20, lr: 5e-3, ..TrainConfig::default() };
    let mut trainer = JointTrainer::new(net, config);
    let mut last = None;
    trainer
        .train(&mut [&mut views], |p| {
            last = Some(p.clone());
            ControlFlow::Continue(())
        })
        .unwrap();
    let last = last.unwrap();
    assert_eq!((last.step, last.total), (500, 500));
    assert!(last.stats.lr < 1e-4 && last.shared_fraction >= 0.0);
    let err = heldout_error(&trainer.net, 0, &views.0, 4).unwrap();
    assert!(err < 0.05, "mean error {err} m on the training views");
}

/// Train k steps, save, resume, train k more: identical to 2k uninterrupted steps.
#[test]
fn checkpoint_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let make = || {
        let net = MultiSceneNet::new(NetConfig::tiny(), &["a", "b"], 2, &Device::Cpu).unwrap();
        JointTrainer::new(
            net,
            TrainConfig { steps: 6, batch_size: 2, warmup: 2, ..TrainConfig::default() },
        )
    };
    let mut views = [Views::wall(H, W, 3, 0.0), Views::wall(H, W, 3, 1.0)];
    let mut straight = make();
    for _ in 0..6 {
        let [a, b] = &mut views;
        straight.step(&mut [a, b]).unwrap();
    }
    let mut first = make();
    for _ in 0..3 {
        let [a, b] = &mut views;
        first.step(&mut [a, b]).unwrap();
    }
    let path = dir.path().join("ckpt.safetensors");
    first.save_checkpoint(&path).unwrap();
    drop(first);
    let mut resumed = JointTrainer::load_checkpoint(&path, &Device::Cpu).unwrap();
    assert_eq!(resumed.steps_done(), 3);
    for _ in 0..3 {
        let [a, b] = &mut views;
        resumed.step(&mut [a, b]).unwrap();
    }
    let (a, b) = (&straight.net.store, &resumed.net.store);
    assert_eq!(a.iter().count(), b.iter().count());
    for ((ka, pa), (kb, pb)) in a.iter().zip(b.iter()) {
        assert_eq!(ka, kb);
        assert_eq!(
            to_vec(pa.var.as_tensor()),
            to_vec(pb.var.as_tensor()),
            "{ka} differs after resume"
        );
    }
}

fn roundtrip(net: &MultiSceneNet) -> MultiSceneNet {
    let shared = shared_blob(net).unwrap();
    let scenes: Vec<Vec<u8>> =
        (0..net.scenes().len()).map(|s| scene_blob(net, s, DType::F32, None).unwrap()).collect();
    let list: Vec<(&str, &[u8], &Path)> = net
        .scenes()
        .iter()
        .zip(&scenes)
        .map(|(n, b)| (n.as_str(), b.as_slice(), Path::new("scene")))
        .collect();
    load((&shared, Path::new("shared")), &list, &Device::Cpu).unwrap()
}

/// Export then load gives bit-identical outputs, in every sharing mode, and the same bytes
/// again when exported a second time.
#[test]
fn export_then_load_is_bit_identical() {
    for sharing in [Sharing::ScoredConvSceneBn, Sharing::ScoredConvAndBn, Sharing::AllShared] {
        let (net, views) = trained(sharing, 8);
        let loaded = roundtrip(&net);
        assert_eq!(shared_blob(&net).unwrap(), shared_blob(&loaded).unwrap());
        let x = Batch::stack(&views[1].0).unwrap().image;
        for scene in 0..2 {
            assert_eq!(
                scene_blob(&net, scene, DType::F32, None).unwrap(),
                scene_blob(&loaded, scene, DType::F32, None).unwrap()
            );
            let a = net.forward(&x, scene, false).unwrap();
            let b = loaded.forward(&x, scene, false).unwrap();
            assert_eq!(to_vec(&a.coords), to_vec(&b.coords), "{sharing:?}");
            assert_eq!(to_vec(&a.sigma), to_vec(&b.sigma), "{sharing:?}");
            let fa = InferenceNet::new(&net, scene, DType::F32).unwrap().forward(&x).unwrap();
            let fb = InferenceNet::new(&loaded, scene, DType::F32).unwrap().forward(&x).unwrap();
            assert_eq!(to_vec(&fa.coords), to_vec(&fb.coords));
            // Folding BN changes rounding only.
            let diff = (fa.coords - a.coords)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-4, "folded inference differs by {diff}");
        }
    }
}

/// A network loaded from its blobs trains on from where it stood: the same predictions,
/// the layer versions a blob leaves out start as the shared weights the scene used, and
/// training continues at the given step of the schedule.
#[test]
fn training_goes_on_from_blobs_without_a_checkpoint() {
    let (net, mut views) = trained(Sharing::ScoredConvSceneBn, 8);
    let loaded = roundtrip(&net);
    let config = TrainConfig { steps: 12, batch_size: 2, warmup: 5, ..TrainConfig::default() };
    let mut trainer = JointTrainer::warm_start(&loaded, config.clone(), 8).unwrap();
    assert_eq!(trainer.steps_done(), 8);
    let x = Batch::stack(&views[0].0).unwrap().image;
    for scene in 0..2 {
        let a = loaded.forward(&x, scene, false).unwrap();
        let b = trainer.net.forward(&x, scene, false).unwrap();
        assert_eq!(to_vec(&a.coords), to_vec(&b.coords));
    }
    let mut filled = 0;
    for (key, p) in trainer.net.store.iter() {
        let value = to_vec(p.var.as_tensor());
        match loaded.store.get(key) {
            Some(from) => assert_eq!(value, to_vec(from.var.as_tensor()), "{key}"),
            // A shared weight that no scene used is not exported; the predictions above
            // show it unused still.
            None if key.scene.is_none() => {}
            None => {
                let shared = loaded.store.get(&Key::shared(&key.name)).expect("the shared w");
                assert_eq!(value, to_vec(shared.var.as_tensor()), "{key}");
                filled += 1;
            }
        }
    }
    assert!(filled > 0, "no layer version was left out of the blobs");
    let mut sources: Vec<&mut dyn ofvl_model::net::SampleSource> =
        views.iter_mut().map(|v| v as _).collect();
    let stats = trainer.step(&mut sources).unwrap();
    assert_eq!(stats.lr, config.schedule().lr(8));
    assert_eq!(trainer.steps_done(), 9);
}

/// Scene blobs stored as f16 are half the size and move predictions by millimetres.
#[test]
fn fp16_scene_blobs_hold_accuracy() {
    let (net, views) = trained(Sharing::ScoredConvSceneBn, 30);
    let shared = shared_blob(&net).unwrap();
    let b16 = scene_blob(&net, 0, DType::F16, None).unwrap();
    let b32 = scene_blob(&net, 0, DType::F32, None).unwrap();
    assert!(b16.len() * 10 < b32.len() * 7, "{} vs {}", b16.len(), b32.len());
    let loaded =
        load((&shared, Path::new("shared")), &[("a", &b16, Path::new("a16"))], &Device::Cpu)
            .unwrap();
    let x = Batch::stack(&views[0].0).unwrap().image;
    let a = InferenceNet::new(&net, 0, DType::F32).unwrap().forward(&x).unwrap();
    let b = InferenceNet::new(&loaded, 0, DType::F32).unwrap().forward(&x).unwrap();
    let diff = (a.coords - b.coords)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 5e-3, "f16 blob moves coordinates by {diff} m");
}

fn expect_bad_file(r: Result<MultiSceneNet, Error>, needle: &str) {
    match r {
        Err(Error::BadFile { message, .. }) => assert!(message.contains(needle), "{message}"),
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("a broken blob was accepted"),
    }
}

/// A missing, misshapen, wrongly typed or extra tensor is refused with its name.
#[test]
fn broken_blobs_are_refused() {
    let (net, _) = trained(Sharing::ScoredConvSceneBn, 2);
    let shared = shared_blob(&net).unwrap();
    let scene = scene_blob(&net, 0, DType::F32, None).unwrap();
    let d = Device::Cpu;
    let tensors = |b: &[u8]| candle_core::safetensors::load_buffer(b, &d).unwrap();
    let write = |t: &std::collections::HashMap<String, Tensor>| {
        let mut v: Vec<(&String, &Tensor)> = t.iter().collect();
        v.sort_by_key(|(n, _)| n.as_str());
        safetensors::serialize(v, None).unwrap()
    };
    let victim = "head.coord.out.w".to_string();
    let mut t = tensors(&scene);
    t.remove(&victim);
    let missing = write(&t);
    let try_scene =
        |b: &[u8]| load((&shared, Path::new("shared")), &[("a", b, Path::new("a"))], &d);
    expect_bad_file(try_scene(&missing), "missing tensor head.coord.out.w");
    let mut t = tensors(&scene);
    t.insert(victim.clone(), Tensor::zeros((3, 64, 1, 1), DType::F32, &d).unwrap());
    expect_bad_file(try_scene(&write(&t)), "has shape");
    let mut t = tensors(&scene);
    t.insert(victim.clone(), Tensor::zeros((3, 16, 1, 1), DType::F64, &d).unwrap());
    expect_bad_file(try_scene(&write(&t)), "is F64");
    let mut t = tensors(&scene);
    t.insert("stray".into(), Tensor::zeros(1, DType::F32, &d).unwrap());
    expect_bad_file(try_scene(&write(&t)), "unexpected tensor stray");
    // The shared blob without its architecture, and without a score.
    let st = tensors(&shared);
    expect_bad_file(load((&write(&st), Path::new("s")), &[], &d), "metadata");
    let score = st.keys().find(|k| k.ends_with(".score")).unwrap().clone();
    let mut st2 = st.clone();
    st2.remove(&score);
    let meta = safetensors::SafeTensors::read_metadata(&shared).unwrap().1.metadata().clone();
    let mut v: Vec<(&String, &Tensor)> = st2.iter().collect();
    v.sort_by_key(|(n, _)| n.as_str());
    let no_score = safetensors::serialize(v, meta).unwrap();
    expect_bad_file(load((&no_score, Path::new("s")), &[], &d), &format!("missing tensor {score}"));
}

/// A trained two-scene base (loaded back from its blobs) and a third scene to add: its
/// training views, held-out samples and centre.
struct NewScene {
    base: MultiSceneNet,
    new: Views,
    heldout: Vec<Sample>,
    centre: [f32; 3],
}

fn new_scene() -> NewScene {
    let (net, _) = trained(Sharing::ScoredConvSceneBn, 40);
    let mut new = Views::wall(H, W, 4, 3.0);
    let heldout = Views::wall(H, W, 3, 3.0).0;
    let centre = mean_coordinate(&mut new, 8, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
    NewScene { base: roundtrip(&net), new, heldout, centre }
}

impl NewScene {
    /// Adds the scene as "c", starting from scene 1's tensors.
    fn add(
        &mut self,
        config: &FinetuneConfig,
        on_progress: impl FnMut(FinetuneEvent) -> ControlFlow<()>,
    ) -> FinetuneReport {
        let NewScene { base, new, heldout, centre } = self;
        add_scene(base, "c", SceneInit::FromScene(1), *centre, new, heldout, config, on_progress)
            .unwrap()
    }
}

/// Adding a scene trains it against the frozen base and leaves the shared blob and every
/// other scene's blob byte-identical.
#[test]
fn adding_a_scene_changes_no_other_blob() {
    let mut scene = new_scene();
    let shared_before = shared_blob(&scene.base).unwrap();
    let scenes_before: Vec<Vec<u8>> =
        (0..2).map(|s| scene_blob(&scene.base, s, DType::F32, None).unwrap()).collect();
    let config = FinetuneConfig {
        max_steps: 120,
        batch_size: 4,
        eval_every: 20,
        patience: 3,
        lr: 3e-3,
        ..FinetuneConfig::default()
    };
    let mut first_loss = None;
    let report = scene.add(&config, |event| {
        if let FinetuneEvent::Step(p) = event {
            first_loss.get_or_insert(p.mean_error);
        }
        ControlFlow::Continue(())
    });
    assert_eq!(report.scene, 2);
    let best = report.best_heldout_error.unwrap();
    assert!(
        best < first_loss.unwrap(),
        "held-out error {best} not below the first batch's {first_loss:?}"
    );
    assert_eq!(shared_blob(&scene.base).unwrap(), shared_before);
    for (s, before) in scenes_before.iter().enumerate() {
        assert_eq!(
            &scene_blob(&scene.base, s, DType::F32, None).unwrap(),
            before,
            "scene {s} blob changed"
        );
    }
    // The new scene round-trips through its blob, and a fresh init works as well.
    let reloaded = roundtrip(&scene.base);
    let x = Batch::stack(&scene.heldout).unwrap().image;
    assert_eq!(
        to_vec(&scene.base.forward(&x, 2, false).unwrap().coords),
        to_vec(&reloaded.forward(&x, 2, false).unwrap().coords)
    );
    let frozen = FinetuneConfig { max_steps: 10, frozen_units: 2, eval_every: 0, ..config };
    let r = add_scene(
        &mut scene.base,
        "d",
        SceneInit::Fresh { seed: 3 },
        scene.centre,
        &mut scene.new,
        &[],
        &frozen,
        |_| ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(r.steps, 10);
    assert_eq!(shared_blob(&scene.base).unwrap(), shared_before);
}

/// Head-only training on a buffer of frozen features: the new scene's backbone tensors stay
/// exactly the init scene's, its held-out error falls, no other blob changes.
#[test]
fn buffered_features_train_the_head_alone() {
    let mut scene = new_scene();
    let shared_before = shared_blob(&scene.base).unwrap();
    let scene_before = scene_blob(&scene.base, 1, DType::F32, None).unwrap();
    let config = FinetuneConfig {
        max_steps: 400,
        eval_every: 50,
        patience: 0,
        lr: 3e-3,
        buffer: Some(BufferConfig { views: 24, cells_per_step: 256, ..BufferConfig::default() }),
        checkpoint_every: Some(std::time::Duration::ZERO),
        ..FinetuneConfig::default()
    };
    let (mut cached, mut first_error, mut checkpoints) = (0, None, 0);
    let report = scene.add(&config, |e| {
        match e {
            FinetuneEvent::Caching { done, views } => {
                assert!(done > cached && done <= views);
                cached = done;
            }
            FinetuneEvent::Step(p) => {
                first_error.get_or_insert(p.mean_error);
            }
            FinetuneEvent::Checkpoint { scene: index, at, .. } => {
                assert_eq!((index, at.on_buffer), (2, true));
                assert_eq!(at.steps, checkpoints + 1);
                checkpoints += 1;
            }
            FinetuneEvent::Mapping { .. } | FinetuneEvent::Calibrating { .. } => {
                panic!("add_scene samples no map")
            }
        }
        ControlFlow::Continue(())
    });
    assert_eq!((cached, report.steps, checkpoints), (24, 400, 400));
    let best = report.best_heldout_error.unwrap();
    let first = first_error.unwrap();
    assert!(best < 0.5 * first, "held-out error {best} not below half the first batch's {first}");
    for (key, p) in scene.base.store.iter().filter(|(k, _)| k.scene == Some(2)) {
        if key.name.starts_with("backbone.") {
            let from = scene.base.store.tensor(&Key::scene(1, &key.name)).unwrap();
            assert_eq!(to_vec(p.var.as_tensor()), to_vec(&from), "{} changed", key.name);
        }
    }
    assert_eq!(shared_blob(&scene.base).unwrap(), shared_before);
    assert_eq!(scene_blob(&scene.base, 1, DType::F32, None).unwrap(), scene_before);
    // With half the budget on the buffer, the second half trains the backbone on frames.
    let buffer = BufferConfig { share: 0.5, ..config.buffer.unwrap() };
    let two_phase =
        FinetuneConfig { max_steps: 20, buffer: Some(buffer), checkpoint_every: None, ..config };
    let r = add_scene(
        &mut scene.base,
        "d",
        SceneInit::FromScene(1),
        scene.centre,
        &mut scene.new,
        &[],
        &two_phase,
        |_| ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(r.steps, 20);
    let stem = "backbone.stem.bn.gamma";
    let (init, trained) = (Key::scene(1, stem), Key::scene(3, stem));
    let value = |k: &Key| to_vec(&scene.base.store.tensor(k).unwrap());
    assert_ne!(value(&init), value(&trained), "the frame phase did not train the backbone");
    assert_eq!(shared_blob(&scene.base).unwrap(), shared_before);
}
