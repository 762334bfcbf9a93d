//! Unit tests of the network's pieces: gradient normalization, the score's straight-through
//! gradient, the loss, the schedule and the parameter counts.

mod net_common;

use candle_core::{DType, Device, Tensor};
use net_common::Views;
use ofvl_model::net::gradnorm::{GradNorm, factors};
use ofvl_model::net::loss::{coord_loss, penalty};
use ofvl_model::net::optim::{AdamW, AdamWConfig};
use ofvl_model::net::params::{Key, ParamStore, Role};
use ofvl_model::net::schedule::CosineSchedule;
use ofvl_model::net::shared_conv::{AdaptiveConv, Placement, score_gradient};
use ofvl_model::net::{JointTrainer, MultiSceneNet, NetConfig, Sharing, TrainConfig};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12 * (1.0 + b.abs())
}

#[test]
fn gradnorm_matches_hand_computation() {
    // First step: no history, W = 1/N, D = mean norm = 2, c_n = D / (N |G_n|).
    let f = factors(&[1.0, 3.0], None);
    assert_eq!(f.weights, vec![0.5, 0.5]);
    assert!(close(f.scale, 2.0));
    assert!(close(f.factors[0], 1.0) && close(f.factors[1], 1.0 / 3.0));

    // Three tasks: ratios 3/1, 4/2, 12/6 = 3, 2, 2 -> W = 3/7, 2/7, 2/7;
    // D = (9 + 8 + 24) / 7 = 41/7; c_n = D / (3 |G_n|).
    let mut g = GradNorm { previous: Some(vec![1.0, 2.0, 6.0]) };
    let f = g.step(&[3.0, 4.0, 12.0]);
    let w = [3.0 / 7.0, 2.0 / 7.0, 2.0 / 7.0];
    for (a, b) in f.weights.iter().zip(w) {
        assert!(close(*a, b));
    }
    assert!(close(f.scale, 41.0 / 7.0));
    for (a, b) in f.factors.iter().zip([41.0 / 63.0, 41.0 / 84.0, 41.0 / 252.0]) {
        assert!(close(*a, b), "{a} vs {b}");
    }
    assert_eq!(g.previous, Some(vec![3.0, 4.0, 12.0]));
    // The combined gradient: every rescaled G^_n has norm D, so the mean of parallel
    // unit vectors has norm D.
    let combined_norm: f64 = f.factors.iter().zip([3.0, 4.0, 12.0]).map(|(c, n)| c * n).sum();
    assert!(close(combined_norm, 41.0 / 7.0));

    // A zero gradient contributes nothing and takes no weight.
    let f = factors(&[0.0, 2.0], Some(&[1.0, 1.0]));
    assert_eq!(f.weights, vec![0.0, 1.0]);
    assert!(close(f.scale, 2.0) && f.factors[0] == 0.0 && close(f.factors[1], 0.5));
}

/// The score's straight-through gradient <dL/dw_bar, w~ - w> is negative (so a descent step
/// raises s) when moving from w to w~ lowers the loss, whichever version is selected.
#[test]
fn score_gradient_sign_favours_the_better_weight() {
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1f32, (2, 3, 8, 8), &d).unwrap();
    for score in [0.4f32, 0.6] {
        let mut store = ParamStore::new(&d, 0.5, 7);
        let conv = AdaptiveConv::new(&mut store, "c", 3, 4, 3, 1, Placement::Scored, 1).unwrap();
        let target_w = store.tensor(&Key::shared("c.w")).unwrap().detach();
        let target = x.conv2d(&target_w, 1, 1, 1, 1).unwrap();
        // w is far from the target weight, w~ is close to it.
        let far = (&target_w * -1.0).unwrap();
        let near = (&target_w * 0.9).unwrap();
        store.get(&Key::shared("c.w")).unwrap().var.set(&far).unwrap();
        store.get(&Key::scene(0, "c.w")).unwrap().var.set(&near).unwrap();
        store
            .get(&Key::shared("c.score"))
            .unwrap()
            .var
            .set(&Tensor::new(&[score], &d).unwrap())
            .unwrap();
        let y = conv.forward(&store, 0, &x).unwrap();
        let loss = (y - &target).unwrap().sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        let selected = if score >= 0.5 { Key::scene(0, "c.w") } else { Key::shared("c.w") };
        let g = grads.get(store.get(&selected).unwrap().var.as_tensor()).unwrap().clone();
        let gs =
            score_gradient(&[g], std::slice::from_ref(&near), std::slice::from_ref(&far)).unwrap();
        assert!(gs < 0.0, "score {score}: straight-through gradient {gs} should be negative");
        let mut opt = AdamW::new(AdamWConfig::default());
        let key = Key::shared("c.score");
        let p = store.get(&key).unwrap().clone();
        opt.update(&key, &p, &Tensor::new(&[gs as f32], &d).unwrap(), 0.01).unwrap();
        let after = p.var.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!(after > score, "score {score} -> {after} should rise");
    }
}

fn tiny(sharing: Sharing) -> NetConfig {
    NetConfig { sharing, ..NetConfig::tiny() }
}

fn scores(net: &MultiSceneNet) -> Vec<f32> {
    net.store
        .iter()
        .filter(|(_, p)| p.role == Role::Score)
        .map(|(_, p)| p.var.as_tensor().to_vec1::<f32>().unwrap()[0])
        .collect()
}

/// With no valid cell the task gradient is zero: the penalty alone lowers every score.
#[test]
fn penalty_alone_lowers_scores() {
    let net =
        MultiSceneNet::new(tiny(Sharing::ScoredConvSceneBn), &["a", "b"], 3, &Device::Cpu).unwrap();
    let before = scores(&net);
    let mut trainer = JointTrainer::new(
        net,
        TrainConfig { steps: 5, batch_size: 2, warmup: 0, ..TrainConfig::default() },
    );
    let blank = |mut v: Views| {
        for s in &mut v.0 {
            s.mask = s.mask.zeros_like().unwrap();
        }
        v
    };
    let (mut a, mut b) = (blank(Views::wall(32, 48, 3, 0.0)), blank(Views::wall(32, 48, 3, 1.0)));
    for _ in 0..5 {
        trainer.step(&mut [&mut a, &mut b]).unwrap();
    }
    let after = scores(&trainer.net);
    assert!(!before.is_empty());
    for (b, a) in before.iter().zip(&after) {
        assert!(a < b, "score {b} -> {a} should fall under the penalty alone");
    }
}

/// Two scenes with different textures and no penalty: their own weights drift from the
/// consensus and the straight-through gradient raises scores.
#[test]
fn conflicting_tasks_raise_scores() {
    let net =
        MultiSceneNet::new(tiny(Sharing::ScoredConvSceneBn), &["a", "b"], 5, &Device::Cpu).unwrap();
    let before = scores(&net);
    let config = TrainConfig {
        steps: 60,
        batch_size: 2,
        warmup: 0,
        lr: 3e-3,
        penalty: false,
        ..TrainConfig::default()
    };
    let mut trainer = JointTrainer::new(net, config);
    let (mut a, mut b) = (Views::wall(32, 48, 4, 0.0), Views::wall(32, 48, 4, 2.5));
    trainer.train(&mut [&mut a, &mut b], |_| std::ops::ControlFlow::Continue(())).unwrap();
    let after = scores(&trainer.net);
    let raised = before.iter().zip(&after).filter(|(b, a)| a > b).count();
    assert!(
        raised * 2 > before.len(),
        "only {raised} of {} scores rose: {before:?} -> {after:?}",
        before.len()
    );
}

#[test]
fn coordinate_loss_matches_hand_computation() {
    let d = Device::Cpu;
    // Two cells, one masked out: error (3, 4, 0) -> distance 5 with sigma 0.5.
    let pred =
        Tensor::new(&[3f32, 9.0, 4.0, 9.0, 0.0, 9.0], &d).unwrap().reshape((1, 3, 1, 2)).unwrap();
    let gt = Tensor::zeros((1, 3, 1, 2), DType::F32, &d).unwrap();
    let sigma = Tensor::new(&[0.5f32, 0.5], &d).unwrap().reshape((1, 1, 1, 2)).unwrap();
    let mask = Tensor::new(&[1f32, 0.0], &d).unwrap().reshape((1, 1, 1, 2)).unwrap();
    let l = coord_loss(&pred, &sigma, &gt, &mask).unwrap();
    let expected = 3.0 * 0.5f32.ln() + 5.0 / (2.0 * 0.25);
    assert!((l.loss.to_scalar::<f32>().unwrap() - expected).abs() < 1e-5);
    assert!((l.mean_error - 5.0).abs() < 1e-5);
    assert_eq!(l.cells, 1);
    let (value, grads) = penalty(&[0.2, -0.6], 0.25);
    assert!((value - 0.1).abs() < 1e-7);
    assert_eq!(grads, vec![0.125, -0.125]);
}

#[test]
fn cosine_schedule_warms_up_and_anneals() {
    let s = CosineSchedule { base: 1.0, warmup: 10, total: 110, final_fraction: 0.0 };
    assert!(close(s.lr(0), 0.1) && close(s.lr(9), 1.0));
    assert!(close(s.lr(10), 1.0) && close(s.lr(60), 0.5) && s.lr(110) < 1e-12);
}

#[test]
fn parameter_counts_match_the_paper_and_the_built_network() {
    let r18 = NetConfig::resnet18().param_counts().unwrap();
    let r34 = NetConfig::resnet34().param_counts().unwrap();
    assert!((11.0e6..11.2e6).contains(&(r18.backbone_convs as f64)), "{r18:?}");
    assert!((21.1e6..21.3e6).contains(&(r34.backbone_convs as f64)), "{r34:?}");
    assert!((3.95e6..4.05e6).contains(&(r18.head as f64)), "{r18:?}");
    for sharing in [Sharing::AllShared, Sharing::ScoredConvAndBn, Sharing::ScoredConvSceneBn] {
        let config = tiny(sharing);
        let c = config.param_counts().unwrap();
        let net = MultiSceneNet::new(config, &["a"], 0, &Device::Cpu).unwrap();
        let count = |f: &dyn Fn(&Key, Role) -> bool| -> usize {
            net.store.iter().filter(|(k, p)| f(k, p.role)).map(|(_, p)| p.var.elem_count()).sum()
        };
        let convs =
            count(&|k, r| k.scene.is_none() && r == Role::Shared && k.name.ends_with(".conv.w"));
        let scored = count(&|_, r| r == Role::Score);
        assert_eq!(convs, c.backbone_convs, "{sharing:?}");
        assert_eq!(scored, c.scores, "{sharing:?}");
        let head =
            count(&|k, r| k.scene == Some(0) && r == Role::Scene && k.name.starts_with("head."));
        let se = count(&|k, r| k.scene == Some(0) && k.name.contains(".se.") && r == Role::Scene);
        assert_eq!((head, se), (c.head, c.se), "{sharing:?}");
    }
}
