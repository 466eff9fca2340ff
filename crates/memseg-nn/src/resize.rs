//! Bilinear resizing for training on the CPU, as one Flex operation with its backward pass.
//!
//! Burn 0.22's Flex resize computes every output pixel from scratch in f64 (four source
//! positions, a floor per axis), and its backward likewise. Here a resize is separable: each
//! source row is first resized along its width, then every output row is a weighted sum of two
//! of those rows, which vectorises; the backward runs the same two steps transposed. Source
//! positions follow Burn's and PyTorch's conventions for both corner settings.

use crate::flex::{kernels_run_on, tensor, values};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{DType, Tensor};
use rayon::prelude::*;

/// Bilinear resize of `[batch, channels, h, w]` to `size`, with the corner convention stated
/// (Burn's own default is `align_corners = true`).
pub fn resize_bilinear(x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if [h, w] == size {
        return x;
    }
    let device = x.device();
    let on_flex = kernels_run_on(&device);
    // Training only: inference keeps Burn's resize (and the goldens measured against it).
    if !on_flex || !device.is_autodiff() || x.dtype() != DType::F32 || h == 0 || w == 0 {
        return interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(align_corners)
                .with_output_size(size),
        );
    }
    let op = Resize { size, align_corners };
    Tensor::from_dispatch(<Dispatch as BilinearResize>::bilinear_resize(x.into_dispatch(), op))
}

/// The output size and corner convention of a resize.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Resize {
    pub size: [usize; 2],
    pub align_corners: bool,
}

/// The resize as a backend operation (its gradient runs inside the backward pass).
#[backend_extension(Flex, Autodiff)]
pub trait BilinearResize: Backend {
    fn bilinear_resize(x: FloatTensor<Self>, op: Resize) -> FloatTensor<Self>;
}

/// For each output position along one axis: the two source positions and the second's weight.
fn taps(n_in: usize, n_out: usize, align_corners: bool) -> Vec<(usize, usize, f32)> {
    let ratio = if align_corners {
        (n_in as f64 - 1.0) / (n_out.max(2) - 1) as f64
    } else {
        n_in as f64 / n_out as f64
    };
    (0..n_out)
        .map(|o| {
            let src = if align_corners {
                o as f64 * ratio
            } else {
                (o as f64 + 0.5) * ratio - 0.5
            };
            let low = src.floor().max(0.0) as usize;
            let low = low.min(n_in - 1);
            let high = (low + 1).min(n_in - 1);
            (low, high, (src - low as f64).max(0.0) as f32)
        })
        .collect()
}

fn resize_plane(
    src: &[f32],
    [h, w]: [usize; 2],
    [ho, wo]: [usize; 2],
    ys: &[(usize, usize, f32)],
    xs: &[(usize, usize, f32)],
    out: &mut [f32],
) {
    // Every source row resized along its width.
    let mut rows = vec![0.0f32; h * wo];
    for (row, dst) in src.chunks_exact(w).zip(rows.chunks_exact_mut(wo)) {
        for (d, &(x0, x1, wx)) in dst.iter_mut().zip(xs) {
            *d = row[x0] * (1.0 - wx) + row[x1] * wx;
        }
    }
    for (dst, &(y0, y1, wy)) in out.chunks_exact_mut(wo).zip(ys).take(ho) {
        let (a, b) = (&rows[y0 * wo..(y0 + 1) * wo], &rows[y1 * wo..(y1 + 1) * wo]);
        for ((d, &p), &q) in dst.iter_mut().zip(a).zip(b) {
            *d = p * (1.0 - wy) + q * wy;
        }
    }
}

fn resize_plane_backward(
    grad: &[f32],
    [h, w]: [usize; 2],
    wo: usize,
    ys: &[(usize, usize, f32)],
    xs: &[(usize, usize, f32)],
    out: &mut [f32],
) {
    let mut rows = vec![0.0f32; h * wo];
    for (g, &(y0, y1, wy)) in grad.chunks_exact(wo).zip(ys) {
        for (r, &v) in rows[y0 * wo..(y0 + 1) * wo].iter_mut().zip(g) {
            *r += v * (1.0 - wy);
        }
        for (r, &v) in rows[y1 * wo..(y1 + 1) * wo].iter_mut().zip(g) {
            *r += v * wy;
        }
    }
    for (row, dst) in rows.chunks_exact(wo).zip(out.chunks_exact_mut(w)) {
        for (&v, &(x0, x1, wx)) in row.iter().zip(xs) {
            dst[x0] += v * (1.0 - wx);
            dst[x1] += v * wx;
        }
    }
}

impl BilinearResize for Flex {
    fn bilinear_resize(x: FloatTensor<Self>, op: Resize) -> FloatTensor<Self> {
        let [b, c, h, w] = x.shape().dims::<4>();
        let [ho, wo] = op.size;
        let (ys, xs) = (taps(h, ho, op.align_corners), taps(w, wo, op.align_corners));
        let src = values(&x);
        let mut out = vec![0.0f32; b * c * ho * wo];
        out.par_chunks_mut(ho * wo)
            .zip(src.par_chunks(h * w))
            .for_each(|(dst, plane)| {
                resize_plane(plane, [h, w], [ho, wo], &ys, &xs, dst);
            });
        tensor(out, &[b, c, ho, wo])
    }
}

/// The input gradient of a resize from an input of `[h, w]`.
fn resize_backward(grad: &FloatTensor<Flex>, [h, w]: [usize; 2], op: Resize) -> FloatTensor<Flex> {
    let [b, c, ho, wo] = grad.shape().dims::<4>();
    let (ys, xs) = (taps(h, ho, op.align_corners), taps(w, wo, op.align_corners));
    let g = values(grad);
    let mut out = vec![0.0f32; b * c * h * w];
    out.par_chunks_mut(h * w)
        .zip(g.par_chunks(ho * wo))
        .for_each(|(dst, plane)| {
            resize_plane_backward(plane, [h, w], wo, &ys, &xs, dst);
        });
    tensor(out, &[b, c, h, w])
}

#[derive(Debug)]
struct ResizeBackward;

impl Backward<Flex, 1> for ResizeBackward {
    type State = ([usize; 2], Resize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (input_size, op) = ops.state;
        if let Some(node) = node {
            grads.register::<Flex>(node.id, resize_backward(&grad, input_size, op));
        }
    }
}

impl<C: CheckpointStrategy> BilinearResize for Autodiff<Flex, C> {
    fn bilinear_resize(x: FloatTensor<Self>, op: Resize) -> FloatTensor<Self> {
        let [_, _, h, w] = x.primitive().shape().dims::<4>();
        match ResizeBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(([h, w], op), Flex::bilinear_resize(x.into_primitive(), op)),
            OpsKind::UnTracked(prep) => prep.finish(Flex::bilinear_resize(x.into_primitive(), op)),
        }
    }
}
