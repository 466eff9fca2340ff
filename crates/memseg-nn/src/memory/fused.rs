//! The memory's training read (Eq. 1-4) and its two losses (Eq. 11 and the compactness loss) as
//! Flex operations with their backward passes, for training in f32 on the CPU.
//!
//! Burn composes them from some twenty operations, most of them passes over the N x D query
//! rows (the permuted copy, the norm and the division, the residual, the copies of each
//! position's nearest and second items, the distances) and as many again for the gradients:
//! on ResNet18-DeepLabv3 at 512 x 512, batch 8, that is 16 MB a pass. Here the forward reads the
//! B x D x h x w features where they are, an image (or a tile of its positions) per task, each
//! channel's run front to back: one pass for the norms and the scores, one for the output (the
//! distances follow from the first pass's sums). The read's backward takes two passes, the
//! losses' one.

use crate::flex::{pixel_chunks, tensor, values};
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Int, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::Arc;

/// Tasks per thread at least, when a batch has fewer images than that: each task takes a
/// tile of positions of one image, else a whole image.
const TASKS_PER_THREAD: usize = 2;

/// Below this the query's norm is clamped, as `F.normalize` does (and its gradient is zero).
const NORM_EPS: f32 = 1e-12;

/// `torch.nn.TripletMarginLoss`'s eps, added to every difference inside the distance.
const DISTANCE_EPS: f32 = 1e-6;

/// The constants of one training read: the items and what [`super::MemoryOptions`] says.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadOp {
    /// K x D items, row-major (unit rows).
    pub items: Arc<[f32]>,
    pub k: usize,
    pub normalize_query: bool,
    pub detach_read_weights: bool,
    pub margin: f32,
    /// What the sum of the per-position triplet terms is divided by (positions, or images).
    pub triplet_divisor: f64,
    /// What the sum of squared distances to the nearest item is divided by (positions x D).
    pub compact_divisor: f64,
}

/// The outputs of [`read_train`].
pub struct TrainRead {
    /// G, shaped as the features (B x D x h x w).
    pub refined: Tensor<4>,
    /// The triplet loss and the compactness loss, `[2]`.
    pub losses: Tensor<1>,
    /// N x K cosine similarities (detached), positions in (b, h, w) order.
    pub scores: Tensor<2>,
    /// Each position's most similar item.
    pub nearest: Tensor<1, Int>,
    /// Each position's clamped feature norm (detached), what the query is divided by.
    pub norms: Tensor<1>,
}

/// The fused read and losses on B x D x h x w features, with the items and gamma.
pub fn read_train(features: Tensor<4>, gamma: Tensor<1>, op: ReadOp) -> TrainRead {
    let (refined, losses, scores, nearest, norms) =
        <Dispatch as FusedMemory>::memory_read_train(features.into_dispatch(), gamma.into_dispatch(), op);
    TrainRead {
        refined: Tensor::from_dispatch(refined),
        losses: Tensor::from_dispatch(losses),
        scores: Tensor::from_dispatch(scores),
        nearest: Tensor::<1>::from_dispatch(nearest).int(),
        norms: Tensor::from_dispatch(norms),
    }
}

/// The fused training read: `(G, [triplet, compact], scores, nearest (as floats), norms)`.
#[backend_extension(Flex, Autodiff)]
pub trait FusedMemory: Backend {
    #[allow(clippy::type_complexity)]
    fn memory_read_train(
        features: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        op: ReadOp,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );
}

/// What the forward keeps per position for the backward passes (and the write).
#[derive(Default)]
struct PerPosition {
    /// The raw feature norms (before the clamp) and the sums of the features.
    norms: Vec<f32>,
    sums: Vec<f32>,
    /// N x K cosines and read weights.
    scores: Vec<f32>,
    weights: Vec<f32>,
    nearest: Vec<u32>,
    second: Vec<u32>,
    /// The triplet distances to the nearest and the second item.
    near_distance: Vec<f32>,
    second_distance: Vec<f32>,
    /// Each position's triplet term before the clamp at 0 (its gradient passes above 0).
    triplet_terms: Vec<f32>,
}

impl PerPosition {
    fn append(&mut self, tile: PerPosition) {
        self.norms.extend(tile.norms);
        self.sums.extend(tile.sums);
        self.scores.extend(tile.scores);
        self.weights.extend(tile.weights);
        self.nearest.extend(tile.nearest);
        self.second.extend(tile.second);
        self.near_distance.extend(tile.near_distance);
        self.second_distance.extend(tile.second_distance);
        self.triplet_terms.extend(tile.triplet_terms);
    }

    fn clamped_norm(&self, i: usize) -> f32 {
        self.norms[i].max(NORM_EPS)
    }
}

/// The forward's state for the backward passes: the features' (B, D, h·w), the items as the
/// passes read them and every position's values.
struct Saved {
    dims: (usize, usize, usize),
    /// The items transposed, D x K, for the passes' per-channel item values.
    items_t: Vec<f32>,
    at: PerPosition,
}

/// Autodiff state must be `Debug`: the size, not the values.
impl std::fmt::Debug for Saved {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Saved({:?})", self.dims)
    }
}

/// Positions per tile of an image of `plane` positions: the whole image (each channel one
/// contiguous run, read front to back) when the batch gives every thread
/// [`TASKS_PER_THREAD`] images, else an even share of it.
fn tile_len(b: usize, plane: usize) -> usize {
    let splits = (TASKS_PER_THREAD * rayon::current_num_threads()).div_ceil(b.max(1));
    plane.div_ceil(splits).max(1)
}

/// The tiles of positions of `b` images of `plane` positions: (image, first position, length).
fn tiles(b: usize, plane: usize) -> Vec<(usize, usize, usize)> {
    let chunk = tile_len(b, plane);
    (0..b)
        .flat_map(|i| (0..plane).step_by(chunk).map(move |p0| (i, p0, chunk.min(plane - p0))))
        .collect()
}

/// The D channel runs of one tile of an NCHW tensor.
fn tile_rows(xs: &[f32], (d, plane): (usize, usize), (i, p0, len): (usize, usize, usize)) -> Vec<&[f32]> {
    (0..d).map(|c| &xs[(i * d + c) * plane + p0..][..len]).collect()
}

/// A new B x D x plane tensor written tile by tile in parallel: `tile` gets each tile's D
/// output runs and its (image, first position, length), and must write every value of those
/// runs (the kernels here do). The tensor and the tiles' results, in position order.
fn per_tile<R: Send>(
    dims @ (b, _, plane): (usize, usize, usize),
    tile: impl Fn(&mut [&mut [MaybeUninit<f32>]], (usize, usize, usize)) -> R + Sync,
) -> (Vec<f32>, Vec<R>) {
    let len = dims.0 * dims.1 * dims.2;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let runs = pixel_chunks(&mut out.spare_capacity_mut()[..len], dims, tile_len(b, plane));
    let results = runs
        .into_par_iter()
        .zip(tiles(b, plane))
        .map(|(mut runs, t)| tile(&mut runs, t))
        .collect();
    // SAFETY: the tiles' runs cover every value, and `tile` writes each of them.
    unsafe { out.set_len(len) };
    (out, results)
}

crate::multiversion! {
    /// Per position of a tile (channel runs `x` and `y`): Σ_c x·y, Σ_c x, and item-major (K x
    /// len) Σ_c y·m_j, with `items_t` D x K. Channel by channel, each run read once while
    /// the per-position sums stay in cache.
    fn tile_dots(x: &[&[f32]], y: &[&[f32]], items_t: &[f32], sums: (&mut [f32], &mut [f32]), dots: &mut [f32]) {
        let (xy, x_sum) = sums;
        let (d, len) = (x.len(), xy.len());
        let k = items_t.len() / d.max(1);
        xy.fill(0.0);
        x_sum.fill(0.0);
        dots.fill(0.0);
        for (c, (xr, yr)) in x.iter().zip(y).enumerate() {
            for (((s, t), &xv), &yv) in xy.iter_mut().zip(x_sum.iter_mut()).zip(xr.iter()).zip(yr.iter()) {
                *s += xv * yv;
                *t += xv;
            }
            for (acc, &m) in dots.chunks_exact_mut(len).zip(&items_t[c * k..][..k]) {
                for (a, &yv) in acc.iter_mut().zip(yr.iter()) {
                    *a += yv * m;
                }
            }
        }
    }
}

crate::multiversion! {
    /// `out_c = a·x_c + b·y_c + e + Σ_j C_j m_jc` at every position of a tile, channel by
    /// channel: `x` and `y` are channel runs (`y` empty: no such term), `a`, `b`, `e` one value
    /// per position, `item_coefficients` the C_j (K x len, item-major; empty: no such term),
    /// `items_t` D x K. The output G, and both backward passes, are of this form.
    fn tile_combine(
        x: &[&[f32]],
        y: &[&[f32]],
        coefficients: (&[f32], &[f32], &[f32]),
        item_coefficients: &[f32],
        items_t: &[f32],
        out: &mut [&mut [MaybeUninit<f32>]],
    ) {
        let (a, b, e) = coefficients;
        let (d, len) = (x.len(), a.len());
        let k = items_t.len() / d.max(1);
        let mut acc = vec![0.0f32; len];
        for (c, (xr, dst)) in x.iter().zip(out.iter_mut()).enumerate() {
            for (((v, &xv), &av), &ev) in acc.iter_mut().zip(xr.iter()).zip(a).zip(e) {
                *v = av * xv + ev;
            }
            if let Some(yr) = y.get(c) {
                for ((v, &yv), &bv) in acc.iter_mut().zip(yr.iter()).zip(b) {
                    *v += bv * yv;
                }
            }
            for (cj, &m) in item_coefficients.chunks_exact(len).zip(&items_t[c * k..][..k]) {
                for (v, &cv) in acc.iter_mut().zip(cj) {
                    *v += cv * m;
                }
            }
            for (o, &v) in dst.iter_mut().zip(&acc) {
                o.write(v);
            }
        }
    }
}

/// The items transposed, D x K: a channel's K values side by side.
fn transposed(items: &[f32], k: usize, d: usize) -> Vec<f32> {
    (0..d * k).map(|t| items[(t % k) * d + t / k]).collect()
}

/// `v` clamped at 0 from below, NaN kept (`f64::max` would turn it into 0): a NaN feature
/// must make the losses NaN, which stops training.
fn at_least_zero(v: f64) -> f64 {
    if v < 0.0 { 0.0 } else { v }
}

/// Per item, |m_j|² and Σ_c m_jc, in f64.
fn item_sums(items: &[f32], d: usize) -> Vec<(f64, f64)> {
    items
        .chunks_exact(d.max(1))
        .map(|m| {
            let sq = m.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            (sq, m.iter().map(|&v| f64::from(v)).sum())
        })
        .collect()
}

/// The forward of one tile: writes G into `out`; returns the tile's per-position values and
/// its sums of triplet terms and of squared distances to the nearest item.
///
/// The distances come from per-position sums, so that no pass gathers each position's items:
/// |b − m + ε|² = |b|² − 2 b·m + |m|² + 2ε (Σb − Σm) + D ε², with b·m from the scores' pass,
/// in f64 from f32 sums (a distance far below the features' norm carries their rounding, about
/// 1e-7 of the norm squared).
fn tile_forward(
    rows: &[&[f32]],
    out: &mut [&mut [MaybeUninit<f32>]],
    op: &ReadOp,
    (items_t, items_sums): (&[f32], &[(f64, f64)]),
    gamma: f32,
) -> (PerPosition, f64, f64) {
    let (d, len, k) = (rows.len(), rows.first().map_or(0, |r| r.len()), op.k);
    let (mut sq, mut sums, mut dots) = (vec![0.0f32; len], vec![0.0f32; len], vec![0.0f32; k * len]);
    tile_dots(rows, rows, items_t, (&mut sq, &mut sums), &mut dots);
    let mut at = PerPosition {
        norms: sq.iter().map(|s| s.sqrt()).collect(),
        sums,
        scores: vec![0.0; len * k],
        weights: vec![0.0; len * k],
        nearest: vec![0; len],
        second: vec![0; len],
        near_distance: vec![0.0; len],
        second_distance: vec![0.0; len],
        triplet_terms: vec![0.0; len],
    };
    // γ·w_j, item-major, for G's pass; what each feature is multiplied by there.
    let mut read_coefficients = vec![0.0f32; k * len];
    let mut inverse = vec![1.0f32; len];
    let (mut triplet, mut compact) = (0.0f64, 0.0f64);
    let eps = f64::from(DISTANCE_EPS);
    for l in 0..len {
        let n = at.clamped_norm(l);
        let s = &mut at.scores[l * k..][..k];
        for (j, sj) in s.iter_mut().enumerate() {
            *sj = dots[j * len + l] / n;
        }
        let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let w = &mut at.weights[l * k..][..k];
        for (wj, &sj) in w.iter_mut().zip(s.iter()) {
            *wj = (sj - max).exp();
        }
        let total: f32 = w.iter().sum();
        for (j, wj) in w.iter_mut().enumerate() {
            *wj /= total;
            read_coefficients[j * len + l] = gamma * *wj;
        }
        // The first of equal scores ranks first.
        let (mut p, mut q) = (0usize, usize::MAX);
        for j in 1..k {
            if s[j] > s[p] {
                (p, q) = (j, p);
            } else if q == usize::MAX || s[j] > s[q] {
                q = j;
            }
        }
        (at.nearest[l], at.second[l]) = (p as u32, q as u32);
        if op.normalize_query {
            inverse[l] = 1.0 / n;
        }
        // The query b = x · inverse: |b|², Σb and b·m_j.
        let inv = f64::from(inverse[l]);
        let b2 = f64::from(sq[l]) * inv * inv;
        let b_sum = f64::from(at.sums[l]) * inv;
        let to_item = |j: usize| {
            let (m2, m_sum) = items_sums[j];
            let plain = at_least_zero(b2 - 2.0 * f64::from(dots[j * len + l]) * inv + m2);
            let with_eps = plain + 2.0 * eps * (b_sum - m_sum) + d as f64 * eps * eps;
            (plain, at_least_zero(with_eps).sqrt())
        };
        let ((near2, near), (_, far)) = (to_item(p), to_item(q));
        let term = (near - far) as f32 + op.margin;
        (at.near_distance[l], at.second_distance[l], at.triplet_terms[l]) = (near as f32, far as f32, term);
        triplet += at_least_zero(f64::from(term));
        compact += near2;
    }
    let zero = vec![0.0f32; len];
    tile_combine(rows, &[], (&inverse, &zero, &zero), &read_coefficients, items_t, out);
    (at, triplet, compact)
}

/// The forward over all tiles: G (NCHW), the triplet and compactness losses, and what the
/// backward passes keep.
fn forward(xs: &[f32], dims: (usize, usize, usize), op: &ReadOp, gamma: f32) -> (Vec<f32>, [f32; 2], Saved) {
    let (_, d, plane) = dims;
    assert!(
        op.k >= 2,
        "the memory's triplet loss needs at least 2 items, not {}",
        op.k
    );
    assert_eq!(
        op.items.len(),
        op.k * d,
        "the items are K x D, the features have D = {d}"
    );
    let (items_t, sums) = (transposed(&op.items, op.k, d), item_sums(&op.items, d));
    let (out, parts) = per_tile(dims, |out, tile| {
        tile_forward(&tile_rows(xs, (d, plane), tile), out, op, (&items_t, &sums), gamma)
    });
    let mut at = PerPosition::default();
    let (mut triplet, mut compact) = (0.0f64, 0.0f64);
    for (part, t, c) in parts {
        at.append(part);
        triplet += t;
        compact += c;
    }
    let losses = [
        (triplet / op.triplet_divisor) as f32,
        (compact / op.compact_divisor) as f32,
    ];
    (out, losses, Saved { dims, items_t, at })
}

/// The read's backward: the features' gradient (NCHW) and gamma's, from G's gradient g.
///
/// G = b + γ Σ_j w_j m_j with b = u = x / n (or x) and, unless detached, w = softmax(s), s_j =
/// u·m_j: dγ = Σ_j w_j (g·m_j); ds_j = γ w_j (g·m_j − Σ_k w_k g·m_k); and u passes du / n −
/// x (u·du) / n² (nothing through the norm where it was clamped).
fn read_backward(xs: &[f32], grad: &[f32], saved: &Saved, op: &ReadOp, gamma: f32) -> (Vec<f32>, f32) {
    let (_, d, plane) = saved.dims;
    let (k, items_t) = (op.k, &saved.items_t[..]);
    let (out, dgammas) = per_tile(saved.dims, |out, tile @ (i, p0, len)| {
        let (x, g) = (tile_rows(xs, (d, plane), tile), tile_rows(grad, (d, plane), tile));
        let (mut xg, mut gm) = (vec![0.0f32; len], vec![0.0f32; k * len]);
        let mut x_sum = vec![0.0f32; len];
        tile_dots(&x, &g, items_t, (&mut xg, &mut x_sum), &mut gm);
        let first = i * plane + p0;
        let (mut cg, mut bx) = (vec![0.0f32; len], vec![0.0f32; len]);
        // a·ds_j, the items' coefficients (none when the weights are detached).
        let mut via_scores = if op.detach_read_weights {
            Vec::new()
        } else {
            vec![0.0f32; k * len]
        };
        let mut dgamma = 0.0f64;
        for l in 0..len {
            let pos = first + l;
            let w = &saved.at.weights[pos * k..][..k];
            let s = &saved.at.scores[pos * k..][..k];
            let g_read: f32 = (0..k).map(|j| w[j] * gm[j * len + l]).sum();
            dgamma += f64::from(g_read);
            let n = saved.at.clamped_norm(pos);
            let mut ds_dot_s = 0.0f32;
            if !via_scores.is_empty() {
                for j in 0..k {
                    let ds = gamma * w[j] * (gm[j * len + l] - g_read);
                    via_scores[j * len + l] = ds / n;
                    ds_dot_s += ds * s[j];
                }
            }
            let u_dot_du = if op.normalize_query {
                xg[l] / n + ds_dot_s
            } else {
                ds_dot_s
            };
            cg[l] = if op.normalize_query { 1.0 / n } else { 1.0 };
            bx[l] = if saved.at.norms[pos] < NORM_EPS {
                0.0
            } else {
                -u_dot_du / (n * n)
            };
        }
        let zero = vec![0.0f32; len];
        tile_combine(&g, &x, (&cg, &bx, &zero), &via_scores, items_t, out);
        dgamma
    });
    (out, dgammas.iter().sum::<f64>() as f32)
}

/// The losses' backward: the features' gradient (NCHW) from the triplet's and the compactness
/// loss's gradients.
///
/// With b the query: the triplet term passes cp (b − m_p + ε) − cq (b − m_q + ε) where it is
/// above 0 (cp = dT / (divisor · d_p), cq likewise), the compactness loss cc (b − m_p). That
/// is α b + β − Σ_j A_j m_j per position (A nonzero at p and q), and with the query
/// normalised the projection (g − u (u·g)) / n, where u·g = α |u|² + β Σu − Σ_j A_j s_j comes
/// from the forward's sums: one pass.
fn losses_backward(xs: &[f32], grad: [f32; 2], saved: &Saved, op: &ReadOp) -> Vec<f32> {
    let (_, d, plane) = saved.dims;
    let (k, items_t) = (op.k, &saved.items_t[..]);
    let kt = (f64::from(grad[0]) / op.triplet_divisor) as f32;
    let kc = (2.0 * f64::from(grad[1]) / op.compact_divisor) as f32;
    let (out, _) = per_tile(saved.dims, |out, tile @ (i, p0, len)| {
        let x = tile_rows(xs, (d, plane), tile);
        let (mut ax, mut constant) = (vec![0.0f32; len], vec![0.0f32; len]);
        let mut item_coefficients = vec![0.0f32; k * len];
        for l in 0..len {
            let pos = i * plane + p0 + l;
            let at = &saved.at;
            let active = at.triplet_terms[pos] > 0.0;
            let (cp, cq) = if active {
                (kt / at.near_distance[pos], kt / at.second_distance[pos])
            } else {
                (0.0, 0.0)
            };
            let (p, q) = (at.nearest[pos] as usize, at.second[pos] as usize);
            let alpha = cp - cq + kc;
            let beta = (cp - cq) * DISTANCE_EPS;
            let (a_p, a_q) = (cp + kc, -cq);
            if !op.normalize_query {
                ax[l] = alpha;
                constant[l] = beta;
                item_coefficients[p * len + l] = -a_p;
                item_coefficients[q * len + l] = -a_q;
                continue;
            }
            let n = at.clamped_norm(pos);
            let s = &at.scores[pos * k..][..k];
            let u_dot_g = if at.norms[pos] < NORM_EPS {
                0.0
            } else {
                let u2 = (at.norms[pos] / n) * (at.norms[pos] / n);
                alpha * u2 + beta * at.sums[pos] / n - a_p * s[p] - a_q * s[q]
            };
            ax[l] = (alpha - u_dot_g) / (n * n);
            constant[l] = beta / n;
            item_coefficients[p * len + l] = -a_p / n;
            item_coefficients[q * len + l] = -a_q / n;
        }
        let zero = vec![0.0f32; len];
        tile_combine(&x, &[], (&ax, &zero, &constant), &item_coefficients, items_t, out);
    });
    out
}

fn bdp(shape: &[usize]) -> (usize, usize, usize) {
    (shape[0], shape[1], shape[2..].iter().product())
}

/// The untracked outputs: scores (N x K), nearest (N, as floats) and clamped norms (N).
fn side_outputs(saved: &Saved, k: usize) -> (FloatTensor<Flex>, FloatTensor<Flex>, FloatTensor<Flex>) {
    let n = saved.at.norms.len();
    (
        tensor(saved.at.scores.clone(), &[n, k]),
        tensor(saved.at.nearest.iter().map(|&j| j as f32).collect(), &[n]),
        tensor((0..n).map(|i| saved.at.clamped_norm(i)).collect(), &[n]),
    )
}

fn scalar(t: &FloatTensor<Flex>) -> f32 {
    values(t)[0]
}

impl FusedMemory for Flex {
    fn memory_read_train(
        features: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        op: ReadOp,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let shape = features.shape().dims::<4>();
        let (refined, losses, saved) = forward(&values(&features), bdp(&shape), &op, scalar(&gamma));
        let (scores, nearest, norms) = side_outputs(&saved, op.k);
        (
            tensor(refined, &shape),
            tensor(losses.to_vec(), &[2]),
            scores,
            nearest,
            norms,
        )
    }
}

#[derive(Debug)]
struct FusedReadBackward;

impl Backward<Flex, 2> for FusedReadBackward {
    /// The features (checkpointed), what the forward kept, the op and gamma's value.
    type State = (NodeId, Arc<Saved>, ReadOp, f32);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_features, node_gamma] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (features_state, saved, op, gamma) = ops.state;
        let features = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(features_state);
        let shape = features.shape().dims::<4>();
        let (dx, dgamma) = read_backward(&values(&features), &values(&grad), &saved, &op, gamma);
        if let Some(node) = node_features {
            grads.register::<Flex>(node.id, tensor(dx, &shape));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, tensor(vec![dgamma], &[1]));
        }
    }
}

#[derive(Debug)]
struct FusedLossesBackward;

impl Backward<Flex, 1> for FusedLossesBackward {
    /// The features (checkpointed), what the forward kept and the op.
    type State = (NodeId, Arc<Saved>, ReadOp);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_features] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (features_state, saved, op) = ops.state;
        let Some(node) = node_features else { return };
        let features = checkpointer.retrieve_node_output::<FloatTensor<Flex>>(features_state);
        let shape = features.shape().dims::<4>();
        let g = values(&grad);
        let dx = losses_backward(&values(&features), [g[0], g[1]], &saved, &op);
        grads.register::<Flex>(node.id, tensor(dx, &shape));
    }
}

impl<C: CheckpointStrategy> FusedMemory for Autodiff<Flex, C> {
    fn memory_read_train(
        features: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        op: ReadOp,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let read = FusedReadBackward
            .prepare::<C>([features.node(), gamma.node()])
            .compute_bound()
            .stateful();
        let losses = FusedLossesBackward
            .prepare::<C>([features.node()])
            .compute_bound()
            .stateful();
        let untracked = |t| FloatTensor::<Self>::new(t);
        let (mut read, mut losses) = (read, losses);
        let read_state = match &mut read {
            OpsKind::Tracked(p) => Some(p.checkpoint(&features)),
            OpsKind::UnTracked(_) => None,
        };
        let losses_state = match &mut losses {
            OpsKind::Tracked(p) => Some(p.checkpoint(&features)),
            OpsKind::UnTracked(_) => None,
        };
        let gamma_value = scalar(gamma.primitive());
        let x = features.into_primitive();
        let shape = x.shape().dims::<4>();
        let (refined, loss_values, saved) = forward(&values(&x), bdp(&shape), &op, gamma_value);
        let (scores, nearest, norms) = side_outputs(&saved, op.k);
        let saved = Arc::new(saved);
        let refined = tensor(refined, &shape);
        let loss_values = tensor(loss_values.to_vec(), &[2]);
        let refined = match (read, read_state) {
            (OpsKind::Tracked(p), Some(s)) => p.finish((s, saved.clone(), op.clone(), gamma_value), refined),
            (OpsKind::Tracked(_), None) => unreachable!("a tracked op is checkpointed above"),
            (OpsKind::UnTracked(p), _) => p.finish(refined),
        };
        let loss_values = match (losses, losses_state) {
            (OpsKind::Tracked(p), Some(s)) => p.finish((s, saved, op), loss_values),
            (OpsKind::Tracked(_), None) => unreachable!("a tracked op is checkpointed above"),
            (OpsKind::UnTracked(p), _) => p.finish(loss_values),
        };
        (
            refined,
            loss_values,
            untracked(scores),
            untracked(nearest),
            untracked(norms),
        )
    }
}

#[cfg(test)]
mod tests {
    use crate::compare::assert_close;
    use crate::dist::Group;
    use crate::memory::{Memory, MemoryOptions, MemoryTrainOutput, Reduction};
    use burn::tensor::{Device, Tensor, TensorData};

    fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f64> {
        t.into_data().convert::<f64>().try_to_vec::<f64>().expect("f64 values")
    }

    fn to_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        to_vec(t).into_iter().map(|v| v as f32).collect()
    }

    /// G, both losses, the written items and the gradients of Σ G·r + 0.7·triplet + 1.3·compact
    /// with respect to the features and gamma.
    struct Run {
        out: MemoryTrainOutput,
        features_grad: Vec<f64>,
        gamma_grad: Vec<f64>,
    }

    fn run(memory: &Memory, x: &[f32], dims: [usize; 4], fused: bool) -> Run {
        let device = memory.items.val().device();
        let f = Tensor::<4>::from_data(TensorData::new(x.to_vec(), dims), &device).require_grad();
        let out = if fused {
            memory.forward_train_fused(f.clone(), &Group::solo())
        } else {
            memory.forward_train_composed(f.clone(), &Group::solo())
        };
        let n: usize = dims.iter().product();
        let r: Vec<f32> = (0..n).map(|i| (0.13 * i as f32).cos()).collect();
        let r = Tensor::<4>::from_data(TensorData::new(r, dims), &device);
        let total = (out.features.clone() * r).sum()
            + out.triplet.clone().mul_scalar(0.7)
            + out.compact.clone().mul_scalar(1.3);
        let grads = total.backward();
        Run {
            features_grad: to_vec(f.grad(&grads).expect("feature gradient")),
            gamma_grad: to_vec(memory.gamma.val().grad(&grads).expect("gamma gradient")),
            out,
        }
    }

    /// The fused read and losses against Burn's operations, per tensor, for the official and
    /// the paper's options and the two mixed ones: tiles of positions cut part-way (65 and 72
    /// positions per image), channel counts that are no multiple of a vector, 5 and 24 items,
    /// features with norms from about 0.1 to 10.
    #[test]
    fn fused_read_and_losses_match_burns_operations() {
        let device = Device::flex().autodiff();
        let mixed = |normalize_query, detach_read_weights| MemoryOptions {
            normalize_query,
            detach_read_weights,
            triplet_reduction: Reduction::Sum,
            ..MemoryOptions::official()
        };
        let variants = [
            ("official", MemoryOptions::official()),
            ("paper", MemoryOptions::paper()),
            ("normalised, weights not detached", mixed(true, false)),
            ("raw, weights detached", mixed(false, true)),
        ];
        for (dims @ [b, d, h, w], k) in [([2, 37, 5, 13], 5), ([1, 64, 9, 8], 24)] {
            let x: Vec<f32> = (0..b * d * h * w)
                .map(|i| {
                    let position = (i / (h * w)) as f32;
                    let scale = 0.1 + 9.9 * ((position * 0.7).sin() * 0.5 + 0.5);
                    scale * ((0.37 * i as f32 + 0.5).sin() + 0.25 * (1.3 * i as f32).cos()) / (d as f32).sqrt()
                })
                .collect();
            for (name, options) in &variants {
                let memory = Memory::new(k, d, options.clone(), 11, &device);
                let (ours, theirs) = (run(&memory, &x, dims, true), run(&memory, &x, dims, false));
                let case = |t: &str| format!("{name}, {dims:?}, K {k}: {t}");
                let check = |t: &str, a: Vec<f32>, b: Vec<f64>, tol: f64| assert_close(&case(t), &a, &b, tol);
                check("G", to_f32(ours.out.features), to_vec(theirs.out.features), 1e-6);
                check("triplet", to_f32(ours.out.triplet), to_vec(theirs.out.triplet), 1e-5);
                check("compact", to_f32(ours.out.compact), to_vec(theirs.out.compact), 1e-5);
                check(
                    "new items",
                    to_f32(ours.out.new_items),
                    to_vec(theirs.out.new_items),
                    1e-5,
                );
                let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
                check("feature gradient", f32s(ours.features_grad), theirs.features_grad, 1e-5);
                // One sum of B·D·h·w products that largely cancel, in other orders on each side.
                check("gamma gradient", f32s(ours.gamma_grad), theirs.gamma_grad, 1e-4);
                let assigned =
                    |t: Tensor<1, burn::tensor::Int>| t.into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
                assert_eq!(
                    assigned(ours.out.assignment),
                    assigned(theirs.out.assignment),
                    "{}",
                    case("nearest")
                );
            }
        }
    }

    /// Features within about 1% of an item (up to a scale): the regime where the distances,
    /// taken from per-position sums, lose the most to cancellation. Against Burn's operations,
    /// which subtract element by element. The compactness loss is about 1e-6 here, and the sums'
    /// f32 rounding (about 1e-7 of |u|² = 1) leaves it within 1e-3 (2e-10 absolute); the
    /// triplet loss and the gradient keep 1e-5 and 1e-4.
    #[test]
    fn fused_losses_hold_near_the_items() {
        let device = Device::flex().autodiff();
        let dims @ [b, d, h, w] = [2, 48, 4, 5];
        let memory = Memory::new(6, d, MemoryOptions::official(), 3, &device);
        let items = to_f32(memory.items.val());
        let plane = h * w;
        let x: Vec<f32> = (0..b * d * plane)
            .map(|i| {
                let (c, p) = ((i / plane) % d, i % plane + (i / (d * plane)) * plane);
                let scale = 0.5 + (p % 7) as f32;
                scale * (items[(p % 6) * d + c] + 0.01 * (1.7 * i as f32).sin() / (d as f32).sqrt())
            })
            .collect();
        let (ours, theirs) = (run(&memory, &x, dims, true), run(&memory, &x, dims, false));
        let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
        assert_close(
            "near: triplet",
            &to_f32(ours.out.triplet),
            &to_vec(theirs.out.triplet),
            1e-5,
        );
        assert_close(
            "near: compact",
            &to_f32(ours.out.compact),
            &to_vec(theirs.out.compact),
            1e-3,
        );
        assert_close(
            "near: feature gradient",
            &f32s(ours.features_grad),
            &theirs.features_grad,
            1e-4,
        );
    }

    /// A NaN feature makes both losses NaN (training stops on a non-finite loss), as with
    /// Burn's operations.
    #[test]
    fn a_nan_feature_makes_the_losses_nan() {
        let device = Device::flex().autodiff();
        let dims @ [b, d, h, w] = [1, 8, 2, 3];
        let mut x: Vec<f32> = (0..b * d * h * w).map(|i| (0.9 * i as f32).sin()).collect();
        x[7] = f32::NAN;
        let memory = Memory::new(4, d, MemoryOptions::official(), 5, &device);
        for fused in [true, false] {
            let out = run(&memory, &x, dims, fused).out;
            assert!(to_vec(out.triplet)[0].is_nan(), "fused {fused}: triplet");
            assert!(to_vec(out.compact)[0].is_nan(), "fused {fused}: compact");
        }
    }

    /// A position whose features are all zero: its query's norm is clamped, its output is the
    /// read alone (G = γ·read with a normalised query), and every gradient stays finite (the
    /// norm passes none there, as in PyTorch's F.normalize).
    #[test]
    fn a_zero_feature_vector_gives_finite_gradients() {
        let device = Device::flex().autodiff();
        let dims @ [b, d, h, w] = [1, 8, 2, 3];
        let mut x: Vec<f32> = (0..b * d * h * w).map(|i| (0.9 * i as f32).sin()).collect();
        for c in 0..d {
            x[c * h * w + 4] = 0.0;
        }
        let memory = Memory::new(4, d, MemoryOptions::official(), 5, &device);
        let ours = run(&memory, &x, dims, true);
        assert!(
            ours.features_grad.iter().all(|g| g.is_finite()),
            "{:?}",
            ours.features_grad
        );
        assert!(ours.gamma_grad[0].is_finite());
        let g = to_vec(ours.out.features);
        let read = to_vec(memory.read(Tensor::<4>::from_data(TensorData::new(x, dims), &device)));
        for c in 0..d {
            let at = c * h * w + 4;
            assert!(
                (g[at] - read[at]).abs() < 1e-6,
                "channel {c}: {} vs {}",
                g[at],
                read[at]
            );
        }
    }
}
