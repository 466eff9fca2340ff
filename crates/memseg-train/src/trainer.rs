//! The training loop: SGD with momentum and weight decay, poly LR per iteration, the backbone at
//! the base rate and the heads (decoder, aux head, memory gamma) at `head_lr_mult` times it, main
//! CE + aux CE + triplet + compactness, then the memory write with the items this step read.

use crate::checkpoint::{self, CheckpointMeta};
use crate::config::Config;
use crate::data::{self, Splits};
use crate::schedule::poly_lr;
use anyhow::{Context, Result, bail};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use memseg_data::loader::{Batch, TrainLoader, batches_per_epoch};
use memseg_models::Segmentor;
use memseg_nn::masked_cross_entropy;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Loss components of one iteration.
#[derive(Clone, Debug, Serialize)]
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
}

/// SGD as the official recipe: momentum 0.9 with dampening 0 (Burn's default is 0.1), weight
/// decay added to the gradient.
pub fn optimizer(cfg: &Config) -> ModuleOptimizer {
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
/// compact_weight * compactness), its components [total, main, aux, triplet, compact] and the
/// forward's outputs (the written items among them).
pub fn compute_loss(
    model: &Segmentor,
    cfg: &Config,
    batch: &Batch,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
) -> (Tensor<1>, [f64; 5], Option<Tensor<2>>) {
    let (x, y) = batch_tensors(batch, device);
    let out = model.forward_train(x);
    let main = masked_cross_entropy(out.logits, y.clone(), class_weights);
    let mut loss = main.clone();
    let mut parts = [0.0; 5];
    parts[1] = scalar(&main);
    if let Some(a) = out.aux_logits {
        let aux = masked_cross_entropy(a, y, class_weights);
        parts[2] = scalar(&aux);
        loss = loss + aux.mul_scalar(cfg.train.aux_weight);
    }
    if let Some(t) = out.triplet {
        parts[3] = scalar(&t);
        loss = loss + t.mul_scalar(cfg.train.triplet_weight);
    }
    if let Some(c) = out.compact {
        parts[4] = scalar(&c);
        if cfg.train.compact_weight != 0.0 {
            loss = loss + c.mul_scalar(cfg.train.compact_weight);
        }
    }
    parts[0] = scalar(&loss);
    (loss, parts, out.new_items)
}

/// One optimisation step. Returns the new model and the loss components.
pub fn train_step(
    model: Segmentor,
    optim: &mut ModuleOptimizer,
    cfg: &Config,
    batch: &Batch,
    lr: f64,
    class_weights: Option<&Tensor<1>>,
    device: &Device,
) -> Result<(Segmentor, [f64; 5])> {
    let (loss, parts, new_items) = compute_loss(&model, cfg, batch, class_weights, device);
    if !parts.iter().all(|v| v.is_finite()) {
        bail!(
            "non-finite loss (total {}, main {}, aux {}, triplet {}, compact {}) on samples {:?}; stopping, the last checkpoint is kept",
            parts[0],
            parts[1],
            parts[2],
            parts[3],
            parts[4],
            batch.indices
        );
    }
    let mut grads = loss.backward();
    let backbone = GradientsParams::from_module(&mut grads, &model.encoder);
    let mut heads = GradientsParams::from_grads(grads, &model);
    if let Some(m) = &model.memory
        && !cfg.model.train_gamma
    {
        heads.remove::<1>(m.gamma.id);
    }
    let mut model = optim.step(lr, model, backbone);
    model = optim.step(lr * cfg.train.head_lr_mult, model, heads);
    if let (Some(m), Some(items)) = (model.memory.as_mut(), new_items) {
        m.set_items(items);
    }
    Ok((model, parts))
}

/// The outcome of [`train`].
pub struct TrainResult {
    pub model: Segmentor,
    pub run_dir: PathBuf,
    pub iterations: usize,
    pub seconds: f64,
    pub final_loss: f64,
}

/// Trains from scratch as `cfg` says, writing `run_dir/{config.toml, metrics.jsonl, checkpoint/}`.
pub fn train(cfg: &Config, run_dir: &Path, force: bool) -> Result<TrainResult> {
    if run_dir.join("checkpoint").exists() && !force {
        bail!(
            "{}: run folder already holds a checkpoint; pass --force to overwrite it",
            run_dir.display()
        );
    }
    std::fs::create_dir_all(run_dir).with_context(|| format!("{}: cannot create run folder", run_dir.display()))?;
    let probe = run_dir.join(".write-test");
    std::fs::write(&probe, b"ok").with_context(|| format!("{}: run folder is not writable", run_dir.display()))?;
    std::fs::remove_file(&probe).ok();
    memseg_data::io::atomic_write(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;

    let Splits { train, .. } = data::open_splits(cfg)?;
    if train.num_classes() != cfg.model.classes {
        bail!(
            "dataset has {} classes but model.classes = {}",
            train.num_classes(),
            cfg.model.classes
        );
    }
    if train.len() < cfg.train.batch_size {
        bail!(
            "training split has {} images, fewer than batch_size = {}",
            train.len(),
            cfg.train.batch_size
        );
    }
    let train = Arc::new(train);
    let device = Device::flex().autodiff();
    device.seed(cfg.train.seed);
    let mut model = checkpoint::build_model(cfg, &device)?;
    let mut optim = optimizer(cfg);
    let class_weights = cfg
        .train
        .class_weights
        .as_ref()
        .map(|w| Tensor::<1>::from_data(TensorData::new(w.clone(), [w.len()]), &device));
    let per_epoch = batches_per_epoch(train.len(), cfg.train.batch_size);
    let total = per_epoch * cfg.train.epochs;
    tracing::info!(
        "training {} ({} trainable parameters) on {} images: {} epochs x {} iterations, batch {}, crop {:?}",
        cfg.model.name,
        model.num_trainable_params(),
        train.len(),
        cfg.train.epochs,
        per_epoch,
        cfg.train.batch_size,
        cfg.train.crop
    );
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .truncate(true)
        .open(run_dir.join("metrics.jsonl"))
        .with_context(|| format!("{}: cannot write metrics", run_dir.display()))?;
    let pb = crate::progress::bar(total as u64, "training");
    let start = Instant::now();
    let mut iteration = 0;
    let mut final_loss = f64::NAN;
    let mut wait_total = 0.0;
    for epoch in 0..cfg.train.epochs {
        let loader = TrainLoader::spawn(
            train.clone(),
            cfg.train.augment(),
            cfg.train.batch_size,
            cfg.train.seed,
            epoch,
            0,
            cfg.train.prefetch,
        );
        loop {
            let t0 = Instant::now();
            let Some(batch) = loader.next_batch() else {
                break;
            };
            let batch = batch?;
            let waited = t0.elapsed().as_secs_f64();
            wait_total += waited;
            let lr = poly_lr(cfg.train.base_lr, iteration, total, cfg.train.poly_power);
            let t1 = Instant::now();
            let (m, parts) = train_step(model, &mut optim, cfg, &batch, lr, class_weights.as_ref(), &device)?;
            model = m;
            let entry = StepLog {
                epoch,
                iteration,
                lr,
                loss: parts[0],
                main: parts[1],
                aux: parts[2],
                triplet: parts[3],
                compact: parts[4],
                data_wait_s: waited,
                step_s: t1.elapsed().as_secs_f64(),
            };
            writeln!(log, "{}", serde_json::to_string(&entry)?).context("writing metrics.jsonl")?;
            final_loss = parts[0];
            if iteration % cfg.train.log_every.max(1) == 0 {
                tracing::info!(
                    "epoch {epoch} iter {iteration}/{total} lr {lr:.5} loss {:.4} (main {:.4} aux {:.4} triplet {:.4}) step {:.2}s data-wait {:.3}s",
                    parts[0],
                    parts[1],
                    parts[2],
                    parts[3],
                    entry.step_s,
                    waited
                );
            }
            pb.set_message(format!("loss {:.3} lr {lr:.4}", parts[0]));
            pb.inc(1);
            iteration += 1;
        }
    }
    pb.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    tracing::info!(
        "trained {iteration} iterations in {seconds:.1}s ({:.2} images/s); waited {wait_total:.1}s for data",
        (iteration * cfg.train.batch_size) as f64 / seconds.max(1e-9)
    );
    let palette = &train.palette;
    let meta = CheckpointMeta {
        config: cfg.clone(),
        epoch: cfg.train.epochs,
        iteration,
        class_names: palette.classes.iter().map(|c| c.name.clone()).collect(),
        class_colors: palette.classes.iter().map(|c| c.color).collect(),
    };
    checkpoint::save(&run_dir.join("checkpoint"), &model, &meta)?;
    plot::loss_curve(&run_dir.join("metrics.jsonl"), &run_dir.join("loss.png")).ok();
    Ok(TrainResult {
        model,
        run_dir: run_dir.to_path_buf(),
        iterations: iteration,
        seconds,
        final_loss,
    })
}

use crate::plot;
