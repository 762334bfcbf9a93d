//! How well can a head of a given size fit the frozen features of a base model?
//!
//! Computes the features of a new room's training views (AdaBN on 30 batches, then up to
//! 2048 augmented views, 8 per frame at most: the default add-scene buffer) with the base's
//! first scene, then trains plain MLP heads (ReLU layers of the given widths, then 3
//! outputs; inputs standardised; Euclidean loss; AdamW with a cosine rate) for the same
//! wall time each, and prints the cell errors on the buffer, on un-augmented training
//! frames and on 100 test frames. It isolates the head's capacity from the features.
//!
//!     cargo run --release -p ofvl-model --example head_probe -- \
//!         BASE SCENE_DIR SECONDS CELLS_PER_STEP LR WIDTHS...   # e.g. 128,128 256,256,256
use std::error::Error;
use std::ops::ControlFlow;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, Optimizer, VarBuilder, VarMap};
use ofvl_model::dataset::{AugmentationRanges, Dataset, Split};
use ofvl_model::model_dir::ModelDir;
use ofvl_model::net::MultiSceneNet;
use ofvl_model::net::data::{Batch, FrameSource, SampleSource};
use ofvl_model::net::feature_buffer::FeatureBuffer;
use ofvl_model::new_scene::test_frames;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Cells as rows of a matrix, for a plain MLP.
struct Cells(FeatureBuffer);

impl Cells {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn tensors(&self, idx: &[usize], dev: &Device) -> candle_core::Result<(Tensor, Tensor)> {
        let c = self.0.channels();
        let (features, coords) = (self.0.features(), self.0.coords());
        let mut f = Vec::with_capacity(idx.len() * c);
        let mut x = Vec::with_capacity(idx.len() * 3);
        for &i in idx {
            f.extend_from_slice(&features[i * c..(i + 1) * c]);
            x.extend_from_slice(&coords[i * 3..(i + 1) * 3]);
        }
        Ok((Tensor::from_vec(f, (idx.len(), c), dev)?, Tensor::from_vec(x, (idx.len(), 3), dev)?))
    }
}

/// The cells of the given frames of `source`, without augmentation.
fn frame_cells(
    net: &MultiSceneNet,
    source: &FrameSource,
    indices: impl Iterator<Item = usize>,
) -> Result<FeatureBuffer, Box<dyn Error>> {
    let mut cells = FeatureBuffer::new(net.config().feature_channels());
    for i in indices {
        let b = Batch::stack(&[source.sample_at(i)?])?;
        let f = net.forward_units(&b.image, 0, 0..net.backbone().units(), false)?;
        cells.push(&f, &b.coords, &b.mask)?;
    }
    Ok(cells)
}

fn main() -> Result<(), Box<dyn Error>> {
    // SAFETY: first thing in main, no other thread exists yet.
    unsafe { ofvl_model::net::threads::single_threaded_elementwise() };
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 7 {
        return Err("usage: head_probe BASE SCENE_DIR SECONDS CELLS_PER_STEP LR WIDTHS...".into());
    }
    let base = &a[1];
    let scene_dir = std::path::Path::new(&a[2]);
    let seconds: f64 = a[3].parse()?;
    let batch: usize = a[4].parse()?;
    let lr: f64 = a[5].parse()?;
    let configs = a[6..]
        .iter()
        .map(|s| s.split(',').map(|v| v.parse()).collect::<Result<Vec<usize>, _>>())
        .collect::<Result<Vec<_>, _>>()?;
    let dev = Device::Cpu;
    let (net, _) = ModelDir::new(base).load(&dev)?;
    let units = net.backbone().units();
    let size = (net.config().input_width, net.config().input_height);
    let frames = Dataset::open(scene_dir, Split::Train)?.frames;
    let nframes = frames.len();
    let mut source = FrameSource::new(frames, size, Some(AugmentationRanges::default()), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let t = Instant::now();
    for _ in 0..30 {
        let b = Batch::draw(&mut source as &mut dyn SampleSource, 8, &mut rng)?;
        net.forward_units(&b.image, 0, 0..units, true)?;
    }
    let views = (8 * nframes).min(2048);
    let train = FeatureBuffer::build(&net, 0, &mut source, views, 8, None, &mut rng, |_| {
        ControlFlow::Continue(())
    })?;
    let c = train.channels();
    let plain = frame_cells(&net, &source, (0..nframes).step_by(6))?;
    let test_source = FrameSource::new(test_frames(scene_dir, Some(100))?, size, None, &dev)?;
    let test = frame_cells(&net, &test_source, 0..test_source.frames().len())?;
    println!(
        "buffer {} cells, plain-train {} cells, test {} cells, {:.1}s",
        train.len(),
        plain.len(),
        test.len(),
        t.elapsed().as_secs_f64()
    );
    // Inputs standardised per channel; outputs relative to the mean coordinate.
    let n = train.len();
    let (mut mean, mut square) = (vec![0f64; c], vec![0f64; c]);
    for cell in train.features().chunks_exact(c) {
        for ((m, q), &v) in mean.iter_mut().zip(&mut square).zip(cell) {
            *m += f64::from(v) / n as f64;
            *q += f64::from(v).powi(2) / n as f64;
        }
    }
    let std: Vec<f32> =
        square.iter().zip(&mean).map(|(q, m)| (q - m * m).max(1e-8).sqrt() as f32).collect();
    let mean: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
    let mut centre = [0f32; 3];
    for point in train.coords().chunks_exact(3) {
        for (sum, &v) in centre.iter_mut().zip(point) {
            *sum += v / n as f32;
        }
    }
    let (train, plain, test) = (Cells(train), Cells(plain), Cells(test));
    let mean_t = Tensor::from_vec(mean, (1, c), &dev)?;
    let std_t = Tensor::from_vec(std, (1, c), &dev)?;
    let centre_t = Tensor::from_vec(centre.to_vec(), (1, 3), &dev)?;
    for widths in configs {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let mut layers = vec![];
        let mut cin = c;
        for (i, &w) in widths.iter().enumerate() {
            layers.push(candle_nn::linear(cin, w, vb.pp(format!("l{i}")))?);
            cin = w;
        }
        let out = candle_nn::linear(cin, 3, vb.pp("out"))?;
        let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
        let fwd = |f: &Tensor| -> candle_core::Result<Tensor> {
            let mut h = f.broadcast_sub(&mean_t)?.broadcast_div(&std_t)?;
            for l in &layers {
                h = l.forward(&h)?.relu()?;
            }
            out.forward(&h)?.broadcast_add(&centre_t)
        };
        let mut opt = candle_nn::AdamW::new(
            varmap.all_vars(),
            candle_nn::ParamsAdamW { lr, weight_decay: 0.0, ..Default::default() },
        )?;
        let t = Instant::now();
        let mut steps = 0;
        while t.elapsed().as_secs_f64() < seconds {
            let frac = t.elapsed().as_secs_f64() / seconds;
            opt.set_learning_rate(lr * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos()));
            let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..n)).collect();
            let (f, x) = train.tensors(&idx, &dev)?;
            let d = (fwd(&f)? - x)?;
            let loss = d.sqr()?.sum(1)?.sqrt()?.mean_all()?;
            opt.backward_step(&loss)?;
            steps += 1;
        }
        let eval = |cells: &Cells| -> candle_core::Result<String> {
            let k = cells.len().min(40000);
            let idx: Vec<usize> = (0..k).map(|i| i * cells.len() / k).collect();
            let (f, x) = cells.tensors(&idx, &dev)?;
            let d = (fwd(&f)? - x)?;
            let mut e = d.sqr()?.sum(1)?.sqrt()?.to_vec1::<f32>()?;
            e.sort_by(f32::total_cmp);
            let share = |t: f32| 100.0 * e.iter().filter(|&&v| v < t).count() as f32 / k as f32;
            Ok(format!(
                "median {:.3} m, <5cm {:.1}%, <10cm {:.1}%, <20cm {:.1}%",
                e[k / 2],
                share(0.05),
                share(0.1),
                share(0.2)
            ))
        };
        println!(
            "head {:?} ({} params), {} steps of {}: buffer {} | train frames {} | test {}",
            widths,
            params,
            steps,
            batch,
            eval(&train)?,
            eval(&plain)?,
            eval(&test)?
        );
    }
    Ok(())
}
