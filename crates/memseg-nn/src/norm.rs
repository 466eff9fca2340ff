//! Training-mode batch norm fused with the activation that follows it, as one Flex operation
//! with its backward pass.
//!
//! Burn 0.22 builds training batch norm from a dozen element-wise operations (each a full
//! pass and a fresh tensor), and ReLU6 as two clamps whose masks are filled element by
//! element, forward and backward. Here the forward reads the input twice (statistics, then the
//! normalised and activated output) and the backward twice (two per-channel sums, then the
//! input gradient). Statistics are those of Burn's batch norm: the batch mean and the biased
//! variance, which also move the running statistics.

use crate::dist;
use crate::flex::{kernels_run_on, tensor, values};
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::BatchNorm;
use burn::tensor::{DType, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// What follows a batch norm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Activation {
    #[default]
    None,
    Relu,
    Relu6,
}

impl Activation {
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Activation::None => x,
            Activation::Relu => burn::tensor::activation::relu(x),
            Activation::Relu6 => x.clamp(0.0, 6.0),
        }
    }

    /// The open interval of outputs `y` at which the gradient passes (clamped outputs pass
    /// none; at the kinks themselves none either, as Burn's relu).
    fn passing(self) -> (f32, f32) {
        match self {
            Activation::None => (f32::NEG_INFINITY, f32::INFINITY),
            Activation::Relu => (0.0, f32::INFINITY),
            Activation::Relu6 => (0.0, 6.0),
        }
    }
}

/// `activation(bn(x))`: the fused operation while training on Flex in f32 with one rank in
/// `group` (or without SyncBN), else Burn's batch norm (or the synchronised one over `group`)
/// and the activation.
pub fn batch_norm_act(bn: &BatchNorm, x: Tensor<4>, activation: Activation, group: &dist::Group) -> Tensor<4> {
    let device = x.device();
    let training = device.is_autodiff() && bn.training.is_enabled();
    let on_flex = kernels_run_on(&device);
    if !training || group.syncs_batch_norm() || !on_flex || x.dtype() != DType::F32 {
        return activation.apply(dist::batch_norm(bn, x, group));
    }
    let (y, mean, variance) = <Dispatch as FusedBatchNorm>::batch_norm_act_train(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        BatchNormAct {
            epsilon: bn.epsilon,
            activation,
        },
    );
    dist::update_running_stats(bn, Tensor::from_dispatch(mean), Tensor::from_dispatch(variance));
    Tensor::from_dispatch(y)
}

/// The constants of one fused batch norm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchNormAct {
    pub epsilon: f64,
    pub activation: Activation,
}

/// The fused training batch norm: output, batch mean and biased batch variance.
#[backend_extension(Flex, Autodiff)]
pub trait FusedBatchNorm: Backend {
    fn batch_norm_act_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        op: BatchNormAct,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Values per f32 partial sum before it is added into f64.
const BLOCK: usize = 512;

crate::multiversion! {
    /// `(Σ (x − shift), Σ (x − shift)²)` over a run: eight f32 lanes per block of [`BLOCK`]
    /// values (so that it vectorises), blocks summed in f64.
    fn shifted_sums(run: &[f32], shift: f32) -> (f64, f64) {
        let (mut s1, mut s2) = (0.0f64, 0.0f64);
        for block in run.chunks(BLOCK) {
            let (mut a, mut q) = ([0.0f32; 8], [0.0f32; 8]);
            let lanes = block.chunks_exact(8);
            for &v in lanes.remainder() {
                a[0] += v - shift;
                q[0] += (v - shift) * (v - shift);
            }
            for chunk in lanes {
                for l in 0..8 {
                    let d = chunk[l] - shift;
                    a[l] += d;
                    q[l] += d * d;
                }
            }
            s1 += a.iter().map(|&v| v as f64).sum::<f64>();
            s2 += q.iter().map(|&v| v as f64).sum::<f64>();
        }
        (s1, s2)
    }
}

/// The gradient reaching the batch norm's output: `dy` where the output `y` lies in the
/// activation's passing interval, else 0 (branch-free, so that loops over it vectorise).
#[inline(always)]
fn passed((lo, hi): (f32, f32), y: f32, dy: f32) -> f32 {
    if (y > lo) & (y < hi) { dy } else { 0.0 }
}

crate::multiversion! {
    /// `(Σ dz, Σ dz · (x − mean))` over a run, as [`shifted_sums`].
    fn gradient_sums(act: (f32, f32), x: &[f32], y: &[f32], dy: &[f32], mean: f32) -> (f64, f64) {
        let (mut s1, mut s2) = (0.0f64, 0.0f64);
        for ((xb, yb), db) in x.chunks(BLOCK).zip(y.chunks(BLOCK)).zip(dy.chunks(BLOCK)) {
            let (mut a, mut q) = ([0.0f32; 8], [0.0f32; 8]);
            let (xl, yl, dl) = (xb.chunks_exact(8), yb.chunks_exact(8), db.chunks_exact(8));
            for ((&xv, &yv), &dv) in xl.remainder().iter().zip(yl.remainder()).zip(dl.remainder()) {
                let dz = passed(act, yv, dv);
                a[0] += dz;
                q[0] += dz * (xv - mean);
            }
            for ((xc, yc), dc) in xl.zip(yl).zip(dl) {
                for l in 0..8 {
                    let dz = passed(act, yc[l], dc[l]);
                    a[l] += dz;
                    q[l] += dz * (xc[l] - mean);
                }
            }
            s1 += a.iter().map(|&v| v as f64).sum::<f64>();
            s2 += q.iter().map(|&v| v as f64).sum::<f64>();
        }
        (s1, s2)
    }
}

crate::multiversion! {
    /// `out = act(x · scale + shift)` over a run (one loop per activation, so that each vectorises).
    fn affine_act(out: &mut [MaybeUninit<f32>], src: &[f32], scale: f32, shift: f32, activation: Activation) {
        match activation {
            Activation::None => out.iter_mut().zip(src).for_each(|(o, &v)| {
                o.write(v * scale + shift);
            }),
            Activation::Relu => out.iter_mut().zip(src).for_each(|(o, &v)| {
                o.write((v * scale + shift).max(0.0));
            }),
            Activation::Relu6 => out.iter_mut().zip(src).for_each(|(o, &v)| {
                o.write((v * scale + shift).clamp(0.0, 6.0));
            }),
        }
    }
}

crate::multiversion! {
    /// `dx = γ/σ · (dz − mean(dz) − (x − mean) · mean(dz · x̂)/σ)` over a run, with
    /// `(γ/σ, mean(dz), mean, mean(dz · x̂)/σ)` as `k`.
    fn input_gradient(out: &mut [MaybeUninit<f32>], runs: (&[f32], &[f32], &[f32]), act: (f32, f32), k: (f32, f32, f32, f32)) {
        let ((x, y, dy), (gs, mean_dz, m, ss)) = (runs, k);
        for (((o, &xv), &yv), &dv) in out.iter_mut().zip(x).zip(y).zip(dy) {
            o.write(gs * (passed(act, yv, dv) - mean_dz - (xv - m) * ss));
        }
    }
}

/// `[batch, channels, plane]` of an NCHW shape.
fn layout(shape: &[usize]) -> (usize, usize, usize) {
    (shape[0], shape[1], shape[2..].iter().product())
}

/// Channel `c`'s runs: one slice of `plane` values per image.
fn runs(data: &[f32], c: usize, (b, ch, plane): (usize, usize, usize)) -> impl Iterator<Item = &[f32]> {
    (0..b).map(move |i| &data[(i * ch + c) * plane..][..plane])
}

/// A `b x ch x plane` tensor written channel by channel in parallel: `f(c, runs)` is handed
/// channel `c`'s run of every image, in image order, writes every value of each, and returns
/// the channel's result. The output is not zeroed first: at training sizes that pass over
/// memory costs as much as one of the operation's own. One task per channel reads the channel's
/// inputs for its statistics and again for its output, so the second read finds them in cache
/// (a channel's share of a training tensor is a few hundred KB; the whole tensor is not).
fn per_channel<T: Send>(
    (b, ch, plane): (usize, usize, usize),
    f: impl Fn(usize, &mut [&mut [MaybeUninit<f32>]]) -> T + Sync,
) -> (Vec<f32>, Vec<T>) {
    let len = b * ch * plane;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    // The output's channel runs are disjoint slices; collect them per channel, then fill.
    let mut by_channel: Vec<Vec<&mut [MaybeUninit<f32>]>> = (0..ch).map(|_| Vec::with_capacity(b)).collect();
    for (k, run) in out.spare_capacity_mut()[..len].chunks_mut(plane).enumerate() {
        by_channel[k % ch].push(run);
    }
    let results = by_channel
        .into_par_iter()
        .enumerate()
        .map(|(c, mut channel_runs)| f(c, &mut channel_runs))
        .collect();
    // SAFETY: the runs cover all `len` values, and `f` writes each of its runs' values (the
    // callers' loops run over the whole run).
    unsafe { out.set_len(len) };
    (out, results)
}

impl FusedBatchNorm for Flex {
    fn batch_norm_act_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        op: BatchNormAct,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let shape = x.shape().dims::<4>();
        let dims = layout(&shape);
        let (b, ch, plane) = dims;
        let n = (b * plane) as f64;
        let (xs, gs, bs) = (values(&x), values(&gamma), values(&beta));
        // Per channel, sums shifted by the channel's first value (no cancellation when the
        // mean is large against the spread): mean and biased variance; then the output.
        let (y, stats) = per_channel(dims, |c, outs| {
            let shift = xs[c * plane];
            let (mut s1, mut s2) = (0.0f64, 0.0f64);
            for run in runs(&xs, c, dims) {
                let (a, q) = shifted_sums(run, shift);
                s1 += a;
                s2 += q;
            }
            let m = s1 / n;
            let (mean, var) = ((shift as f64 + m) as f32, (s2 / n - m * m).max(0.0) as f32);
            let scale = gs[c] / (var as f64 + op.epsilon).sqrt() as f32;
            let shift = bs[c] - mean * scale;
            for (out, src) in outs.iter_mut().zip(runs(&xs, c, dims)) {
                affine_act(out, src, scale, shift, op.activation);
            }
            (mean, var)
        });
        let (mean, var): (Vec<f32>, Vec<f32>) = stats.into_iter().unzip();
        (tensor(y, &shape), tensor(mean, &[ch]), tensor(var, &[ch]))
    }
}

/// The gradients of x, gamma and beta, from the forward's input and output.
#[allow(clippy::too_many_arguments)]
fn batch_norm_act_backward(
    x: FloatTensor<Flex>,
    y: FloatTensor<Flex>,
    gamma: FloatTensor<Flex>,
    mean: FloatTensor<Flex>,
    variance: FloatTensor<Flex>,
    grad: FloatTensor<Flex>,
    op: BatchNormAct,
) -> (FloatTensor<Flex>, FloatTensor<Flex>, FloatTensor<Flex>) {
    let shape = x.shape().dims::<4>();
    let dims = layout(&shape);
    let (b, ch, plane) = dims;
    let n = (b * plane) as f64;
    let (xs, ys, gs, ms, vs, dys) = (
        values(&x),
        values(&y),
        values(&gamma),
        values(&mean),
        values(&variance),
        values(&grad),
    );
    let act = op.activation.passing();
    let inv_std: Vec<f32> = vs
        .iter()
        .map(|&v| (1.0 / (v as f64 + op.epsilon).sqrt()) as f32)
        .collect();
    // dz = dy where the activation passes; dβ = Σ dz, dγ = Σ dz · x̂; then
    // dx = γ/σ · (dz − dβ/N − x̂ · dγ/N).
    let (dx, sums) = per_channel(dims, |c, outs| {
        let (m, s, g) = (ms[c], inv_std[c], gs[c]);
        let (mut dbeta, mut dgamma) = (0.0f64, 0.0f64);
        for ((xr, yr), dyr) in runs(&xs, c, dims).zip(runs(&ys, c, dims)).zip(runs(&dys, c, dims)) {
            let (a, q) = gradient_sums(act, xr, yr, dyr, m);
            dbeta += a;
            dgamma += q;
        }
        let dgamma = dgamma * s as f64;
        let (mean_dz, mean_dzx) = ((dbeta / n) as f32, (dgamma / n) as f32);
        let inputs = runs(&xs, c, dims).zip(runs(&ys, c, dims)).zip(runs(&dys, c, dims));
        for (out, ((xr, yr), dyr)) in outs.iter_mut().zip(inputs) {
            input_gradient(out, (xr, yr, dyr), act, (g * s, mean_dz, m, s * mean_dzx));
        }
        (dbeta, dgamma)
    });
    let dgamma: Vec<f32> = sums.iter().map(|s| s.1 as f32).collect();
    let dbeta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
    (tensor(dx, &shape), tensor(dgamma, &[ch]), tensor(dbeta, &[ch]))
}

#[derive(Debug)]
struct FusedBatchNormBackward;

impl Backward<Flex, 3> for FusedBatchNormBackward {
    /// x (checkpointed), and the output, gamma, mean and variance as values.
    #[allow(clippy::type_complexity)]
    type State = (
        NodeId,
        FloatTensor<Flex>,
        FloatTensor<Flex>,
        FloatTensor<Flex>,
        FloatTensor<Flex>,
        BatchNormAct,
    );

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x_state, y, gamma, mean, variance, op) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(x_state);
        let (dx, dgamma, dbeta) = batch_norm_act_backward(x, y, gamma, mean, variance, grad, op);
        for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, g);
            }
        }
    }
}

impl<C: CheckpointStrategy> FusedBatchNorm for Autodiff<Flex, C> {
    fn batch_norm_act_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        op: BatchNormAct,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let prep = FusedBatchNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful();
        let gamma_value = gamma.primitive().clone();
        let untracked = |t| FloatTensor::<Self>::new(t);
        match prep {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let (y, mean, variance) =
                    Flex::batch_norm_act_train(x.into_primitive(), gamma.into_primitive(), beta.into_primitive(), op);
                let state = (x_state, y.clone(), gamma_value, mean.clone(), variance.clone(), op);
                (prep.finish(state, y), untracked(mean), untracked(variance))
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, variance) =
                    Flex::batch_norm_act_train(x.into_primitive(), gamma.into_primitive(), beta.into_primitive(), op);
                (prep.finish(y), untracked(mean), untracked(variance))
            }
        }
    }
}
