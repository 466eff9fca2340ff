//! A training run: preflight checks, the epoch loop with a background loader, resumable
//! training-state checkpoints (every N iterations or at epoch ends, the last few kept),
//! validation every N epochs with the best model kept, curves, and a clean stop on request.
//!
//! Exact resumption: the sample order and augmentation are seeded by (seed, epoch, position),
//! dropout by (seed, iteration) through a reseed before each step, and the checkpoint carries
//! weights, BN statistics, memory items, momentum buffers and the schedule position; so N
//! iterations, a stop, a resume and N more give the same weights as 2N straight.
//!
//! The parts: [`run_dir`] (may a run start or resume there, preflight, clearing, log cuts),
//! [`start`] (the state a run starts from), [`sinks`] (where metrics go), [`run_log`]
//! (`train.log`); this file holds the loop.

mod run_dir;
mod run_log;
mod sinks;
mod start;

use crate::checkpoint::{self, BEST_DIR, CheckpointMeta, FINAL_DIR};
use crate::config::Config;
use crate::data::{self, Splits};
use crate::schedule::poly_lr;
pub use crate::step::{
    LossParts, Optimizer, StepLog, batch_tensors, compute_loss, first_non_finite_gradient, optimizer, train_step,
};
use crate::validate::{Validation, validate};
use anyhow::{Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use indicatif::ProgressBar;
use memseg_data::SegDataset;
use memseg_data::loader::{Batch, TrainLoader, batches_per_epoch};
use memseg_data::palette::Palette;
use memseg_models::Segmentor;
use memseg_nn::dist::{Collective, Group, Solo};
pub use run_dir::{checkpoint_bytes_needed, preflight};
pub use run_log::{RUN_LOG_FILE, RunLog};
use sinks::{Console, MetricsSink};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// How a run starts and when it stops early.
#[derive(Default)]
pub struct TrainOptions {
    /// Replace an existing run folder's checkpoints and logs.
    pub force: bool,
    /// Continue from the newest training state in the run folder.
    pub resume: bool,
    /// Stop, with a training-state checkpoint, once this many iterations are done in all.
    pub stop_after: Option<usize>,
    /// Raised from outside (Ctrl-C): checkpoint after the current step and return.
    pub stop: Option<Arc<AtomicBool>>,
    /// Called on every batch before its step, with the iteration (fault injection in tests).
    #[allow(clippy::type_complexity)]
    pub batch_hook: Option<Box<dyn Fn(usize, &mut Batch) + Send + Sync>>,
    /// Where to train (default: the CPU, Burn Flex); autodiff is added here.
    pub device: Option<Device>,
    /// The data-parallel rank this run is ([`crate::launch::train_data_parallel`]'s threads, or
    /// an MPI process); `None`: one process. What the ranks synchronise is the config's
    /// (`train.sync_batch_norm`, `train.sync_memory`).
    pub collective: Option<Arc<dyn Collective>>,
}

/// The outcome of [`train`].
pub struct TrainResult {
    pub model: Segmentor,
    pub run_dir: PathBuf,
    /// Iterations done in all (including those before a resume).
    pub iterations: usize,
    /// Seconds of this invocation.
    pub seconds: f64,
    pub final_loss: f64,
    /// Whether all epochs are done (false after a stop).
    pub finished: bool,
    pub best_miou: Option<f64>,
}

fn step_seed(seed: u64, iteration: usize) -> u64 {
    seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (iteration as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

/// Where a run is, and what a checkpoint's metadata records of it.
struct Position<'a> {
    cfg: &'a Config,
    names: Vec<String>,
    colors: Vec<[u8; 3]>,
    epoch: usize,
    batch_in_epoch: usize,
    iteration: usize,
    val_miou: Option<f64>,
    best: Option<(f64, usize)>,
    finished: bool,
}

impl<'a> Position<'a> {
    /// The start of a run, or the position of the resumed checkpoint `resumed`.
    fn new(cfg: &'a Config, palette: &Palette, resumed: Option<&CheckpointMeta>) -> Self {
        let mut pos = Position {
            cfg,
            names: palette.classes.iter().map(|c| c.name.clone()).collect(),
            colors: palette.classes.iter().map(|c| c.color).collect(),
            epoch: 0,
            batch_in_epoch: 0,
            iteration: 0,
            val_miou: None,
            best: None,
            finished: false,
        };
        if let Some(m) = resumed {
            pos.epoch = m.epoch;
            pos.batch_in_epoch = m.batch_in_epoch;
            pos.iteration = m.iteration;
            pos.val_miou = m.val_miou;
            pos.best = m.best_miou.zip(m.best_iteration);
        }
        pos
    }

    fn meta(&self) -> CheckpointMeta {
        CheckpointMeta {
            config: self.cfg.clone(),
            epoch: self.epoch,
            iteration: self.iteration,
            batch_in_epoch: self.batch_in_epoch,
            class_names: self.names.clone(),
            class_colors: self.colors.clone(),
            val_miou: self.val_miou,
            best_miou: self.best.map(|b| b.0),
            best_iteration: self.best.map(|b| b.1),
            finished: self.finished,
            loss_scale: None,
        }
    }
}

/// Trains as `cfg` says into `run_dir`: `config.toml`, `metrics.jsonl` (every iteration),
/// `validation.jsonl`, `loss.png`, `lr.png`, `miou.png`, `checkpoints/`, `best/`, `checkpoint/`.
pub fn train(cfg: &Config, run_dir: &Path, opts: &TrainOptions) -> Result<TrainResult> {
    cfg.validate()?;
    // Every step allocates and frees the same large tensors: reuse them (7-12% of a step).
    memseg_nn::alloc::keep_freed_memory();
    // Data-parallel ranks (memseg_dist): each trains on its share of every global batch; rank 0
    // alone writes the run folder, and every rank reads the same checkpoint to resume.
    let collective = opts.collective.clone().unwrap_or_else(|| Arc::new(Solo));
    let group = Group::new(collective, cfg.train.distributed());
    let (rank, world) = (group.rank(), group.world());
    let lead = rank == 0;
    if cfg.train.batch_size < world {
        bail!(
            "train.batch_size = {} is smaller than the {world} data-parallel ranks: each rank needs at least one image",
            cfg.train.batch_size
        );
    }
    let resume_from = run_dir::resume_point(cfg, run_dir, opts)?;
    let Splits { train, val, .. } = data::open_splits(cfg)?;
    if train.len() < cfg.train.batch_size {
        bail!(
            "training split has {} images, fewer than batch_size = {}",
            train.len(),
            cfg.train.batch_size
        );
    }
    let base = opts.device.clone().unwrap_or_else(Device::flex);
    if world > 1 && cfg.train.sync_batch_norm && base != Device::flex() && !cfg!(feature = "cuda") {
        // SyncBN's all-reduce is a backend operation of memseg's, registered for the CPU
        // backend, and for the GPU one in a `cuda` build.
        bail!(
            "train.sync_batch_norm = true on --device {base:?} needs a build with --features cuda; or set train.sync_batch_norm = false (per-device batch norm, as in the paper's runs)"
        );
    }
    if cfg.train.precision != memseg_nn::Precision::F32 && base == Device::flex() {
        tracing::warn!(
            "train.precision = \"{}\" on the CPU: Burn's CPU backend computes these convolutions through f32 conversions, without memseg's CPU kernels, so a step is slower than in f32; mixed precision pays on GPUs",
            cfg.train.precision
        );
    }
    let device = base.clone().autodiff();
    device.seed(cfg.train.seed);
    let initial = start::Initial::new(cfg, resume_from.as_deref(), &device)?;
    if lead {
        preflight(
            run_dir,
            checkpoint_bytes_needed(initial.num_params(), cfg.train.keep_last),
        )?;
    }
    // Every rank has checked the folder before rank 0 changes it.
    group.barrier();
    let start = start::starting_state(cfg, run_dir, opts, initial, &device, lead)?;
    // Every rank starts from rank 0's state (a no-op with one rank).
    let model = crate::parallel::broadcast_from_rank0(start.model, &group);
    let mut runlog = if lead { RunLog::open(run_dir)? } else { RunLog::silent() };
    for n in &start.notes {
        runlog.info(n);
    }
    let class_weights = cfg
        .train
        .class_weights
        .as_ref()
        .map(|w| Tensor::<1>::from_data(TensorData::new(w.clone(), [w.len()]), &device));
    let per_epoch = batches_per_epoch(train.len(), cfg.train.batch_size);
    let total = per_epoch * cfg.train.epochs;
    let pos = Position::new(cfg, &train.palette, start.resumed.as_ref());
    if lead && start.resumed.is_some() {
        run_dir::truncate_logs(run_dir, pos.iteration, pos.batch_in_epoch)?;
    }
    if cfg.train.val_every > 0 && val.is_none() {
        tracing::warn!(
            "train.val_every = {} but the dataset has no val split: no validation",
            cfg.train.val_every
        );
    }
    runlog.info(&describe_start(
        cfg,
        &model,
        train.len(),
        per_epoch,
        &group,
        pos.iteration,
    ));
    let bar = if lead {
        crate::progress::bar(total as u64, "training")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(pos.iteration as u64);
    let console = Console {
        bar: bar.clone(),
        lead,
        total,
        log_every: cfg.train.log_every,
        batch_size: cfg.train.batch_size,
        started: Instant::now(),
        steps: 0,
    };
    let sinks = sinks::for_run(run_dir, lead, console)?;
    let mut run = Run {
        cfg,
        run_dir,
        opts,
        lead,
        group: group.clone(),
        base,
        device,
        model: Some(model),
        optim: start.optim,
        class_weights,
        pos,
        total,
        runlog,
        sinks,
        bar,
        started: Instant::now(),
        final_loss: f64::NAN,
        wait_total: 0.0,
        done_here: 0,
    };
    let train = Arc::new(train);
    let mut stopped = false;
    while run.pos.epoch < cfg.train.epochs {
        if !run.epoch(&train)? {
            stopped = true;
            break;
        }
        run.end_epoch(val.as_ref())?;
    }
    let result = run.finish(stopped)?;
    // The freed tensors kept for reuse go back to the system, so that runs one after another in
    // one process (the demo's six) do not pile up their heaps.
    memseg_nn::alloc::release_freed_memory();
    // No rank returns (and, under MPI, finalises) before rank 0 has written the results.
    group.barrier();
    Ok(result)
}

/// The run log's first line: what trains, on what, for how long.
fn describe_start(
    cfg: &Config,
    model: &Segmentor,
    images: usize,
    per_epoch: usize,
    group: &Group,
    iteration: usize,
) -> String {
    let world = group.world();
    format!(
        "training {} ({} trainable parameters) on {images} images: {} epochs x {per_epoch} iterations, batch {}{}, crop {:?}{}{}",
        cfg.model.name,
        model.num_trainable_params(),
        cfg.train.epochs,
        cfg.train.batch_size,
        if world > 1 {
            let s = group.settings();
            format!(
                " over {world} data-parallel ranks ({} batch norm, {} memory write)",
                if s.sync_batch_norm { "synchronised" } else { "per-rank" },
                if s.sync_memory { "global" } else { "per-rank" }
            )
        } else {
            String::new()
        },
        cfg.train.crop,
        match cfg.train.precision {
            memseg_nn::Precision::F32 => String::new(),
            p => format!(", {p} convolutions (f32 weights)"),
        },
        if iteration > 0 {
            format!(", from iteration {iteration}")
        } else {
            String::new()
        }
    )
}

/// A run under way: the model and optimiser between steps, where it is, and where its
/// metrics go.
struct Run<'a> {
    cfg: &'a Config,
    run_dir: &'a Path,
    opts: &'a TrainOptions,
    lead: bool,
    /// The data-parallel ranks this run is one of.
    group: Group,
    /// The device without autodiff (validation runs there).
    base: Device,
    device: Device,
    /// `None` only inside a step, which takes the model and gives the updated one back.
    model: Option<Segmentor>,
    optim: Optimizer,
    class_weights: Option<Tensor<1>>,
    pos: Position<'a>,
    total: usize,
    runlog: RunLog,
    sinks: Vec<Box<dyn MetricsSink>>,
    /// The console sink's bar, suspended while validation prints.
    bar: ProgressBar,
    started: Instant,
    final_loss: f64,
    wait_total: f64,
    done_here: usize,
}

impl Run<'_> {
    fn model(&self) -> &Segmentor {
        self.model.as_ref().expect("the model is back after every step")
    }

    /// A training state under `checkpoints/` (rank 0), the oldest beyond `keep_last` pruned.
    fn save_state(&self) -> Result<()> {
        if !self.lead {
            return Ok(());
        }
        checkpoint::save_state(
            &checkpoint::state_dir(self.run_dir, self.pos.iteration),
            self.model(),
            Some(&self.optim),
            &self.pos.meta(),
        )?;
        checkpoint::prune_states(self.run_dir, self.cfg.train.keep_last)
    }

    /// Whether to stop before the next step: `stop_after` reached, or a stop requested on any
    /// rank (a signal may reach the ranks at different steps: they stop together).
    fn should_stop(&self) -> bool {
        let mut requested = self.opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst));
        if self.group.world() > 1 {
            requested = memseg_nn::dist::sum_scalar(&self.group, f64::from(u8::from(requested))) > 0.0;
        }
        self.opts.stop_after.is_some_and(|n| self.pos.iteration >= n) || requested
    }

    /// The rest of the current epoch; `false` when the run stops inside it.
    fn epoch(&mut self, train: &Arc<SegDataset>) -> Result<bool> {
        let cfg = self.cfg;
        let loader = TrainLoader::spawn_shard(
            train.clone(),
            cfg.train.augment(),
            cfg.train.batch_size,
            cfg.train.seed,
            self.pos.epoch,
            self.pos.batch_in_epoch,
            cfg.train.prefetch,
            (self.group.rank(), self.group.world()),
        );
        loop {
            if self.should_stop() {
                return Ok(false);
            }
            let t0 = Instant::now();
            let Some(batch) = loader.next_batch() else {
                return Ok(true);
            };
            let mut batch = batch?;
            let waited = t0.elapsed().as_secs_f64();
            if let Some(hook) = &self.opts.batch_hook {
                hook(self.pos.iteration, &mut batch);
            }
            self.step(&batch, waited)?;
        }
    }

    /// One optimisation step on `batch`, its metrics, and a training state when one is due.
    fn step(&mut self, batch: &Batch, waited: f64) -> Result<()> {
        let (cfg, epoch, iteration) = (self.cfg, self.pos.epoch, self.pos.iteration);
        self.wait_total += waited;
        let lr = poly_lr(cfg.train.base_lr, iteration, self.total, cfg.train.poly_power);
        let t1 = Instant::now();
        // Ranks other than 0 draw their own dropout masks.
        self.device.seed(
            step_seed(cfg.train.seed, iteration) ^ (self.group.rank() as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let model = self.model.take().expect("the model is back after every step");
        let scale = self.optim.loss_scale;
        let (model, parts) = match train_step(
            model,
            &mut self.optim,
            cfg,
            batch,
            lr,
            self.class_weights.as_ref(),
            &self.device,
            &self.group,
        ) {
            Ok(v) => v,
            Err(e) => {
                let e = e.context(format!("iteration {iteration} (epoch {epoch})"));
                self.runlog.info(&format!("stopped: {e:#}"));
                return Err(e);
            }
        };
        self.model = Some(model);
        let skipped = self.optim.loss_scale.scale < scale.scale;
        if skipped {
            self.runlog.info(&format!(
                "iteration {iteration}: f16 gradients overflowed at loss scale {}; step skipped, the scale is now {}",
                scale.scale, self.optim.loss_scale.scale
            ));
        }
        let entry = StepLog {
            epoch,
            iteration,
            lr,
            loss: parts.total,
            main: parts.main,
            aux: parts.aux,
            triplet: parts.triplet,
            compact: parts.compact,
            data_wait_s: waited,
            step_s: t1.elapsed().as_secs_f64(),
            loss_scale: scale.dynamic.then_some(scale.scale),
            skipped,
        };
        for sink in &mut self.sinks {
            sink.step(&entry)?;
        }
        self.final_loss = parts.total;
        self.pos.iteration += 1;
        self.pos.batch_in_epoch += 1;
        self.done_here += 1;
        if cfg.train.checkpoint_every > 0 && self.pos.iteration.is_multiple_of(cfg.train.checkpoint_every) {
            self.save_state()?;
        }
        Ok(())
    }

    /// After an epoch: validation when due (rank 0; the others wait for it at their next
    /// reduction), and a training state at epoch ends or after the last.
    fn end_epoch(&mut self, val: Option<&SegDataset>) -> Result<()> {
        let cfg = self.cfg;
        self.pos.epoch += 1;
        self.pos.batch_in_epoch = 0;
        let last = self.pos.epoch == cfg.train.epochs;
        let due = cfg.train.val_every > 0 && (self.pos.epoch.is_multiple_of(cfg.train.val_every) || last);
        if let Some(v) = val.filter(|_| self.lead && due) {
            let bar = self.bar.clone();
            bar.suspend(|| self.validate(v, last))?;
        }
        if cfg.train.checkpoint_every == 0 || last {
            self.pos.finished = last;
            self.save_state()?;
        }
        Ok(())
    }

    /// Validates, reports, and keeps the model under `best/` when its mIoU is the best so far.
    fn validate(&mut self, v: &SegDataset, last: bool) -> Result<()> {
        let eval_model = self.model().valid();
        let r = validate(&eval_model, v, self.cfg, self.pos.epoch, self.pos.iteration, &self.base)?;
        self.runlog.info(&describe_validation(&r, &self.pos.names));
        for sink in &mut self.sinks {
            sink.validation(&r)?;
        }
        self.pos.val_miou = Some(r.miou);
        if self.pos.best.is_none_or(|(b, _)| r.miou > b) {
            self.pos.best = Some((r.miou, self.pos.iteration));
            let mut meta = self.pos.meta();
            meta.finished = last;
            checkpoint::save(&self.run_dir.join(BEST_DIR), self.model(), &meta)?;
            self.runlog.info(&format!(
                "new best validation mIoU {:.2}: model saved to {BEST_DIR}/",
                100.0 * r.miou
            ));
        }
        Ok(())
    }

    /// The end of this invocation: the metrics flushed, then a training state to resume from
    /// (`stopped`) or the final model.
    fn finish(mut self, stopped: bool) -> Result<TrainResult> {
        for sink in &mut self.sinks {
            sink.finish()?;
        }
        let seconds = self.started.elapsed().as_secs_f64();
        let images_per_s = (self.done_here * self.cfg.train.batch_size) as f64 / seconds.max(1e-9);
        self.runlog.info(&format!(
            "{} {} iterations in {seconds:.1}s ({images_per_s:.2} images/s); waited {:.1}s for data ({:.0}% of the time)",
            if stopped { "stopped after" } else { "trained" },
            self.done_here,
            self.wait_total,
            100.0 * self.wait_total / seconds.max(1e-9)
        ));
        if stopped {
            if checkpoint::states(self.run_dir).last().map(|s| s.0) != Some(self.pos.iteration) {
                self.save_state()?;
            }
            self.runlog.info(&format!(
                "checkpoint at iteration {} written; continue with `memseg train --resume {}`",
                self.pos.iteration,
                self.run_dir.display()
            ));
        } else {
            self.pos.finished = true;
            if self.lead {
                checkpoint::save(&self.run_dir.join(FINAL_DIR), self.model(), &self.pos.meta())?;
                self.runlog.info(&format!("final model saved to {FINAL_DIR}/"));
            }
        }
        Ok(TrainResult {
            model: self.model.take().expect("the model is back after every step"),
            run_dir: self.run_dir.to_path_buf(),
            iterations: self.pos.iteration,
            seconds,
            final_loss: self.final_loss,
            finished: !stopped,
            best_miou: self.pos.best.map(|b| b.0),
        })
    }
}

fn describe_validation(v: &Validation, names: &[String]) -> String {
    let mut memory = String::new();
    if let (Some(s), Some(p)) = (v.item_similarity, &v.item_positions) {
        let used = p.iter().filter(|&&n| n > 0).count();
        memory = format!(
            "; memory: mean pairwise item similarity {s:.3}, {used}/{} items addressed",
            p.len()
        );
    }
    let worst = v
        .class_iou
        .iter()
        .zip(names)
        .filter_map(|(iou, n)| iou.map(|i| (i, n)))
        .min_by(|a, b| a.0.total_cmp(&b.0));
    format!(
        "validation after epoch {} (iteration {}): mIoU {:.2} ({}), mAcc {:.2}, aAcc {:.2}{}{memory} [{:.1}s]",
        v.epoch,
        v.iteration,
        100.0 * v.miou,
        v.convention,
        100.0 * v.macc,
        100.0 * v.aacc,
        worst
            .map(|(i, n)| format!(", lowest IoU {n} {:.1}", 100.0 * i))
            .unwrap_or_default(),
        v.seconds
    )
}
