//! The memory module of Jin, Han and Ko (section III-B): read (Eq. 1-4), write (Eq. 5-9), the
//! triplet loss (Eq. 11) and the optional compactness loss.
//!
//! The paper's equations and the official PyTorch code differ in several places; each difference
//! is one field of [`MemoryOptions`]. [`MemoryOptions::official`] reproduces the code that produced
//! the paper's numbers (the default), [`MemoryOptions::paper`] the equations as written.
//! `docs/fidelity.md` lists them point by point.

pub mod fused;

use crate::dist;
use crate::flex::kernels_run_on;
use burn::module::{Module, Param};
use burn::tensor::activation::softmax;
use burn::tensor::{DType, Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Over which positions the write's update weights (Eq. 6) are normalised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SoftmaxScope {
    /// One softmax over every position of the whole batch (official code).
    Batch,
    /// One softmax per image, over its H x W positions (Eq. 6 as written).
    Image,
}

/// Which positions the renormalising maximum of Eq. 8 is taken over.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MaxScope {
    /// Over every position of the batch (official code).
    All,
    /// Over the positions assigned to the item, the set A_j (Eq. 8 as written).
    Assigned,
}

/// How per-position losses are reduced.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reduction {
    /// Mean over all positions of the batch (official code, `TripletMarginLoss` default).
    Mean,
    /// Sum over the positions of each image, then mean over the images (Eq. 11 per image).
    Sum,
}

/// Every point where the paper and the official code differ, as one switch each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryOptions {
    /// L2-normalise the encoder features before read, write and losses; the output is then
    /// G = normalize(F) + gamma * F~ (official) instead of G = F + gamma * F~ (paper).
    pub normalize_query: bool,
    /// Detach the read weights w (Eq. 1) so that the read passes gradient only to gamma (official).
    pub detach_read_weights: bool,
    /// Scope of the write's softmax over positions (Eq. 6).
    pub write_softmax: SoftmaxScope,
    /// Scope of the renormalising maximum (Eq. 8).
    pub write_max: MaxScope,
    /// Reduction of the triplet loss (Eq. 11).
    pub triplet_reduction: Reduction,
    /// Triplet margin alpha (1.0 in the paper and the code).
    pub margin: f64,
    /// Initial value of gamma (0.1 in the paper and the code).
    pub gamma_init: f64,
}

impl Default for MemoryOptions {
    fn default() -> Self {
        Self::official()
    }
}

impl MemoryOptions {
    /// The official code's behaviour (`model/memory.py` of youngsjjn/MemSeg).
    pub fn official() -> Self {
        Self {
            normalize_query: true,
            detach_read_weights: true,
            write_softmax: SoftmaxScope::Batch,
            write_max: MaxScope::All,
            triplet_reduction: Reduction::Mean,
            margin: 1.0,
            gamma_init: 0.1,
        }
    }

    /// The paper's equations, literally.
    pub fn paper() -> Self {
        Self {
            normalize_query: false,
            detach_read_weights: false,
            write_softmax: SoftmaxScope::Image,
            write_max: MaxScope::Assigned,
            triplet_reduction: Reduction::Sum,
            margin: 1.0,
            gamma_init: 0.1,
        }
    }

    /// A preset by name: `"official"` or `"paper"`.
    pub fn from_variant(name: &str) -> Option<Self> {
        match name {
            "official" => Some(Self::official()),
            "paper" => Some(Self::paper()),
            _ => None,
        }
    }
}

/// The memory module: K unit-norm items of dimension D (state, not parameters) and gamma.
#[derive(Module, Debug)]
pub struct Memory {
    /// The scale of the memory term, trainable (whether it is trained is the optimiser's choice).
    pub gamma: Param<Tensor<1>>,
    /// K x D items. Saved and loaded with the model, never touched by the optimiser.
    pub items: Param<Tensor<2>>,
    #[module(skip)]
    pub options: MemoryOptions,
}

/// What a training forward of the memory returns besides the refined features.
#[derive(Debug, Clone)]
pub struct MemoryTrainOutput {
    /// Refined features G, shaped like the input.
    pub features: Tensor<4>,
    /// Separateness (triplet) loss, Eq. 11.
    pub triplet: Tensor<1>,
    /// Compactness loss: mean squared distance between query and its top-1 item.
    pub compact: Tensor<1>,
    /// The written items (K x D, detached), computed from the items this forward read.
    pub new_items: Tensor<2>,
    /// Top-1 item of every position (N = B*h*w, in b, h, w order).
    pub assignment: Tensor<1, Int>,
}

/// Row-wise L2 normalisation with PyTorch's `F.normalize` epsilon.
pub fn l2_normalize<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let norm = x.clone().powi_scalar(2).sum_dim(dim).sqrt().clamp_min(1e-12);
    x / norm
}

/// Items as the official code initialises them: rows uniform on [0, 1), L2-normalised.
pub fn init_items(k: usize, d: usize, seed: u64, device: &Device) -> Tensor<2> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f32> = (0..k * d).map(|_| rng.random::<f32>()).collect();
    let t = Tensor::<2>::from_data(TensorData::new(values, [k, d]), device);
    l2_normalize(t, 1)
}

impl Memory {
    /// A memory of `k` items of dimension `d`, items seeded, gamma at `options.gamma_init`.
    pub fn new(k: usize, d: usize, options: MemoryOptions, seed: u64, device: &Device) -> Self {
        let gamma = Tensor::<1>::from_data(TensorData::new(vec![options.gamma_init as f32], [1]), device);
        let items = init_items(k, d, seed, device);
        Self {
            gamma: Param::from_tensor(gamma),
            items: Param::from_tensor(items).set_require_grad(false),
            options,
        }
    }

    pub fn num_items(&self) -> usize {
        self.items.val().dims()[0]
    }

    pub fn dim(&self) -> usize {
        self.items.val().dims()[1]
    }

    /// Replaces the items (after a write, or from a warm-start file).
    pub fn set_items(&mut self, items: Tensor<2>) {
        let id = self.items.id;
        self.items = Param::initialized(id, items.detach()).set_require_grad(false);
    }

    /// Flattens B x D x h x w features into N x D rows (b, h, w order).
    fn rows(features: Tensor<4>) -> Tensor<2> {
        let [b, d, h, w] = features.dims();
        features.permute([0, 2, 3, 1]).reshape([b * h * w, d])
    }

    fn unrows(rows: Tensor<2>, [b, d, h, w]: [usize; 4]) -> Tensor<4> {
        rows.reshape([b, h, w, d]).permute([0, 3, 1, 2])
    }

    /// Query rows, the items, the similarity scores and the read output G (rows).
    fn read_rows(&self, features: Tensor<4>) -> (Tensor<2>, Tensor<2>, Tensor<2>, Tensor<2>) {
        let query = Self::rows(features);
        let items = self.items.val().detach();
        // Cosine similarity (Eq. 2): the items are unit-norm, so only the query needs normalising.
        let unit = l2_normalize(query.clone(), 1);
        let base = if self.options.normalize_query {
            unit.clone()
        } else {
            query
        };
        let scores = unit.matmul(items.clone().transpose());
        let mut weights = softmax(scores.clone(), 1);
        if self.options.detach_read_weights {
            weights = weights.detach();
        }
        let read = weights.matmul(items.clone());
        let gamma = self.gamma.val().reshape([1, 1]);
        let refined = base.clone() + read * gamma;
        (base, items, scores, refined)
    }

    /// Eval-mode read: G from F (Eq. 1-4). The items are not changed.
    ///
    /// Computed channel-first (B x D x N with N = h*w, then M F and M^T W as batched products),
    /// which needs no transposed copies of the feature map; the training path works on N x D rows
    /// because the write and the losses index positions. Both give the same G to float rounding.
    pub fn read(&self, features: Tensor<4>) -> Tensor<4> {
        let [b, d, h, w] = features.dims();
        let f = features.reshape([b, d, h * w]);
        let norm = f.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12);
        let unit = f.clone() / norm;
        let base = if self.options.normalize_query { unit.clone() } else { f };
        let items = self.items.val().detach();
        let scores = items.clone().unsqueeze::<3>().matmul(unit); // 1 x K x D @ B x D x N
        let weights = softmax(scores, 1);
        let read = items.transpose().unsqueeze::<3>().matmul(weights); // 1 x D x K @ B x K x N
        let refined = base + read * self.gamma.val().reshape([1, 1, 1]);
        refined.reshape([b, d, h, w])
    }

    /// Index of the item each position addresses most (for analysis pictures), B x h x w.
    pub fn addressing(&self, features: Tensor<4>) -> Tensor<3, Int> {
        let [b, _, h, w] = features.dims();
        let (_, _, scores, _) = self.read_rows(features);
        scores.argmax(1).reshape([b, h, w])
    }

    /// Training forward: read (Eq. 1-4), the losses against the items read (Eq. 11 and the
    /// compactness loss), then the write (Eq. 5-9), whose items the optimiser step installs.
    /// With several ranks in `group`, the losses are each rank's share of the global batch's,
    /// and with `sync_memory` the write is one from the global batch.
    ///
    /// While training on Flex in f32 the read and the losses are fused operations
    /// ([`fused`]); elsewhere (and as their reference) they are Burn's operations,
    /// [`Memory::forward_train_composed`].
    pub fn forward_train(&self, features: Tensor<4>, group: &dist::Group) -> MemoryTrainOutput {
        if kernels_run_on(&features.device()) && features.dtype() == DType::F32 {
            return self.forward_train_fused(features, group);
        }
        self.forward_train_composed(features, group)
    }

    /// [`Memory::forward_train`] from Burn's operations, on N x D query rows.
    pub fn forward_train_composed(&self, features: Tensor<4>, group: &dist::Group) -> MemoryTrainOutput {
        let dims = features.dims();
        let (query, items, scores, refined) = self.read_rows(features);
        let n = query.dims()[0];
        // The most and second most similar item of every position: Eq. 11's p_i and q_i, and
        // p_i = j defines the sets A_j of Eq. 5. Softmax (Eq. 1) is monotone, so the scores
        // rank the items as the addressing weights do.
        let (_, top) = scores.clone().detach().topk_with_indices(2, 1);
        let nearest = top.clone().narrow(1, 0, 1).reshape([n]);
        let second = top.narrow(1, 1, 1).reshape([n]);
        let (triplet, compact) = self.losses(&query, &items, nearest.clone(), second, dims, group);
        let v_tilde = self.write_weights(scores.detach(), nearest.clone(), dims, group);
        let new_items = Self::written(items, v_tilde.transpose().matmul(query.detach()), group);
        MemoryTrainOutput {
            features: Self::unrows(refined, dims),
            triplet,
            compact,
            new_items,
            assignment: nearest,
        }
    }

    /// [`Memory::forward_train`] with the fused read and losses: the features stay B x D x h x w
    /// (no N x D copy), and the write's sum over positions is one batched product with them.
    fn forward_train_fused(&self, features: Tensor<4>, group: &dist::Group) -> MemoryTrainOutput {
        let dims @ [b, d, h, w] = features.dims();
        let (n, k) = (b * h * w, self.num_items());
        let (triplet_divisor, compact_divisor) = self.loss_divisors(n, d, [b, h, w], group);
        let items = self.items.val().detach();
        let op = fused::ReadOp {
            items: items
                .clone()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("f32 items")
                .into(),
            k,
            normalize_query: self.options.normalize_query,
            detach_read_weights: self.options.detach_read_weights,
            margin: self.options.margin as f32,
            triplet_divisor,
            compact_divisor,
        };
        let read = fused::read_train(features.clone(), self.gamma.val(), op);
        let v_tilde = self.write_weights(read.scores, read.nearest.clone(), dims, group);
        // Σ_i v~_ij base_i with base_i = f_i / |f_i| (or f_i): per image, F (D x hw) times
        // v~ / |f| (hw x K).
        let v = if self.options.normalize_query {
            v_tilde / read.norms.reshape([n, 1])
        } else {
            v_tilde
        };
        let weighted_sum = features
            .detach()
            .reshape([b, d, h * w])
            .matmul(v.reshape([b, h * w, k]))
            .sum_dim(0)
            .reshape([d, k])
            .transpose();
        MemoryTrainOutput {
            features: read.refined,
            triplet: read.losses.clone().narrow(0, 0, 1),
            compact: read.losses.narrow(0, 1, 1),
            new_items: Self::written(items, weighted_sum, group),
            assignment: read.nearest,
        }
    }

    /// What the triplet loss's and the compactness loss's sums are divided by: positions (or
    /// images, for `Reduction::Sum`) and positions x D, over the global batch on several ranks.
    fn loss_divisors(&self, n: usize, d: usize, [_, h, w]: [usize; 3], group: &dist::Group) -> (f64, f64) {
        let positions = if group.world() == 1 {
            n as f64
        } else {
            dist::sum_scalar(group, n as f64)
        };
        // Every rank's maps are h x w, so the image count is positions / (h w).
        let triplet = match self.options.triplet_reduction {
            Reduction::Mean => positions,
            Reduction::Sum => positions / (h * w) as f64,
        };
        (triplet, positions * d as f64)
    }

    /// The triplet loss (Eq. 11) and the compactness loss (mean squared distance to the nearest
    /// item), reduced as `triplet_reduction` says; on data-parallel ranks, each rank's share
    /// of the global batch's value.
    fn losses(
        &self,
        query: &Tensor<2>,
        items: &Tensor<2>,
        nearest: Tensor<1, Int>,
        second: Tensor<1, Int>,
        [b, _, h, w]: [usize; 4],
        group: &dist::Group,
    ) -> (Tensor<1>, Tensor<1>) {
        let [n, d] = query.dims();
        let nearest_items = items.clone().select(0, nearest);
        let second_items = items.clone().select(0, second);
        // As torch.nn.TripletMarginLoss: p = 2, eps = 1e-6 inside the distance.
        let distance = |a: Tensor<2>, p: Tensor<2>| (a - p).add_scalar(1e-6).powi_scalar(2).sum_dim(1).sqrt();
        let per_position = (distance(query.clone(), nearest_items.clone()) - distance(query.clone(), second_items))
            .add_scalar(self.options.margin)
            .clamp_min(0.0)
            .reshape([n]);
        let squared = (query.clone() - nearest_items).powi_scalar(2);
        if group.world() == 1 {
            let triplet = match self.options.triplet_reduction {
                Reduction::Mean => per_position.mean(),
                Reduction::Sum => per_position.sum().div_scalar(b as f64),
            };
            return (triplet, squared.mean());
        }
        // Each rank's share of the global batch's mean, so that the ranks' gradients sum to the
        // gradient of the global loss.
        let (triplet_divisor, compact_divisor) = self.loss_divisors(n, d, [b, h, w], group);
        (
            per_position.sum().div_scalar(triplet_divisor),
            squared.sum().div_scalar(compact_divisor),
        )
    }

    /// The write's weights (Eq. 5-8) on detached values: v~ (N x K) from the scores and each
    /// row's nearest item, zero outside the sets A_j.
    fn write_weights(
        &self,
        scores: Tensor<2>,
        nearest: Tensor<1, Int>,
        [b, _, h, w]: [usize; 4],
        group: &dist::Group,
    ) -> Tensor<2> {
        let [n, k] = scores.dims();
        let device = scores.device();
        // With several ranks and `sync_memory`, every step that spans the batch spans the
        // global batch: the softmax's maxima and denominators, the maxima of Eq. 8, the sum.
        let global = group.writes_memory_globally();
        // Eq. 6-7: update weights v_ji, a softmax over positions (s' = s: both are cosines).
        let v = match self.options.write_softmax {
            SoftmaxScope::Batch if global => {
                let shifted = (scores.clone() - dist::max_detached(group, scores.max_dim(0))).exp();
                let denominator = dist::sum_detached(group, shifted.clone().sum_dim(0));
                shifted / denominator
            }
            SoftmaxScope::Batch => softmax(scores, 0),
            SoftmaxScope::Image => softmax(scores.reshape([b, h * w, k]), 1).reshape([n, k]),
        };
        // Eq. 5: membership of A_j, N x K (1 where item j is the position's nearest).
        let item_ids = Tensor::<1, Int>::arange(0..k as i64, &device).reshape([1, k]);
        let in_set = nearest.reshape([n, 1]).equal(item_ids).float();
        // Eq. 8: v~_ji = v_ji / max_{n in A_j} v_jn (the official code: the max over all n).
        let mut max_v = match self.options.write_max {
            MaxScope::All => v.clone().max_dim(0),
            MaxScope::Assigned => (v.clone() * in_set.clone()).max_dim(0),
        };
        if global {
            max_v = dist::max_detached(group, max_v);
        }
        v / max_v.clamp_min(f32::MIN_POSITIVE) * in_set
    }

    /// Eq. 9, m~_j = h(m_j + sum_{i in A_j} v~_ji f_i), from the items read and that sum (K x D),
    /// summed over the ranks when the write is global.
    fn written(items: Tensor<2>, mut weighted_sum: Tensor<2>, group: &dist::Group) -> Tensor<2> {
        if group.writes_memory_globally() {
            weighted_sum = dist::sum_detached(group, weighted_sum);
        }
        l2_normalize(items + weighted_sum, 1).detach()
    }
}

/// Mean cosine similarity over all pairs of distinct items (the paper reports 0.50 without the
/// triplet loss and 0.19 with it), and the full K x K matrix, row-major.
pub fn item_similarity(items: &Tensor<2>) -> (f64, Vec<f32>) {
    let k = items.dims()[0];
    let unit = l2_normalize(items.clone(), 1);
    let sim = unit.clone().matmul(unit.transpose());
    let values: Vec<f32> = sim
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 similarity matrix");
    let mut total = 0.0f64;
    let mut pairs = 0usize;
    for i in 0..k {
        for j in 0..k {
            if i != j {
                total += values[i * k + j] as f64;
                pairs += 1;
            }
        }
    }
    (if pairs > 0 { total / pairs as f64 } else { 0.0 }, values)
}
