//! memseg's fused training batch norm (memseg_nn::norm) and bilinear resize (memseg_nn::resize)
//! against their definitions computed in f64 (outputs, input and parameter gradients of
//! loss = Σ y · r, running statistics), and against Burn's own operations on the same inputs.

use burn::module::Param;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use memseg_nn::compare::{agreement, assert_close};
use memseg_nn::dist::Group;
use memseg_nn::norm::{Activation, batch_norm_act};
use memseg_nn::resize::resize_bilinear;

const TOL: f64 = 2e-6;

fn values(n: usize, seed: f64, scale: f64, offset: f64) -> Vec<f32> {
    (0..n)
        .map(|i| (offset + scale * ((0.37 * i as f64 + seed).sin() + 0.3 * (1.7 * i as f64).cos())) as f32)
        .collect()
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn tensor<const D: usize>(v: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
}

struct BnReference {
    y: Vec<f64>,
    dx: Vec<f64>,
    dgamma: Vec<f64>,
    dbeta: Vec<f64>,
    mean: Vec<f64>,
    var: Vec<f64>,
}

fn bn_reference(
    x: &[f32],
    [b, c, h, w]: [usize; 4],
    gamma: &[f32],
    beta: &[f32],
    r: &[f32],
    act: Activation,
) -> BnReference {
    let (plane, n) = (h * w, (b * h * w) as f64);
    let at = |i: usize, ch: usize, p: usize| (i * c + ch) * plane + p;
    let mut out = BnReference {
        y: vec![0.0; x.len()],
        dx: vec![0.0; x.len()],
        dgamma: vec![0.0; c],
        dbeta: vec![0.0; c],
        mean: vec![0.0; c],
        var: vec![0.0; c],
    };
    for ch in 0..c {
        let idx: Vec<usize> = (0..b).flat_map(|i| (0..plane).map(move |p| at(i, ch, p))).collect();
        let mean = idx.iter().map(|&k| x[k] as f64).sum::<f64>() / n;
        let var = idx.iter().map(|&k| (x[k] as f64 - mean).powi(2)).sum::<f64>() / n;
        let inv = 1.0 / (var + 1e-5).sqrt();
        let (g, bt) = (gamma[ch] as f64, beta[ch] as f64);
        let mut dz = vec![0.0; idx.len()];
        for (j, &k) in idx.iter().enumerate() {
            let z = (x[k] as f64 - mean) * inv * g + bt;
            let (y, pass) = match act {
                Activation::None => (z, true),
                Activation::Relu => (z.max(0.0), z > 0.0),
                Activation::Relu6 => (z.clamp(0.0, 6.0), z > 0.0 && z < 6.0),
            };
            out.y[k] = y;
            dz[j] = if pass { r[k] as f64 } else { 0.0 };
        }
        let xhat = |k: usize| (x[k] as f64 - mean) * inv;
        let dbeta: f64 = dz.iter().sum();
        let dgamma: f64 = idx.iter().zip(&dz).map(|(&k, d)| d * xhat(k)).sum();
        for (j, &k) in idx.iter().enumerate() {
            out.dx[k] = g * inv * (dz[j] - dbeta / n - xhat(k) * dgamma / n);
        }
        (out.dgamma[ch], out.dbeta[ch], out.mean[ch], out.var[ch]) = (dgamma, dbeta, mean, var);
    }
    out
}

fn batch_norm(c: usize, gamma: &[f32], beta: &[f32], device: &Device) -> BatchNorm {
    let mut bn = BatchNormConfig::new(c).init(device);
    bn.gamma = Param::from_tensor(tensor(gamma, [c], device));
    bn.beta = Param::from_tensor(tensor(beta, [c], device));
    bn
}

/// y, dx, dγ, dβ, running mean and running variance after one training forward.
fn run_bn(
    x: &[f32],
    shape: [usize; 4],
    gamma: &[f32],
    beta: &[f32],
    r: &[f32],
    act: Activation,
    ours: bool,
) -> [Vec<f32>; 6] {
    let device = Device::flex().autodiff();
    let bn = batch_norm(shape[1], gamma, beta, &device);
    let xt = tensor(x, shape, &device).require_grad();
    let y = if ours {
        batch_norm_act(&bn, xt.clone(), act, &Group::solo())
    } else {
        act.apply(bn.forward(xt.clone()))
    };
    let grads = (y.clone() * tensor(r, shape, &device)).sum().backward();
    [
        to_vec(y),
        to_vec(xt.grad(&grads).unwrap()),
        to_vec(bn.gamma.val().grad(&grads).unwrap()),
        to_vec(bn.beta.val().grad(&grads).unwrap()),
        to_vec(bn.running_mean.value_sync()),
        to_vec(bn.running_var.value_sync()),
    ]
}

#[test]
fn fused_batch_norm_matches_the_definition_and_burn() {
    for (shape, offset) in [([3, 5, 7, 9], 0.0), ([2, 4, 16, 17], 3.0), ([1, 3, 33, 31], -1.5)] {
        let [b, c, h, w] = shape;
        let x = values(b * c * h * w, 0.1, 1.3, offset);
        let gamma = values(c, 0.7, 1.0, 1.2);
        let beta = values(c, 1.9, 2.0, 0.5);
        let r = values(x.len(), 2.3, 1.0, 0.0);
        for act in [Activation::None, Activation::Relu, Activation::Relu6] {
            let reference = bn_reference(&x, shape, &gamma, &beta, &r, act);
            let ours = run_bn(&x, shape, &gamma, &beta, &r, act, true);
            let name = format!("{shape:?} {act:?}");
            assert_close(&format!("{name} y"), &ours[0], &reference.y, TOL);
            assert_close(&format!("{name} dx"), &ours[1], &reference.dx, 1e-5);
            assert_close(&format!("{name} dgamma"), &ours[2], &reference.dgamma, 1e-5);
            assert_close(&format!("{name} dbeta"), &ours[3], &reference.dbeta, TOL);
            // Running statistics move by Burn's momentum 0.1 from (0, 1), biased variance.
            let running_mean: Vec<f64> = reference.mean.iter().map(|m| 0.1 * m).collect();
            let running_var: Vec<f64> = reference.var.iter().map(|v| 0.9 + 0.1 * v).collect();
            assert_close(&format!("{name} running mean"), &ours[4], &running_mean, TOL);
            assert_close(&format!("{name} running var"), &ours[5], &running_var, TOL);
            let burn = run_bn(&x, shape, &gamma, &beta, &r, act, false);
            for ((what, o), bv) in ["y", "dx", "dgamma", "dbeta", "mean", "var"]
                .iter()
                .zip(&ours)
                .zip(&burn)
            {
                let b64: Vec<f64> = bv.iter().map(|&v| v as f64).collect();
                let a = agreement(o, &b64);
                assert!(a.relative <= 2e-5, "{name} {what} against Burn: {a:?}");
            }
        }
    }
}

#[test]
fn batch_norm_keeps_burns_path_outside_training() {
    let device = Device::flex();
    let bn = batch_norm(3, &[1.0, 2.0, 0.5], &[0.0, 0.1, -0.2], &device);
    let x = tensor(&values(2 * 3 * 4 * 5, 0.3, 1.0, 0.0), [2, 3, 4, 5], &device);
    let ours = to_vec(batch_norm_act(&bn, x.clone(), Activation::Relu6, &Group::solo()));
    let burn = to_vec(bn.forward(x).clamp(0.0, 6.0));
    assert_eq!(ours, burn);
}

/// The resize of a plane by its definition: each output samples its four neighbours.
fn resize_reference(
    x: &[f32],
    [b, c, h, w]: [usize; 4],
    [ho, wo]: [usize; 2],
    align: bool,
    r: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let src = |o: usize, n_in: usize, n_out: usize| -> (usize, usize, f64) {
        let s = if align {
            if n_out > 1 {
                o as f64 * (n_in - 1) as f64 / (n_out - 1) as f64
            } else {
                0.0
            }
        } else {
            ((o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0)
        };
        let lo = (s.floor() as usize).min(n_in - 1);
        (lo, (lo + 1).min(n_in - 1), s - lo as f64)
    };
    let mut y = vec![0.0; b * c * ho * wo];
    let mut dx = vec![0.0; x.len()];
    for p in 0..b * c {
        for oy in 0..ho {
            let (y0, y1, wy) = src(oy, h, ho);
            for ox in 0..wo {
                let (x0, x1, wx) = src(ox, w, wo);
                let k = (p * ho + oy) * wo + ox;
                for (iy, ix, wt) in [
                    (y0, x0, (1.0 - wy) * (1.0 - wx)),
                    (y0, x1, (1.0 - wy) * wx),
                    (y1, x0, wy * (1.0 - wx)),
                    (y1, x1, wy * wx),
                ] {
                    let i = (p * h + iy) * w + ix;
                    y[k] += wt * x[i] as f64;
                    dx[i] += wt * r[k] as f64;
                }
            }
        }
    }
    (y, dx)
}

#[test]
fn bilinear_resize_matches_the_definition_and_burn() {
    for (shape, size) in [
        ([2, 3, 5, 7], [17, 23]),
        ([1, 4, 16, 16], [64, 64]),
        ([2, 2, 19, 13], [7, 5]),
        ([1, 2, 1, 6], [4, 9]),
    ] {
        for align in [false, true] {
            let x = values(shape.iter().product(), 0.4, 1.0, 0.2);
            let r = values(shape[0] * shape[1] * size[0] * size[1], 1.1, 1.0, 0.0);
            let (y_ref, dx_ref) = resize_reference(&x, shape, size, align, &r);
            let device = Device::flex().autodiff();
            let run = |ours: bool| {
                let xt = tensor(&x, shape, &device).require_grad();
                let y = if ours {
                    resize_bilinear(xt.clone(), size, align)
                } else {
                    interpolate(
                        xt.clone(),
                        InterpolateOptions::new(InterpolateMode::Bilinear)
                            .with_align_corners(align)
                            .with_output_size(size),
                    )
                };
                let grads = (y.clone() * tensor(&r, [shape[0], shape[1], size[0], size[1]], &device))
                    .sum()
                    .backward();
                (to_vec(y), to_vec(xt.grad(&grads).unwrap()))
            };
            let (y, dx) = run(true);
            let name = format!("{shape:?} -> {size:?} align_corners={align}");
            assert_close(&format!("{name} y"), &y, &y_ref, TOL);
            assert_close(&format!("{name} dx"), &dx, &dx_ref, TOL);
            let (by, bdx) = run(false);
            for (what, o, bv) in [("y", &y, &by), ("dx", &dx, &bdx)] {
                let b64: Vec<f64> = bv.iter().map(|&v| v as f64).collect();
                assert!(agreement(o, &b64).relative <= 2.0 * TOL, "{name} {what} against Burn");
            }
        }
    }
}

// Every test of this file again on the AVX2 and the SSE2 path (under qemu-x86_64).
memseg_test_support::every_simd_path!();
