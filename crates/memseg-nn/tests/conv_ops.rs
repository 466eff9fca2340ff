//! memseg's training convolution (memseg_nn::conv) against the definition, computed in f64:
//! the output, and the input and weight gradients of loss = Σ y · r, for dense and depthwise
//! convolutions with odd sizes, strides, dilations and padding, one image (the GEMMs split
//! over the pool) and several (images split over the pool); and against Burn's own Flex
//! convolution on the same inputs.

use burn::module::Param;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::{DType, Device, Tensor, TensorData};
use memseg_nn::compare::{agreement, assert_close};
use memseg_nn::conv::{ConvKind, conv2d, plan};
use memseg_nn::precision::{Precision, autocast};

// f32 sums against an f64 definition: outputs and input gradients sum a few hundred products,
// weight gradients batch x positions of them.
const TOL: f64 = 2e-6;
const WEIGHT_GRAD_TOL: f64 = 1e-5;

#[derive(Clone, Copy, Debug)]
struct Case {
    batch: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    dilation: usize,
    depthwise: bool,
    bias: bool,
}

fn values(n: usize, seed: f64) -> Vec<f32> {
    (0..n)
        .map(|i| ((0.37 * i as f64 + seed).sin() + 0.3 * (1.7 * i as f64).cos()) as f32)
        .collect()
}

fn out_size(n: usize, c: &Case) -> usize {
    (n + 2 * c.pad - c.dilation * (c.k - 1) - 1) / c.stride + 1
}

/// y, dL/dx and dL/dw of loss = Σ y · r by their definitions (index loops, as the formula).
#[allow(clippy::needless_range_loop)]
fn reference(c: &Case, x: &[f32], w: &[f32], bias: &[f32], r: &[f32]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (ho, wo) = (out_size(c.h, c), out_size(c.w, c));
    let per_group = if c.depthwise { 1 } else { c.cin };
    let mut y = vec![0.0f64; c.batch * c.cout * ho * wo];
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; w.len()];
    for b in 0..c.batch {
        for o in 0..c.cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let yi = ((b * c.cout + o) * ho + oy) * wo + ox;
                    let mut acc = if c.bias { bias[o] as f64 } else { 0.0 };
                    for g in 0..per_group {
                        let ci = if c.depthwise { o } else { g };
                        for ky in 0..c.k {
                            for kx in 0..c.k {
                                let iy = (oy * c.stride + ky * c.dilation) as isize - c.pad as isize;
                                let ix = (ox * c.stride + kx * c.dilation) as isize - c.pad as isize;
                                if iy < 0 || ix < 0 || iy >= c.h as isize || ix >= c.w as isize {
                                    continue;
                                }
                                let xi = ((b * c.cin + ci) * c.h + iy as usize) * c.w + ix as usize;
                                let wi = ((o * per_group + g) * c.k + ky) * c.k + kx;
                                acc += w[wi] as f64 * x[xi] as f64;
                                dx[xi] += w[wi] as f64 * r[yi] as f64;
                                dw[wi] += x[xi] as f64 * r[yi] as f64;
                            }
                        }
                    }
                    y[yi] = acc;
                }
            }
        }
    }
    (y, dx, dw)
}

fn layer(c: &Case, w: &[f32], bias: &[f32], device: &Device) -> Conv2d {
    let groups = if c.depthwise { c.cin } else { 1 };
    let mut conv = Conv2dConfig::new([c.cin, c.cout], [c.k, c.k])
        .with_stride([c.stride; 2])
        .with_dilation([c.dilation; 2])
        .with_groups(groups)
        .with_padding(PaddingConfig2d::Explicit(c.pad, c.pad, c.pad, c.pad))
        .with_bias(c.bias)
        .init(device);
    let shape = conv.weight.dims();
    conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w.to_vec(), shape), device));
    if c.bias {
        conv.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(bias.to_vec(), [c.cout]),
            device,
        )));
    }
    conv
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

/// y, dx and dw from either memseg's convolution or Burn's.
fn run(c: &Case, x: &[f32], w: &[f32], bias: &[f32], r: &[f32], ours: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let device = Device::flex().autodiff();
    let conv = layer(c, w, bias, &device);
    let xt = Tensor::<4>::from_data(TensorData::new(x.to_vec(), [c.batch, c.cin, c.h, c.w]), &device).require_grad();
    let y = if ours {
        conv2d(&conv, xt.clone())
    } else {
        conv.forward(xt.clone())
    };
    let rt = Tensor::<4>::from_data(TensorData::new(r.to_vec(), y.dims()), &device);
    let grads = (y.clone() * rt).sum().backward();
    let dx = xt.grad(&grads).expect("input gradient");
    let dw = conv.weight.val().grad(&grads).expect("weight gradient");
    (to_vec(y), to_vec(dx), to_vec(dw))
}

fn check(c: Case) {
    let device = Device::flex();
    let per_group = if c.depthwise { 1 } else { c.cin };
    let x = values(c.batch * c.cin * c.h * c.w, 0.1);
    let w = values(c.cout * per_group * c.k * c.k, 0.7);
    let bias = values(c.cout, 1.9);
    let r = values(c.batch * c.cout * out_size(c.h, &c) * out_size(c.w, &c), 2.3);
    let p = plan(&layer(&c, &w, &bias, &device), c.cin).expect("a memseg plan");
    assert_eq!(
        p.kind,
        if c.depthwise {
            ConvKind::Depthwise
        } else {
            ConvKind::Dense
        }
    );
    let (y_ref, dx_ref, dw_ref) = reference(&c, &x, &w, &bias, &r);
    let (y, dx, dw) = run(&c, &x, &w, &bias, &r, true);
    let name = format!("{c:?}");
    assert_close(&format!("{name} y"), &y, &y_ref, TOL);
    assert_close(&format!("{name} dx"), &dx, &dx_ref, TOL);
    assert_close(&format!("{name} dw"), &dw, &dw_ref, WEIGHT_GRAD_TOL);
    // Burn's convolution on the same inputs agrees to the same order.
    let (by, bdx, bdw) = run(&c, &x, &w, &bias, &r, false);
    for (what, ours, burn) in [("y", &y, &by), ("dx", &dx, &bdx), ("dw", &dw, &bdw)] {
        let burn64: Vec<f64> = burn.iter().map(|&v| v as f64).collect();
        let a = agreement(ours, &burn64);
        assert!(a.relative <= 2.0 * WEIGHT_GRAD_TOL, "{name} {what} against Burn: {a:?}");
    }
}

#[allow(clippy::too_many_arguments)]
fn case(
    batch: usize,
    cin: usize,
    cout: usize,
    hw: (usize, usize),
    k: usize,
    stride: usize,
    pad: usize,
    dilation: usize,
) -> Case {
    Case {
        batch,
        cin,
        cout,
        h: hw.0,
        w: hw.1,
        k,
        stride,
        pad,
        dilation,
        depthwise: false,
        bias: false,
    }
}

#[test]
fn dense_convolutions_match_the_definition() {
    for batch in [1, 3] {
        for (cin, cout, hw, k, s, p, d) in [
            (5, 7, (9, 11), 3, 1, 1, 1),
            (4, 6, (9, 10), 3, 2, 1, 1),
            (3, 5, (13, 12), 3, 1, 2, 2),
            (3, 4, (11, 9), 3, 1, 4, 4),
            (3, 8, (15, 17), 7, 2, 3, 1),
            (6, 5, (7, 9), 1, 1, 0, 1),
            (6, 5, (7, 9), 1, 2, 0, 1),
            (4, 3, (8, 7), 3, 1, 0, 1),
            (2, 3, (3, 3), 3, 1, 6, 6),
        ] {
            check(case(batch, cin, cout, hw, k, s, p, d));
        }
    }
}

/// Each thread keeps its column matrix between calls: a small padded convolution after a large
/// one must see none of the large one's values where its padding is.
#[test]
fn a_kept_column_matrix_leaks_nothing_into_the_next_convolution() {
    for batch in [1, 3] {
        check(case(batch, 8, 4, (16, 18), 3, 1, 1, 1));
        check(case(batch, 2, 3, (5, 4), 3, 1, 2, 2));
        check(case(batch, 3, 2, (6, 5), 3, 2, 3, 1));
    }
}

#[test]
fn dense_convolution_with_bias_matches_the_definition() {
    check(Case {
        bias: true,
        ..case(2, 4, 3, (6, 7), 3, 1, 1, 1)
    });
}

#[test]
fn depthwise_convolutions_match_the_definition() {
    for batch in [1, 3] {
        for (c, hw, s, p, d) in [
            (5, (9, 11), 1, 1, 1),
            (6, (9, 10), 2, 1, 1),
            (4, (13, 12), 1, 2, 2),
            (3, (7, 7), 2, 1, 1),
            (3, (21, 19), 1, 1, 1),
            // Unpadded (the official MobileNetV2's depthwise convolutions), odd and even
            // widths at stride 2, a dilation of 4 wider than half the map.
            (4, (10, 9), 1, 0, 1),
            (4, (11, 10), 2, 0, 1),
            (2, (6, 7), 1, 4, 4),
        ] {
            check(Case {
                depthwise: true,
                ..case(batch, c, c, hw, 3, s, p, d)
            });
        }
    }
}

#[test]
fn grouped_and_asymmetric_convolutions_keep_burns_path() {
    let device = Device::flex();
    let grouped = Conv2dConfig::new([4, 4], [3, 3]).with_groups(2).init(&device);
    assert!(plan(&grouped, 4).is_none());
    let asymmetric = Conv2dConfig::new([4, 4], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 0, 1, 2))
        .init(&device);
    assert!(plan(&asymmetric, 4).is_none());
}

// Every test of this file again on the AVX2 and the SSE2 path (under qemu-x86_64).
memseg_test_support::every_simd_path!();

/// `v` rounded to `precision`'s type and back (round to nearest, ties to even).
fn rounded(v: &[f32], precision: Precision) -> Vec<f32> {
    match precision {
        Precision::F32 => v.to_vec(),
        Precision::Bf16 => v.iter().map(|&x| burn::tensor::bf16::from_f32(x).to_f32()).collect(),
        Precision::F16 => v.iter().map(|&x| burn::tensor::f16::from_f32(x).to_f32()).collect(),
    }
}

/// Inside `autocast`, a convolution computes on its operands rounded to the compute type and
/// rounds its output there, forward and backward (the gradient reaching it is rounded too);
/// the output and both gradients come back as f32. The reference: the f64 definition on the
/// rounded operands. Each result differs from the unrounded f32 definition by more than f32
/// sums would: the convolution really ran in the narrow type. Tolerances: about twice what was
/// measured (bf16 1.4-1.7e-3, the output's rounding to 8 bits of mantissa; f16 3-8e-4, Flex
/// summing f16 products in f16).
#[test]
fn autocast_convolutions_compute_in_the_narrow_type() {
    for (precision, tol) in [(Precision::Bf16, 4e-3), (Precision::F16, 2e-3)] {
        for (depthwise, k, stride, pad, dilation) in [
            (false, 3, 2, 1, 1),
            (true, 3, 2, 1, 1),
            (false, 1, 1, 0, 1),
            (true, 3, 1, 2, 2),
            (false, 3, 1, 2, 2),
            (true, 3, 1, 1, 1),
        ] {
            let c = Case {
                depthwise,
                bias: true,
                ..case(2, 6, if depthwise { 6 } else { 5 }, (9, 7), k, stride, pad, dilation)
            };
            let per_group = if c.depthwise { 1 } else { c.cin };
            let x = values(c.batch * c.cin * c.h * c.w, 0.1);
            let w = values(c.cout * per_group * c.k * c.k, 0.7);
            let bias = values(c.cout, 1.9);
            let r = values(c.batch * c.cout * out_size(c.h, &c) * out_size(c.w, &c), 2.3);
            let round = |v: &[f32]| rounded(v, precision);
            let (y_ref, dx_ref, dw_ref) = reference(&c, &round(&x), &round(&w), &round(&bias), &round(&r));
            let (y_exact, dx_exact, dw_exact) = reference(&c, &x, &w, &bias, &r);
            let device = Device::flex().autodiff();
            let conv = layer(&c, &w, &bias, &device);
            let xt =
                Tensor::<4>::from_data(TensorData::new(x.clone(), [c.batch, c.cin, c.h, c.w]), &device).require_grad();
            let y = autocast(precision, || conv2d(&conv, xt.clone()));
            let rt = Tensor::<4>::from_data(TensorData::new(r.clone(), y.dims()), &device);
            let grads = (y.clone() * rt).sum().backward();
            let dx = xt.grad(&grads).expect("input gradient");
            let dw = conv.weight.val().grad(&grads).expect("weight gradient");
            for t in [y.dtype(), dx.dtype(), dw.dtype()] {
                assert_eq!(t, DType::F32, "{precision}: results come back as f32");
            }
            let name = format!("{precision} {c:?}");
            for (what, ours, reference, exact) in [
                ("y", to_vec(y), &y_ref, &y_exact),
                ("dx", to_vec(dx), &dx_ref, &dx_exact),
                ("dw", to_vec(dw), &dw_ref, &dw_exact),
            ] {
                assert_close(&format!("{name} {what}"), &ours, reference, tol);
                let off = agreement(&ours, exact).relative;
                assert!(
                    off > 1e-4,
                    "{name} {what}: {off:.2e} from the f32 definition: no rounding happened"
                );
            }
        }
    }
}
