//! One optimisation step of the recipe: main CE + aux CE + triplet + compactness, backward, the
//! backbone at the base rate and the heads (decoder, aux head, memory gamma) at `head_lr_mult`
//! times it (SGD with momentum and weight decay), then the memory write with the items this step
//! read. A non-finite loss stops the run before any weight moves, and so does a non-finite
//! gradient, except under f16's dynamic loss scale ([`crate::loss_scale`]), which skips the step.

use crate::config::Config;
use crate::loss_scale::LossScale;
use anyhow::{Result, bail};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use memseg_data::loader::Batch;
use memseg_models::Segmentor;
use memseg_nn::dist::{self, Group};
use memseg_nn::{masked_cross_entropy, masked_cross_entropy_sums};
use serde::{Deserialize, Serialize};

/// The loss of one step and its terms, each the global batch's (summed over the data-parallel
/// ranks' shares).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossParts {
    /// main + aux_weight * aux + triplet_weight * triplet + compact_weight * compact.
    pub total: f64,
    /// Cross entropy of the decoder's logits.
    pub main: f64,
    /// Cross entropy of the aux head's logits (0 without one).
    pub aux: f64,
    /// The memory's triplet loss (0 without memory).
    pub triplet: f64,
    /// The memory's compactness loss (0 without memory).
    pub compact: f64,
}

impl LossParts {
    /// The names of [`LossParts::to_array`]'s values, in order.
    pub const NAMES: [&'static str; 5] = ["total", "main", "aux", "triplet", "compact"];

    /// [total, main, aux, triplet, compact].
    pub fn to_array(self) -> [f64; 5] {
        [self.total, self.main, self.aux, self.triplet, self.compact]
    }

    fn from_array([total, main, aux, triplet, compact]: [f64; 5]) -> Self {
        Self {
            total,
            main,
            aux,
            triplet,
            compact,
        }
    }

    pub fn all_finite(self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// Loss components of one iteration.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepLog {
    pub epoch: usize,
    pub iteration: usize,
    pub lr: f64,
    pub loss: f64,
    pub main: f64,
    pub aux: f64,
    pub triplet: f64,
    pub compact: f64,
    pub data_wait_s: f64,
    pub step_s: f64,
    /// f16 training: the loss scale this step ran at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scale: Option<f64>,
    /// f16 training: the step's gradients overflowed, so it moved no weight.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
}

/// The optimiser of a run: SGD, and the loss scale of f16 training ([`LossScale::NONE`]
/// otherwise).
pub struct Optimizer {
    pub sgd: ModuleOptimizer,
    pub loss_scale: LossScale,
}

/// SGD as the official recipe: momentum 0.9 with dampening 0 (Burn's default is 0.1), weight
/// decay added to the gradient; with `train.precision`'s loss scale.
pub fn optimizer(cfg: &Config) -> Optimizer {
    Optimizer {
        sgd: sgd(cfg),
        loss_scale: LossScale::for_precision(cfg.train.precision),
    }
}

fn sgd(cfg: &Config) -> ModuleOptimizer {
    SgdConfig::new()
        .with_momentum(Some(MomentumConfig {
            momentum: cfg.train.momentum,
            dampening: 0.0,
            nesterov: false,
        }))
        .with_weight_decay(
            (cfg.train.weight_decay > 0.0).then(|| WeightDecayConfig::new(cfg.train.weight_decay as f32)),
        )
        .init()
}

/// Batch tensors on `device`.
pub fn batch_tensors(batch: &Batch, device: &Device) -> (Tensor<4>, Tensor<3, Int>) {
    let (b, h, w) = (batch.batch, batch.height, batch.width);
    let x = Tensor::<4>::from_data(TensorData::new(batch.images.clone(), [b, 3, h, w]), device);
    let labels: Vec<i64> = batch.labels.iter().map(|&v| v as i64).collect();
    let y = Tensor::<3, Int>::from_data(TensorData::new(labels, [b, h, w]), device);
    (x, y)
}

fn scalar(t: &Tensor<1>) -> f64 {
    t.clone()
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("scalar")[0]
}

/// The training loss of one batch (main CE + aux_weight * aux CE + triplet_weight * triplet +
/// compact_weight * compactness), its components and the items the memory wrote.
pub fn compute_loss(
    model: &Segmentor,
    cfg: &Config,
    batch: &Batch,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
    group: &Group,
) -> (Tensor<1>, LossParts, Option<Tensor<2>>) {
    let (x, y) = batch_tensors(batch, device);
    let out = memseg_nn::autocast(cfg.train.precision, || model.forward_train(x, group));
    // Data-parallel ranks normalise by the global count of (weighted) labelled pixels, so that
    // the sum of their losses, and of their gradients, is the loss of the global batch. Main
    // and aux CE share labels and weights, hence one global count.
    let global_weight = std::cell::OnceCell::new();
    let cross_entropy = |logits: Tensor<4>, y: Tensor<3, Int>| {
        if group.world() == 1 {
            return masked_cross_entropy(logits, y, class_weights);
        }
        let (weighted_nll, weight) = masked_cross_entropy_sums(logits, y, class_weights);
        let total =
            *global_weight.get_or_init(|| dist::sum_scalar(group, scalar(&weight)).max(f32::MIN_POSITIVE as f64));
        weighted_nll.div_scalar(total)
    };
    let main = cross_entropy(out.logits, y.clone());
    let mut loss = main.clone();
    let mut parts = LossParts {
        main: scalar(&main),
        ..LossParts::default()
    };
    if let Some(a) = out.aux_logits {
        let aux = cross_entropy(a, y);
        parts.aux = scalar(&aux);
        loss = loss + aux.mul_scalar(cfg.train.aux_weight);
    }
    if let Some(t) = out.triplet {
        parts.triplet = scalar(&t);
        loss = loss + t.mul_scalar(cfg.train.triplet_weight);
    }
    if let Some(c) = out.compact {
        parts.compact = scalar(&c);
        if cfg.train.compact_weight != 0.0 {
            loss = loss + c.mul_scalar(cfg.train.compact_weight);
        }
    }
    parts.total = scalar(&loss);
    // Each rank holds its share of every global loss: their sum is the global value.
    let mut global = parts.to_array();
    group.all_reduce_sum(&mut global);
    (loss, LossParts::from_array(global), out.new_items)
}

/// The gradients of one step, split into the parameter groups, with the loss components and
/// the items the memory wrote.
pub struct StepGradients {
    /// Encoder parameters (base learning rate).
    pub backbone: GradientsParams,
    /// Decoder, aux head and (when trained) gamma (`head_lr_mult` x the rate).
    pub heads: GradientsParams,
    pub parts: LossParts,
    pub new_items: Option<Tensor<2>>,
}

/// What the backward pass of a step gave. One per step, moved once: boxing the gradients
/// would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum Backward {
    Gradients(StepGradients),
    /// A gradient is non-finite at a finite loss (`parameter` is the first such one).
    Overflow {
        parts: LossParts,
        parameter: String,
    },
}

/// Forward, loss and backward of one batch, the gradients summed over `group`'s ranks; fails on
/// a non-finite loss or gradient before any weight moves.
pub fn gradients(
    model: &Segmentor,
    cfg: &Config,
    batch: &Batch,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
    group: &Group,
) -> Result<StepGradients> {
    match scaled_gradients(model, cfg, batch, class_weights, device, group, 1.0)? {
        Backward::Gradients(g) => Ok(g),
        Backward::Overflow { parts, parameter } => Err(non_finite_gradient(&parameter, &parts, batch)),
    }
}

fn non_finite_gradient(parameter: &str, parts: &LossParts, batch: &Batch) -> anyhow::Error {
    anyhow::anyhow!(
        "non-finite gradient of {parameter} at a finite loss {:.6} on samples {:?}; stopping before the weights move, the last checkpoint is kept",
        parts.total,
        batch.indices
    )
}

/// [`gradients`] of the loss times `loss_scale`, divided by it again after the ranks' sum; a
/// non-finite gradient is reported, not an error (f16's loss scaling skips such a step).
#[allow(clippy::too_many_arguments)]
pub fn scaled_gradients(
    model: &Segmentor,
    cfg: &Config,
    batch: &Batch,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
    group: &Group,
    loss_scale: f64,
) -> Result<Backward> {
    let (loss, parts, new_items) = compute_loss(model, cfg, batch, class_weights, device, group);
    if !parts.all_finite() {
        bail!(
            "non-finite loss (total {}, main {}, aux {}, triplet {}, compact {}) on samples {:?}; stopping, the last checkpoint is kept",
            parts.total,
            parts.main,
            parts.aux,
            parts.triplet,
            parts.compact,
            batch.indices
        );
    }
    let loss = if loss_scale == 1.0 {
        loss
    } else {
        loss.mul_scalar(loss_scale)
    };
    let mut grads = loss.backward();
    let backbone = GradientsParams::from_module(&mut grads, &model.encoder);
    let mut heads = GradientsParams::from_grads(grads, model);
    if let Some(m) = &model.memory
        && !cfg.model.train_gamma
    {
        heads.remove::<1>(m.gamma.id);
    }
    let (mut backbone, mut heads) = (backbone, heads);
    crate::parallel::all_reduce_gradients(model, &mut [&mut backbone, &mut heads], group);
    if loss_scale != 1.0 {
        divide_gradients(model, &mut [&mut backbone, &mut heads], loss_scale);
    }
    if let Some(parameter) = first_non_finite_gradient(model, &[&backbone, &heads]) {
        return Ok(Backward::Overflow { parts, parameter });
    }
    Ok(Backward::Gradients(StepGradients {
        backbone,
        heads,
        parts,
        new_items,
    }))
}

/// Every gradient of `model`'s parameters in `groups` divided by `by`.
fn divide_gradients(model: &Segmentor, groups: &mut [&mut GradientsParams], by: f64) {
    struct Divide<'a, 'b> {
        groups: &'a mut [&'b mut GradientsParams],
        by: f64,
    }
    impl ModuleVisitor for Divide<'_, '_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            for g in self.groups.iter_mut() {
                if let Some(t) = g.remove::<D>(param.id) {
                    g.register(param.id, t.div_scalar(self.by));
                }
            }
        }
    }
    model.visit(&mut Divide { groups, by });
}

/// The SGD update of both groups at the backbone rate `lr`, then the memory write.
pub fn apply_gradients(
    model: Segmentor,
    optim: &mut Optimizer,
    cfg: &Config,
    grads: StepGradients,
    lr: f64,
) -> Segmentor {
    let mut model = optim.sgd.step(lr, model, grads.backbone);
    model = optim.sgd.step(lr * cfg.train.head_lr_mult, model, grads.heads);
    if let (Some(m), Some(items)) = (model.memory.as_mut(), grads.new_items) {
        m.set_items(items);
    }
    model
}

/// One optimisation step, data-parallel over `group` (`Group::solo()` for one process). Returns
/// the new model and the loss components. With f16's dynamic loss scale, a step whose
/// gradients overflow leaves the weights, momentum and memory items as they were and halves
/// the scale; otherwise a non-finite gradient stops the run.
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    model: Segmentor,
    optim: &mut Optimizer,
    cfg: &Config,
    batch: &Batch,
    lr: f64,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
    group: &Group,
) -> Result<(Segmentor, LossParts)> {
    let scale = optim.loss_scale.scale;
    match scaled_gradients(&model, cfg, batch, class_weights, device, group, scale)? {
        Backward::Gradients(grads) => {
            optim.loss_scale.after_step(true)?;
            let parts = grads.parts;
            Ok((apply_gradients(model, optim, cfg, grads, lr), parts))
        }
        Backward::Overflow { parts, parameter } => {
            if !optim.loss_scale.dynamic {
                return Err(non_finite_gradient(&parameter, &parts, batch));
            }
            optim.loss_scale.after_step(false)?;
            // The trainer logs the skip in the run's log; here it is a debug line.
            tracing::debug!(
                "f16 gradient of {parameter} overflowed at loss scale {scale}: step skipped, the scale is now {}",
                optim.loss_scale.scale
            );
            Ok((model, parts))
        }
    }
}

/// The first parameter (by module path) whose gradient holds a NaN or an infinity. One
/// reduction per tensor and a single read-back: |g| summed is non-finite iff some entry is.
pub fn first_non_finite_gradient(model: &Segmentor, grads: &[&GradientsParams]) -> Option<String> {
    struct Sums<'a> {
        grads: &'a [&'a GradientsParams],
        path: Vec<String>,
        names: Vec<String>,
        sums: Vec<Tensor<1>>,
    }
    impl ModuleVisitor for Sums<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.iter().find_map(|g| g.get::<D>(param.id)) {
                self.names.push(self.path.join("."));
                self.sums.push(g.abs().sum());
            }
        }
    }
    let mut v = Sums {
        grads,
        path: Vec::new(),
        names: Vec::new(),
        sums: Vec::new(),
    };
    model.visit(&mut v);
    if v.sums.is_empty() {
        return None;
    }
    let all: Vec<f32> = Tensor::cat(v.sums, 0)
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 sums");
    all.iter().position(|s| !s.is_finite()).map(|i| v.names[i].clone())
}
