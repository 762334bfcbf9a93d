//! The fused CPU ops against references.
//!
//! The im2col convolution against a direct f64 loop and against candle's conv2d: values,
//! input and kernel gradients, for kernels 1/3/5/7, strides 1/2, paddings 0..3, odd, even
//! and mixed-parity sizes (candle's own backward fails on the mixed-parity stride-2 ones),
//! batches below and above the thread count. The train-mode BatchNorm against the same
//! normalisation composed from candle ops, the gated residual against a broadcast multiply,
//! an add and a ReLU.

use candle_core::{D, Device, IndexOp, Tensor, Var};
use ofvl_model::net::batch_norm_op::{batch_norm, batch_stats};
use ofvl_model::net::conv::conv2d;
use ofvl_model::net::residual::gated_residual;

/// (y, dx, dw) of y = conv(x, w) and L = sum(y * r), by the definition.
fn direct(
    x: &[f32],
    (b, c, h, w): (usize, usize, usize, usize),
    k: &[f32],
    (o, kh, kw): (usize, usize, usize),
    r: &[f32],
    stride: usize,
    pad: usize,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (oh, ow) = ((h + 2 * pad - kh) / stride + 1, (w + 2 * pad - kw) / stride + 1);
    let mut y = vec![0f64; b * o * oh * ow];
    let mut dx = vec![0f64; x.len()];
    let mut dw = vec![0f64; k.len()];
    for bi in 0..b {
        for oi in 0..o {
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((bi * o + oi) * oh + oy) * ow + ox;
                    for ci in 0..c {
                        for i in 0..kh {
                            for j in 0..kw {
                                let (iy, ix) = (oy * stride + i, ox * stride + j);
                                if iy < pad || ix < pad || iy - pad >= h || ix - pad >= w {
                                    continue;
                                }
                                let xi = ((bi * c + ci) * h + iy - pad) * w + ix - pad;
                                let ki = ((oi * c + ci) * kh + i) * kw + j;
                                y[yi] += f64::from(x[xi]) * f64::from(k[ki]);
                                dx[xi] += f64::from(r[yi]) * f64::from(k[ki]);
                                dw[ki] += f64::from(r[yi]) * f64::from(x[xi]);
                            }
                        }
                    }
                }
            }
        }
    }
    (y, dx, dw)
}

fn assert_close(got: &Tensor, want: &[f64], what: &str) {
    let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1e-6f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((f64::from(*g) - w).abs() <= 1e-4 * scale, "{what}[{i}]: {g} vs {w}");
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Checks one configuration against the direct loop and (where it works) candle.
#[allow(clippy::too_many_arguments)]
fn check(b: usize, c: usize, o: usize, (h, w): (usize, usize), k: usize, s: usize, p: usize) {
    let d = Device::Cpu;
    let what = format!("b{b} c{c} o{o} {h}x{w} k{k} s{s} p{p}");
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, c, h, w), &d).unwrap()).unwrap();
    let kern = Var::from_tensor(&Tensor::randn(0f32, 1.0, (o, c, k, k), &d).unwrap()).unwrap();
    let y = conv2d(&x, &kern, s, p).unwrap();
    let r = Tensor::randn(0f32, 1.0, y.dims(), &d).unwrap();
    let (want_y, want_dx, want_dw) =
        direct(&values(&x), (b, c, h, w), &values(&kern), (o, k, k), &values(&r), s, p);
    assert_close(&y, &want_y, &format!("{what} y"));
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(grads.get(&x).unwrap(), &want_dx, &format!("{what} dx"));
    assert_close(grads.get(&kern).unwrap(), &want_dw, &format!("{what} dw"));

    let theirs = x.conv2d(&kern, p, s, 1, 1).unwrap();
    assert_close(&theirs, &want_y, &format!("{what} candle y"));
    // candle 0.11.1's backward breaks on stride 2 with mixed-parity sizes (FACTS.md).
    if s == 1 || h % 2 == w % 2 {
        let g = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        assert_close(grads.get(&x).unwrap(), &values_f64(g.get(&x).unwrap()), &what);
        assert_close(grads.get(&kern).unwrap(), &values_f64(g.get(&kern).unwrap()), &what);
    }
}

fn values_f64(t: &Tensor) -> Vec<f64> {
    values(t).into_iter().map(f64::from).collect()
}

#[test]
fn matches_direct_and_candle_over_shapes() {
    let kernels = [(1, 1, 0), (1, 2, 0), (3, 1, 1), (3, 2, 1), (3, 1, 0), (5, 2, 2), (7, 2, 3)];
    for (k, s, p) in kernels {
        for hw in [(8, 8), (7, 9), (6, 5), (9, 10), (10, 7)] {
            for b in [1, 3] {
                check(b, 3, 4, hw, k, s, p);
            }
        }
    }
    // Padding 3 on a 3x3 kernel, and wider layers (several gemm blocks).
    check(2, 2, 3, (5, 6), 3, 2, 3);
    check(2, 2, 3, (6, 6), 3, 1, 3);
    check(4, 37, 70, (12, 9), 3, 1, 1);
    check(1, 37, 70, (12, 9), 3, 2, 1);
    check(4, 64, 48, (6, 8), 1, 1, 0);
}

#[test]
fn input_without_gradient_gets_none_and_kernel_still_trains() {
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (2, 3, 8, 6), &d).unwrap();
    let kern = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 3, 5, 5), &d).unwrap()).unwrap();
    let ours = conv2d(&x, &kern, 2, 2).unwrap().sqr().unwrap().sum_all().unwrap();
    let grads = ours.backward().unwrap();
    assert!(grads.get(&x).is_none());
    let theirs = x.conv2d(&kern, 2, 2, 1, 1).unwrap().sqr().unwrap().sum_all().unwrap();
    let want = values_f64(theirs.backward().unwrap().get(&kern).unwrap());
    assert_close(grads.get(&kern).unwrap(), &want, "dw");
}

#[test]
fn strided_views_are_accepted() {
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (2, 3, 9, 8), &d).unwrap().transpose(2, 3).unwrap();
    let kern = Tensor::randn(0f32, 1.0, (5, 3, 3, 3), &d).unwrap();
    let ours = conv2d(&x, &kern, 1, 1).unwrap();
    let theirs = x.conv2d(&kern, 1, 1, 1, 1).unwrap();
    assert_close(&ours, &values_f64(&theirs), "y");
}

/// Train-mode BatchNorm composed from candle ops (the reference).
fn composed_bn(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Tensor {
    let c = x.dim(1).unwrap();
    let mean = x.mean_keepdim((0, 2, 3)).unwrap();
    let centred = x.broadcast_sub(&mean).unwrap();
    let var = centred.sqr().unwrap().mean_keepdim((0, 2, 3)).unwrap();
    let inv = (var + eps).unwrap().sqrt().unwrap().recip().unwrap();
    let scale = inv.broadcast_mul(&gamma.reshape((1, c, 1, 1)).unwrap()).unwrap();
    centred
        .broadcast_mul(&scale)
        .unwrap()
        .broadcast_add(&beta.reshape((1, c, 1, 1)).unwrap())
        .unwrap()
}

#[test]
fn batch_norm_matches_composed_ops() {
    let d = Device::Cpu;
    for (b, c, h, w) in [(4, 3, 5, 7), (1, 6, 8, 8), (2, 40, 3, 2)] {
        let what = format!("{b}x{c}x{h}x{w}");
        let x = (Tensor::randn(0f32, 2.0, (b, c, h, w), &d).unwrap() + 3.0).unwrap();
        let x = Var::from_tensor(&x).unwrap();
        let gamma = Var::from_tensor(&Tensor::randn(1f32, 0.3, c, &d).unwrap()).unwrap();
        let beta = Var::from_tensor(&Tensor::randn(0f32, 0.3, c, &d).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (b, c, h, w), &d).unwrap();

        let stats = batch_stats(&x).unwrap();
        let flat = x.transpose(0, 1).unwrap().flatten_from(1).unwrap();
        let mean = flat.mean(D::Minus1).unwrap();
        let var = flat.broadcast_sub(&mean.unsqueeze(1).unwrap()).unwrap().sqr().unwrap();
        assert_close(&stats.i(0).unwrap(), &values_f64(&mean), &format!("{what} mean"));
        assert_close(&stats.i(1).unwrap(), &values_f64(&var.mean(D::Minus1).unwrap()), &what);

        for relu in [false, true] {
            let what = format!("{what} relu {relu}");
            let ours = batch_norm(&x, &stats, &gamma, &beta, 1e-5, relu).unwrap();
            let mut theirs = composed_bn(&x, &gamma, &beta, 1e-5);
            if relu {
                theirs = theirs.relu().unwrap();
            }
            assert_close(&ours, &values_f64(&theirs), &format!("{what} y"));
            let g1 = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let wanted = [(x.as_tensor(), "dx"), (&gamma, "dgamma"), (&beta, "dbeta")];
            for (t, name) in wanted {
                let want = values_f64(g2.get(t).unwrap());
                assert_close(g1.get(t).unwrap(), &want, &format!("{what} {name}"));
            }
        }
    }
}

#[test]
fn gated_residual_matches_composed_ops() {
    let d = Device::Cpu;
    let var = |shape: (usize, usize, usize, usize)| {
        Var::from_tensor(&Tensor::randn(0f32, 1.0, shape, &d).unwrap()).unwrap()
    };
    for (b, c, h, w) in [(2, 3, 5, 4), (4, 16, 2, 3)] {
        let (y, gate, shortcut) = (var((b, c, h, w)), var((b, c, 1, 1)), var((b, c, h, w)));
        let r = Tensor::randn(0f32, 1.0, (b, c, h, w), &d).unwrap();
        let ours = gated_residual(&y, &gate, &shortcut).unwrap();
        let theirs =
            (y.broadcast_mul(&gate).unwrap() + shortcut.as_tensor()).unwrap().relu().unwrap();
        assert_close(&ours, &values_f64(&theirs), "z");
        let g1 = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (t, name) in [(&y, "dy"), (&gate, "dgate"), (&shortcut, "dshortcut")] {
            assert_close(g1.get(t).unwrap(), &values_f64(g2.get(t).unwrap()), name);
        }
    }
}

#[test]
fn gradients_do_not_depend_on_the_thread_count() {
    let d = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 24, 30, 20), &d).unwrap()).unwrap();
    let kern = Var::from_tensor(&Tensor::randn(0f32, 1.0, (40, 24, 3, 3), &d).unwrap()).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let y = conv2d(&x, &kern, 1, 1).unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            [values(&y), values(g.get(&x).unwrap()), values(g.get(&kern).unwrap())]
        })
    };
    // 1 and 3 threads: one image per thread; 6 threads: images in turn, parallel gemm.
    let one = run(1);
    for threads in [3, 6] {
        let other = run(threads);
        for (a, b) in one.iter().zip(&other) {
            assert!(a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits()), "{threads} threads");
        }
    }
}
