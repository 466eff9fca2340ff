//! Losses that Burn does not provide in the form segmentation needs.
//!
//! While training on Flex in f32 the masked cross entropy is one operation with its backward
//! pass: Burn builds it from a log-softmax, a mask, a gather and a sum, each a pass over the
//! B x C x H x W logits (and more for their gradients). The fused forward reads the logits twice
//! (the per-pixel maximum, then the sum of exponentials) and keeps both per pixel; the backward
//! writes the gradient in one pass.

use crate::flex::{kernels_run_on, pixel_chunks, tensor, values};
use crate::simd::exp_nonpositive;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::activation::log_softmax;
use burn::tensor::{DType, Int, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::Arc;

/// The label value that marks pixels without ground truth.
pub const IGNORE_INDEX: i64 = 255;

/// Cross entropy over B x C x H x W logits against B x H x W labels, ignoring `IGNORE_INDEX`,
/// as `torch.nn.CrossEntropyLoss(weight, ignore_index=255)`: the mean over the non-ignored
/// pixels, weighted by the class weights when given (sum of w[y] * nll / sum of w[y]).
/// Burn's own `CrossEntropyLoss` gathers before masking and panics on 255.
pub fn masked_cross_entropy(logits: Tensor<4>, labels: Tensor<3, Int>, class_weights: Option<&Tensor<1>>) -> Tensor<1> {
    let (weighted_nll, weight) = masked_cross_entropy_sums(logits, labels, class_weights);
    weighted_nll / weight.clamp_min(f32::MIN_POSITIVE)
}

/// The two sums of [`masked_cross_entropy`]: sum of w[y] * nll and sum of w[y] over the
/// non-ignored pixels. Data-parallel training divides the first by the second summed over all
/// ranks, so the loss is normalised by the global count, not by each rank's.
///
/// # Panics
/// If a label is neither [`IGNORE_INDEX`] nor a class index of the logits: the data loaders
/// turn every label value into a train id or the ignore value, or fail naming the file.
pub fn masked_cross_entropy_sums(
    logits: Tensor<4>,
    labels: Tensor<3, Int>,
    class_weights: Option<&Tensor<1>>,
) -> (Tensor<1>, Tensor<1>) {
    if kernels_run_on(&logits.device()) && logits.dtype() == DType::F32 {
        let targets = CrossEntropyTargets {
            labels: labels
                .into_data()
                .convert::<i64>()
                .try_into_vec::<i64>()
                .expect("i64 labels")
                .into(),
            class_weights: class_weights.map(|w| {
                w.clone()
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .expect("f32 weights")
                    .into()
            }),
        };
        let (nll, weight) = <Dispatch as FusedCrossEntropy>::masked_cross_entropy_sums(logits.into_dispatch(), targets);
        return (Tensor::from_dispatch(nll), Tensor::from_dispatch(weight));
    }
    burn_masked_cross_entropy_sums(logits, labels, class_weights)
}

/// [`masked_cross_entropy_sums`] from Burn's operations (other backends, f64, and the reference
/// of the fused one).
pub fn burn_masked_cross_entropy_sums(
    logits: Tensor<4>,
    labels: Tensor<3, Int>,
    class_weights: Option<&Tensor<1>>,
) -> (Tensor<1>, Tensor<1>) {
    let logp = log_softmax(logits, 1);
    let valid = labels.clone().not_equal_elem(IGNORE_INDEX);
    let safe = labels.mask_fill(valid.clone().bool_not(), 0);
    let index = safe.clone().unsqueeze_dim::<4>(1);
    let nll = logp.gather(1, index).squeeze_dim::<3>(1).neg();
    let mut weight = valid.float();
    if let Some(w) = class_weights {
        let [b, h, wd] = safe.dims();
        let per_pixel = w.clone().select(0, safe.reshape([b * h * wd])).reshape([b, h, wd]);
        weight = weight * per_pixel;
    }
    ((nll * weight.clone()).sum(), weight.sum())
}

/// The labels (B x H x W, row-major) and class weights of a fused cross entropy.
#[derive(Clone, Debug, PartialEq)]
pub struct CrossEntropyTargets {
    pub labels: Arc<[i64]>,
    pub class_weights: Option<Arc<[f32]>>,
}

impl CrossEntropyTargets {
    /// The weight of pixel `p` (0 where ignored) and its class.
    #[inline(always)]
    fn pixel(&self, p: usize, classes: usize) -> (f32, usize) {
        let y = self.labels[p];
        if y == IGNORE_INDEX {
            return (0.0, 0);
        }
        assert!(
            (0..classes as i64).contains(&y),
            "label {y} is neither a class index (0..{classes}) nor the ignore value {IGNORE_INDEX}"
        );
        let y = y as usize;
        (self.class_weights.as_ref().map_or(1.0, |w| w[y]), y)
    }
}

/// The fused masked cross entropy: `(Σ w[y]·nll, Σ w[y])`, each of shape `[1]`.
#[backend_extension(Flex, Autodiff)]
pub trait FusedCrossEntropy: Backend {
    fn masked_cross_entropy_sums(
        logits: FloatTensor<Self>,
        targets: CrossEntropyTargets,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// Pixels per task: a chunk's per-pixel maxima and sums stay in registers' reach while the
/// class planes stream by.
const CHUNK: usize = 256;

/// Per pixel, the logits' maximum over the classes and the sum of `exp(x − max)`.
struct SoftmaxStats {
    max: Vec<f32>,
    sum: Vec<f32>,
}

/// Autodiff state must be `Debug`: the size, not the values.
impl std::fmt::Debug for SoftmaxStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SoftmaxStats({} pixels)", self.max.len())
    }
}

crate::multiversion! {
    /// One chunk of pixels (`len` from `p0` of image `i`): maximum and sum of exponentials
    /// into `max` / `sum`. `sum` starts as Σ x·0, which is NaN where a logit is NaN or
    /// infinite (the maximum skips NaNs, and the polynomial exp clamps them).
    fn chunk_stats(xs: &[f32], dims: (usize, usize, usize), p0: usize, max: &mut [f32], sum: &mut [f32]) {
        let ((i, c, plane), len) = (dims, max.len());
        max.fill(f32::NEG_INFINITY);
        sum.fill(0.0);
        for k in 0..c {
            let row = &xs[(i * c + k) * plane + p0..][..len];
            for ((m, s), &v) in max.iter_mut().zip(sum.iter_mut()).zip(row) {
                *m = m.max(v);
                *s += v * 0.0;
            }
        }
        for k in 0..c {
            let row = &xs[(i * c + k) * plane + p0..][..len];
            for ((s, &m), &v) in sum.iter_mut().zip(max.iter()).zip(row) {
                *s += exp_nonpositive(v - m);
            }
        }
    }
}

crate::multiversion! {
    /// One chunk's gradient, `scale · softmax − scale · [y = class]` per class and pixel: into
    /// `dst` (the chunk's run of each class plane, in class order), from the logits of image `i`
    /// from pixel `p0`, the chunk's per-pixel maximum, `scale / Σ exp`, `scale` and class.
    fn chunk_gradient(
        dst: &mut [&mut [MaybeUninit<f32>]],
        xs: &[f32],
        image: (usize, usize, usize),
        p0: usize,
        pixels: (&[f32], &[f32], &[f32], &[u32]),
    ) {
        let ((i, c, plane), (max, k_scale, scale, classes)) = (image, pixels);
        for (k, run) in dst.iter_mut().enumerate() {
            let row = &xs[(i * c + k) * plane + p0..][..run.len()];
            let own = classes.iter().zip(scale);
            for ((((d, &v), &m), &ks), (&y, &g)) in run.iter_mut().zip(row).zip(max).zip(k_scale).zip(own) {
                let own = if y == k as u32 { g } else { 0.0 };
                d.write(exp_nonpositive(v - m) * ks - own);
            }
        }
    }
}

/// The chunks of a `b x plane` pixel grid: (image, first pixel, pixels).
fn chunks(b: usize, plane: usize) -> Vec<(usize, usize, usize)> {
    (0..b)
        .flat_map(|i| (0..plane).step_by(CHUNK).map(move |p0| (i, p0, CHUNK.min(plane - p0))))
        .collect()
}

fn forward(xs: &[f32], dims: (usize, usize, usize), targets: &CrossEntropyTargets) -> ((f64, f64), SoftmaxStats) {
    let (b, c, plane) = dims;
    let parts: Vec<(f64, f64, Vec<f32>, Vec<f32>)> = chunks(b, plane)
        .into_par_iter()
        .map(|(i, p0, len)| {
            let (mut max, mut sum) = (vec![0.0; len], vec![0.0; len]);
            chunk_stats(xs, (i, c, plane), p0, &mut max, &mut sum);
            // A NaN or infinite logit anywhere makes the loss NaN, even at an ignored pixel, so
            // that training stops on it rather than learning around it.
            let mut nll = if sum.iter().any(|s| !s.is_finite()) {
                f64::NAN
            } else {
                0.0
            };
            let mut weight = 0.0f64;
            for j in 0..len {
                let (w, y) = targets.pixel(i * plane + p0 + j, c);
                if w != 0.0 {
                    let logp = xs[(i * c + y) * plane + p0 + j] - max[j] - sum[j].ln();
                    nll -= f64::from(w) * f64::from(logp);
                    weight += f64::from(w);
                }
            }
            (nll, weight, max, sum)
        })
        .collect();
    let (mut total, mut weight) = (0.0, 0.0);
    let (mut max, mut sum) = (Vec::with_capacity(b * plane), Vec::with_capacity(b * plane));
    for (n, w, m, s) in parts {
        total += n;
        weight += w;
        max.extend(m);
        sum.extend(s);
    }
    ((total, weight), SoftmaxStats { max, sum })
}

fn backward(
    xs: &[f32],
    dims: (usize, usize, usize),
    targets: &CrossEntropyTargets,
    stats: &SoftmaxStats,
    grad: f32,
) -> Vec<f32> {
    let (_, c, plane) = dims;
    // Not zeroed first: every value is written below. Each task takes one chunk of pixels of one
    // image across all its class planes (the chunk's per-pixel values stay in cache), as the
    // chunk's run of each plane: disjoint slices, collected per chunk.
    let mut out: Vec<f32> = Vec::with_capacity(xs.len());
    let per_image = plane.div_ceil(CHUNK);
    let by_chunk = pixel_chunks(&mut out.spare_capacity_mut()[..xs.len()], dims, CHUNK);
    by_chunk.into_par_iter().enumerate().for_each(|(n, mut runs)| {
        let (i, p0) = (n / per_image, (n % per_image) * CHUNK);
        let first = i * plane + p0;
        let px = first..first + runs.first().map_or(0, |r| r.len());
        // Per pixel: the incoming gradient times its weight (0 where ignored), that over Σ exp,
        // and its class.
        let (scale, classes): (Vec<f32>, Vec<u32>) = px
            .clone()
            .map(|p| {
                let (w, y) = targets.pixel(p, c);
                (grad * w, y as u32)
            })
            .unzip();
        let k_scale: Vec<f32> = scale.iter().zip(&stats.sum[px.clone()]).map(|(g, s)| g / s).collect();
        let pixels = (&stats.max[px], &k_scale[..], &scale[..], &classes[..]);
        chunk_gradient(&mut runs, xs, (i, c, plane), p0, pixels);
    });
    // SAFETY: the chunks' runs cover all values, and `chunk_gradient` writes each of them.
    unsafe { out.set_len(xs.len()) };
    out
}

fn nchw(shape: &[usize]) -> (usize, usize, usize) {
    (shape[0], shape[1], shape[2..].iter().product())
}

impl FusedCrossEntropy for Flex {
    fn masked_cross_entropy_sums(
        logits: FloatTensor<Self>,
        targets: CrossEntropyTargets,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let dims = nchw(&logits.shape().dims::<4>());
        let ((nll, weight), _) = forward(&values(&logits), dims, &targets);
        (tensor(vec![nll as f32], &[1]), tensor(vec![weight as f32], &[1]))
    }
}

#[derive(Debug)]
struct FusedCrossEntropyBackward;

impl Backward<Flex, 1> for FusedCrossEntropyBackward {
    /// The logits (checkpointed), the targets and the per-pixel softmax statistics.
    type State = (NodeId, CrossEntropyTargets, Arc<SoftmaxStats>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_logits] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (logits_state, targets, stats) = ops.state;
        let Some(node) = node_logits else { return };
        let logits = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(logits_state);
        let shape = logits.shape().dims::<4>();
        let g = values(&grad)[0];
        let dx = backward(&values(&logits), nchw(&shape), &targets, &stats, g);
        grads.register::<Flex>(node.id, tensor(dx, &shape));
    }
}

impl<C: CheckpointStrategy> FusedCrossEntropy for Autodiff<Flex, C> {
    fn masked_cross_entropy_sums(
        logits: FloatTensor<Self>,
        targets: CrossEntropyTargets,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let prep = FusedCrossEntropyBackward
            .prepare::<C>([logits.node()])
            .compute_bound()
            .stateful();
        let untracked = |t| FloatTensor::<Self>::new(t);
        match prep {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&logits);
                let x = logits.into_primitive();
                let dims = nchw(&x.shape().dims::<4>());
                let ((nll, weight), stats) = forward(&values(&x), dims, &targets);
                let stats = Arc::new(stats);
                let nll = tensor(vec![nll as f32], &[1]);
                (
                    prep.finish((state, targets, stats), nll),
                    untracked(tensor(vec![weight as f32], &[1])),
                )
            }
            OpsKind::UnTracked(prep) => {
                let (nll, weight) = Flex::masked_cross_entropy_sums(logits.into_primitive(), targets);
                (prep.finish(nll), untracked(weight))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    /// The fused loss and its gradient against Burn's operations: odd sizes, ignored pixels,
    /// class weights, logits large enough that an unshifted softmax would overflow.
    #[test]
    fn fused_cross_entropy_matches_burns_operations() {
        let device = Device::flex().autodiff();
        for (b, c, h, w, weighted) in [(2, 5, 7, 9, false), (1, 3, 17, 31, true), (3, 24, 5, 4, true)] {
            let n = b * c * h * w;
            let x: Vec<f32> = (0..n).map(|i| 30.0 * ((i as f32 * 0.37).sin())).collect();
            let labels: Vec<i64> = (0..b * h * w)
                .map(|i| if i % 7 == 3 { IGNORE_INDEX } else { (i * 5 % c) as i64 })
                .collect();
            let weights = weighted.then(|| {
                Tensor::<1>::from_data(
                    TensorData::new((0..c).map(|k| 0.5 + k as f32 * 0.25).collect::<Vec<_>>(), [c]),
                    &device,
                )
            });
            let run = |fused: bool| {
                let logits = Tensor::<4>::from_data(TensorData::new(x.clone(), [b, c, h, w]), &device).require_grad();
                let y = Tensor::<3, Int>::from_data(TensorData::new(labels.clone(), [b, h, w]), &device);
                let (nll, weight) = if fused {
                    masked_cross_entropy_sums(logits.clone(), y, weights.as_ref())
                } else {
                    burn_masked_cross_entropy_sums(logits.clone(), y, weights.as_ref())
                };
                let loss = nll.clone() / weight.clone();
                let grads = loss.backward();
                let g = logits.grad(&grads).unwrap().into_data().try_into_vec::<f32>().unwrap();
                let scalar = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap()[0] as f64;
                (scalar(nll), scalar(weight), g)
            };
            let (ours, theirs) = (run(true), run(false));
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
            assert!(rel(ours.0, theirs.0) < 1e-5, "nll {} vs {}", ours.0, theirs.0);
            assert_eq!(ours.1, theirs.1, "weight sums");
            let reference: Vec<f64> = theirs.2.iter().map(|&v| f64::from(v)).collect();
            let a = crate::compare::agreement(&ours.2, &reference);
            assert!(a.relative < 1e-5, "{b}x{c}x{h}x{w}: gradient {a:?}");
        }
    }

    #[test]
    fn a_nan_logit_makes_the_loss_nan() {
        let device = Device::flex();
        let mut x = vec![0.5f32; 2 * 3 * 4];
        x[5] = f32::NAN;
        let logits = Tensor::<4>::from_data(TensorData::new(x, [1, 2, 3, 4]), &device);
        let y = Tensor::<3, Int>::from_data(TensorData::new(vec![0i64; 12], [1, 3, 4]), &device);
        let (nll, _) = masked_cross_entropy_sums(logits, y, None);
        assert!(nll.into_data().try_into_vec::<f32>().unwrap()[0].is_nan());
    }
}
