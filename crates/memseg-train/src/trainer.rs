//! A training run: preflight checks, the epoch loop with a background loader, resumable
//! training-state checkpoints (every N iterations or at epoch ends, the last few kept),
//! validation every N epochs with the best model kept, curves, and a clean stop on request.
//!
//! Exact resumption: the sample order and augmentation are seeded by (seed, epoch, position),
//! dropout by (seed, iteration) through a reseed before each step, and the checkpoint carries
//! weights, BN statistics, memory items, momentum buffers and the schedule position; so N
//! iterations, a stop, a resume and N more give the same weights as 2N straight.

use crate::checkpoint::{self, BEST_DIR, CheckpointMeta, FINAL_DIR, STATES_DIR};
use crate::config::Config;
use crate::data::{self, Splits};
use crate::plot::{self, METRICS_FILE, VALIDATION_FILE};
use crate::schedule::poly_lr;
pub use crate::step::{StepLog, batch_tensors, compute_loss, first_non_finite_gradient, optimizer, train_step};
use crate::validate::{Validation, validate};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use memseg_data::io::atomic_write;
use memseg_data::loader::{Batch, TrainLoader, batches_per_epoch};
use memseg_models::Segmentor;
use std::io::Write;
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

/// The seed of the dropout masks of iteration `iteration`.
fn step_seed(seed: u64, iteration: usize) -> u64 {
    seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (iteration as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

/// Free bytes on the file system holding `path`.
#[cfg(unix)]
fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `s` a writable statvfs.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut s) };
    (rc == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

#[cfg(not(unix))]
fn free_bytes(_path: &Path) -> Option<u64> {
    None
}

/// Bytes the checkpoints of a run need at most: `keep_last` training states (model and
/// momentum), the best and the final model, plus room for logs and pictures.
pub fn checkpoint_bytes_needed(model_params: usize, keep_last: usize) -> u64 {
    let model = model_params as u64 * 4;
    (keep_last.max(1) as u64 + 1) * 2 * model + 2 * model + (64 << 20)
}

/// Fails fast when the run folder cannot be created or written, or its disk cannot hold the
/// checkpoints.
pub fn preflight(run_dir: &Path, needed: u64) -> Result<()> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("{}: cannot create run folder", run_dir.display()))?;
    let probe = run_dir.join(".write-test");
    std::fs::write(&probe, b"ok").with_context(|| format!("{}: run folder is not writable", run_dir.display()))?;
    std::fs::remove_file(&probe).ok();
    if let Some(free) = free_bytes(run_dir)
        && free < needed
    {
        bail!(
            "{}: {} MB free, but the checkpoints of this run need about {} MB (train.keep_last states, best and final model); free space or lower train.keep_last",
            run_dir.display(),
            free >> 20,
            needed >> 20
        );
    }
    Ok(())
}

/// Keeps the JSONL lines whose `iteration` is below `limit` (a resume drops what came after
/// its checkpoint), atomically.
fn truncate_jsonl(path: &Path, limit: usize) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["iteration"].as_u64())
                .is_some_and(|i| (i as usize) < limit)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    atomic_write(path, kept.as_bytes())
}

fn append_jsonl(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("{}: cannot write", path.display()))
}

/// UTC date and time of a Unix timestamp, `YYYY-MM-DD hh:mm:ss` (civil-from-days).
fn utc(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// `train.log` of a run folder: what was loaded, resumed, validated, saved and why it stopped,
/// one timestamped line each (also logged through tracing).
pub struct RunLog {
    /// `None` on data-parallel ranks other than 0, which only log at debug level.
    file: Option<std::fs::File>,
}

impl RunLog {
    pub fn open(run_dir: &Path) -> Result<Self> {
        Ok(Self {
            file: Some(append_jsonl(&run_dir.join(RUN_LOG_FILE))?),
        })
    }

    /// A log that writes no file (data-parallel ranks other than 0).
    pub fn silent() -> Self {
        Self { file: None }
    }

    pub fn info(&mut self, msg: &str) {
        let Some(file) = self.file.as_mut() else {
            tracing::debug!("{msg}");
            return;
        };
        tracing::info!("{msg}");
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let _ = writeln!(file, "{} UTC  {msg}", utc(now));
    }
}

pub const RUN_LOG_FILE: &str = "train.log";

/// Installs the items of another run's memory (`model.memory_init`) into a fresh model.
fn warm_start_memory(model: &mut Segmentor, path: &Path, device: &Device) -> Result<String> {
    let Some(mem) = model.memory.as_mut() else {
        bail!("model.memory_init = {}: the model has no memory module", path.display());
    };
    // A run or checkpoint folder, or an items file (the official `memory_{epoch}.pt`, a
    // safetensors file with one K x D tensor).
    let (items, source) = if path.is_dir() {
        let (other, meta) = checkpoint::load(path, device)
            .with_context(|| format!("model.memory_init = {}: cannot load its items", path.display()))?;
        let Some(items) = other.memory.map(|m| m.items.val()) else {
            bail!(
                "model.memory_init = {}: model '{}' there has no memory",
                path.display(),
                meta.config.model.name
            );
        };
        (
            items,
            format!("{} (iteration {})", checkpoint::resolve(path).display(), meta.iteration),
        )
    } else {
        let (values, [k, d]) = memseg_models::import::read_memory_items(path)
            .with_context(|| format!("model.memory_init = {}", path.display()))?;
        (
            Tensor::<2>::from_data(TensorData::new(values, [k, d]), device),
            path.display().to_string(),
        )
    };
    let (want, got) = ([mem.num_items(), mem.dim()], items.dims());
    if want != got {
        bail!(
            "model.memory_init = {}: items are {}x{}, this model needs {}x{}",
            path.display(),
            got[0],
            got[1],
            want[0],
            want[1]
        );
    }
    mem.set_items(items);
    Ok(format!(
        "memory items ({}x{}) warm-started from {source}",
        want[0], want[1]
    ))
}

/// Everything needed to write a checkpoint's metadata.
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

impl Position<'_> {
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
        }
    }
}

/// Trains as `cfg` says into `run_dir`: `config.toml`, `metrics.jsonl` (every iteration),
/// `validation.jsonl`, `loss.png`, `lr.png`, `miou.png`, `checkpoints/`, `best/`, `checkpoint/`.
pub fn train(cfg: &Config, run_dir: &Path, opts: &TrainOptions) -> Result<TrainResult> {
    cfg.validate()?;
    // Data-parallel ranks (memseg_dist): each trains on its share of every global batch; rank 0
    // alone writes the run folder, and every rank reads the same checkpoint to resume.
    let collective = memseg_nn::dist::current();
    let (rank, world) = (collective.rank(), collective.world());
    let lead = rank == 0;
    if cfg.train.batch_size < world {
        bail!(
            "train.batch_size = {} is smaller than the {world} data-parallel ranks: each rank needs at least one image",
            cfg.train.batch_size
        );
    }
    let has_results = [FINAL_DIR, STATES_DIR, BEST_DIR, METRICS_FILE]
        .iter()
        .any(|p| run_dir.join(p).exists());
    let resume_from = if opts.resume {
        let Some((_, dir)) = checkpoint::states(run_dir).pop() else {
            bail!(
                "{}: nothing to resume (no training state under {STATES_DIR}/)",
                run_dir.display()
            );
        };
        let meta = checkpoint::load_meta(&dir)?;
        if meta.config != *cfg {
            bail!(
                "{}: the configuration differs from the run's config.toml; a resumed run keeps its configuration",
                run_dir.display()
            );
        }
        if meta.finished {
            bail!(
                "{}: the run already finished all {} epochs",
                run_dir.display(),
                cfg.train.epochs
            );
        }
        Some(dir)
    } else {
        if has_results && !opts.force {
            bail!(
                "{}: run folder already holds results; pass --force to overwrite it, or --resume to continue it",
                run_dir.display()
            );
        }
        None
    };

    let Splits { train, val, .. } = data::open_splits(cfg)?;
    if train.len() < cfg.train.batch_size {
        bail!(
            "training split has {} images, fewer than batch_size = {}",
            train.len(),
            cfg.train.batch_size
        );
    }
    let base = opts.device.clone().unwrap_or_else(Device::flex);
    if world > 1 && cfg.train.sync_batch_norm && base != Device::flex() {
        // Its all-reduce is a custom autodiff operation, registered for Flex only: the CUDA
        // backend cannot be built here to register and test it.
        bail!(
            "train.sync_batch_norm = true runs on the CPU backend only in this build; with --device {base:?} set train.sync_batch_norm = false (per-device batch norm, as in the paper's runs)"
        );
    }
    let device = base.clone().autodiff();
    device.seed(cfg.train.seed);
    let fresh = checkpoint::build_model(cfg, &device)?;
    if lead {
        preflight(
            run_dir,
            checkpoint_bytes_needed(fresh.num_params(), cfg.train.keep_last),
        )?;
    }
    // Every rank has checked the folder before rank 0 changes it.
    collective.barrier();
    let (mut model, mut optim, start, notes) = match &resume_from {
        Some(dir) => {
            let (m, o, meta) = checkpoint::load_state(dir, &device, optimizer(cfg))?;
            let note = format!(
                "resuming {} from {} (epoch {}, iteration {}): weights, BN statistics, memory items, momentum buffers",
                run_dir.display(),
                dir.display(),
                meta.epoch,
                meta.iteration
            );
            (m, o, Some(meta), vec![note])
        }
        None => {
            if opts.force && lead {
                for d in [FINAL_DIR, STATES_DIR, BEST_DIR] {
                    let p = run_dir.join(d);
                    if p.exists() {
                        std::fs::remove_dir_all(&p).with_context(|| format!("{}: cannot remove", p.display()))?;
                    }
                }
                for f in [METRICS_FILE, VALIDATION_FILE] {
                    std::fs::remove_file(run_dir.join(f)).ok();
                }
                for e in std::fs::read_dir(run_dir).into_iter().flatten().flatten() {
                    if e.file_name().to_string_lossy().starts_with("events.out.tfevents.") {
                        std::fs::remove_file(e.path()).ok();
                    }
                }
            }
            if lead {
                std::fs::remove_file(run_dir.join(RUN_LOG_FILE)).ok();
                atomic_write(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
            }
            let mut fresh = fresh;
            let mut notes = Vec::new();
            if let Some(p) = &cfg.model.pretrained {
                let (m, report) =
                    memseg_models::import::apply_pretrained(fresh, p, cfg.model.pretrained_format.as_deref())
                        .with_context(|| format!("model.pretrained = {}", p.display()))?;
                fresh = m;
                notes.push(format!("pretrained weights: {report}"));
            }
            if let Some(p) = &cfg.model.memory_init {
                notes.push(warm_start_memory(&mut fresh, p, &device)?);
            }
            (fresh, optimizer(cfg), None, notes)
        }
    };
    // Every rank starts from rank 0's state (a no-op with one rank).
    model = crate::parallel::broadcast_from_rank0(model);
    let mut runlog = if lead { RunLog::open(run_dir)? } else { RunLog::silent() };
    for n in &notes {
        runlog.info(n);
    }
    let class_weights = cfg
        .train
        .class_weights
        .as_ref()
        .map(|w| Tensor::<1>::from_data(TensorData::new(w.clone(), [w.len()]), &device));
    let per_epoch = batches_per_epoch(train.len(), cfg.train.batch_size);
    let total = per_epoch * cfg.train.epochs;
    let mut pos = Position {
        cfg,
        names: train.palette.classes.iter().map(|c| c.name.clone()).collect(),
        colors: train.palette.classes.iter().map(|c| c.color).collect(),
        epoch: 0,
        batch_in_epoch: 0,
        iteration: 0,
        val_miou: None,
        best: None,
        finished: false,
    };
    if let Some(m) = &start {
        pos.epoch = m.epoch;
        pos.batch_in_epoch = m.batch_in_epoch;
        pos.iteration = m.iteration;
        pos.val_miou = m.val_miou;
        pos.best = m.best_miou.zip(m.best_iteration);
        if lead {
            truncate_jsonl(&run_dir.join(METRICS_FILE), pos.iteration)?;
            // A validation at the checkpoint's iteration came before it only at an epoch end.
            let val_limit = pos.iteration + usize::from(pos.batch_in_epoch == 0);
            truncate_jsonl(&run_dir.join(VALIDATION_FILE), val_limit)?;
        }
    }
    if cfg.train.val_every > 0 && val.is_none() {
        tracing::warn!(
            "train.val_every = {} but the dataset has no val split: no validation",
            cfg.train.val_every
        );
    }
    runlog.info(&format!(
        "training {} ({} trainable parameters) on {} images: {} epochs x {} iterations, batch {}{}, crop {:?}{}",
        cfg.model.name,
        model.num_trainable_params(),
        train.len(),
        cfg.train.epochs,
        per_epoch,
        cfg.train.batch_size,
        if world > 1 {
            let s = memseg_nn::dist::settings();
            format!(
                " over {world} data-parallel ranks ({} batch norm, {} memory write)",
                if s.sync_batch_norm { "synchronised" } else { "per-rank" },
                if s.sync_memory { "global" } else { "per-rank" }
            )
        } else {
            String::new()
        },
        cfg.train.crop,
        if pos.iteration > 0 {
            format!(", from iteration {}", pos.iteration)
        } else {
            String::new()
        }
    ));
    let mut events = lead
        .then(|| crate::tensorboard::EventWriter::create(run_dir))
        .transpose()?;
    let mut log = lead.then(|| append_jsonl(&run_dir.join(METRICS_FILE))).transpose()?;
    let train = Arc::new(train);
    let pb = if lead {
        crate::progress::bar(total as u64, "training")
    } else {
        indicatif::ProgressBar::hidden()
    };
    pb.set_position(pos.iteration as u64);
    let start_time = Instant::now();
    let (mut final_loss, mut wait_total, mut done_here) = (f64::NAN, 0.0, 0usize);
    let stop_requested = || opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst));
    let save_state = |model: &Segmentor, optim: &burn::optim::ModuleOptimizer, pos: &Position| -> Result<()> {
        if !lead {
            return Ok(());
        }
        checkpoint::save_state(
            &checkpoint::state_dir(run_dir, pos.iteration),
            model,
            Some(optim),
            &pos.meta(),
        )?;
        checkpoint::prune_states(run_dir, cfg.train.keep_last)
    };
    let mut stopped = false;
    'epochs: while pos.epoch < cfg.train.epochs {
        let epoch = pos.epoch;
        let loader = TrainLoader::spawn_shard(
            train.clone(),
            cfg.train.augment(),
            cfg.train.batch_size,
            cfg.train.seed,
            epoch,
            pos.batch_in_epoch,
            cfg.train.prefetch,
            (rank, world),
        );
        loop {
            let mut stop_now = stop_requested();
            if world > 1 {
                // A signal may reach the ranks at different steps: stop together.
                stop_now = memseg_nn::dist::sum_scalar(f64::from(u8::from(stop_now))) > 0.0;
            }
            if opts.stop_after.is_some_and(|n| pos.iteration >= n) || stop_now {
                stopped = true;
                break 'epochs;
            }
            let t0 = Instant::now();
            let Some(batch) = loader.next_batch() else {
                break;
            };
            let mut batch = batch?;
            let waited = t0.elapsed().as_secs_f64();
            wait_total += waited;
            if let Some(hook) = &opts.batch_hook {
                hook(pos.iteration, &mut batch);
            }
            let iteration = pos.iteration;
            let lr = poly_lr(cfg.train.base_lr, iteration, total, cfg.train.poly_power);
            let t1 = Instant::now();
            // Ranks other than 0 draw their own dropout masks.
            device.seed(step_seed(cfg.train.seed, iteration) ^ (rank as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let (m, parts) = match train_step(model, &mut optim, cfg, &batch, lr, class_weights.as_ref(), &device) {
                Ok(v) => v,
                Err(e) => {
                    let e = e.context(format!("iteration {iteration} (epoch {epoch})"));
                    runlog.info(&format!("stopped: {e:#}"));
                    return Err(e);
                }
            };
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
            if let Some(log) = log.as_mut() {
                writeln!(log, "{}", serde_json::to_string(&entry)?).context("writing metrics.jsonl")?;
            }
            if let Some(events) = events.as_mut() {
                events.scalars(
                    iteration,
                    &[
                        ("loss/total", parts[0] as f32),
                        ("loss/main", parts[1] as f32),
                        ("loss/aux", parts[2] as f32),
                        ("loss/triplet", parts[3] as f32),
                        ("loss/compact", parts[4] as f32),
                        ("lr", lr as f32),
                        ("time/step_s", entry.step_s as f32),
                        ("time/data_wait_s", waited as f32),
                    ],
                )?;
            }
            final_loss = parts[0];
            pos.iteration += 1;
            pos.batch_in_epoch += 1;
            done_here += 1;
            let elapsed = start_time.elapsed().as_secs_f64();
            let rate = (done_here * cfg.train.batch_size) as f64 / elapsed.max(1e-9);
            if lead && iteration.is_multiple_of(cfg.train.log_every.max(1)) {
                tracing::info!(
                    "epoch {epoch} iter {iteration}/{total} lr {lr:.5} loss {:.4} (main {:.4} aux {:.4} triplet {:.4}) step {:.2}s data-wait {:.3}s, {rate:.1} img/s",
                    parts[0],
                    parts[1],
                    parts[2],
                    parts[3],
                    entry.step_s,
                    waited
                );
            }
            pb.set_message(format!(
                "loss {:.3} (ce {:.3} aux {:.3} trip {:.3}) lr {lr:.4} {rate:.1} img/s",
                parts[0], parts[1], parts[2], parts[3]
            ));
            pb.inc(1);
            if cfg.train.checkpoint_every > 0 && pos.iteration.is_multiple_of(cfg.train.checkpoint_every) {
                save_state(&model, &optim, &pos)?;
            }
        }
        // Epoch done.
        pos.epoch += 1;
        pos.batch_in_epoch = 0;
        let last = pos.epoch == cfg.train.epochs;
        // Rank 0 validates; the others wait for it at their next reduction.
        if let Some(v) = val
            .as_ref()
            .filter(|_| lead && cfg.train.val_every > 0 && (pos.epoch.is_multiple_of(cfg.train.val_every) || last))
        {
            pb.suspend(|| -> Result<()> {
                let eval_model = model.valid();
                let r = validate(&eval_model, v, cfg, pos.epoch, pos.iteration, &base)?;
                runlog.info(&describe_validation(&r, &pos.names));
                let mut scalars = vec![
                    ("val/miou", r.miou as f32),
                    ("val/macc", r.macc as f32),
                    ("val/aacc", r.aacc as f32),
                ];
                if let (Some(sim), Some(p)) = (r.item_similarity, &r.item_positions) {
                    scalars.push(("memory/item_similarity", sim as f32));
                    scalars.push(("memory/items_addressed", p.iter().filter(|&&n| n > 0).count() as f32));
                }
                if let Some(events) = events.as_mut() {
                    events.scalars(pos.iteration, &scalars)?;
                    events.flush()?;
                }
                writeln!(
                    append_jsonl(&run_dir.join(VALIDATION_FILE))?,
                    "{}",
                    serde_json::to_string(&r)?
                )?;
                pos.val_miou = Some(r.miou);
                if pos.best.is_none_or(|(b, _)| r.miou > b) {
                    pos.best = Some((r.miou, pos.iteration));
                    let mut meta = pos.meta();
                    meta.finished = last;
                    checkpoint::save(&run_dir.join(BEST_DIR), &model, &meta)?;
                    runlog.info(&format!(
                        "new best validation mIoU {:.2}: model saved to {BEST_DIR}/",
                        100.0 * r.miou
                    ));
                }
                Ok(())
            })?;
            plot::training_curves(run_dir).ok();
        }
        if cfg.train.checkpoint_every == 0 || last {
            pos.finished = last;
            save_state(&model, &optim, &pos)?;
        }
    }
    pb.finish_and_clear();
    if let Some(log) = log.as_mut() {
        log.flush().ok();
    }
    if let Some(events) = events.as_mut() {
        events.flush()?;
    }
    let seconds = start_time.elapsed().as_secs_f64();
    runlog.info(&format!(
        "{} {done_here} iterations in {seconds:.1}s ({:.2} images/s); waited {wait_total:.1}s for data ({:.0}% of the time)",
        if stopped { "stopped after" } else { "trained" },
        (done_here * cfg.train.batch_size) as f64 / seconds.max(1e-9),
        100.0 * wait_total / seconds.max(1e-9)
    ));
    if stopped {
        if checkpoint::states(run_dir).last().map(|s| s.0) != Some(pos.iteration) {
            save_state(&model, &optim, &pos)?;
        }
        runlog.info(&format!(
            "checkpoint at iteration {} written; continue with `memseg train --resume {}`",
            pos.iteration,
            run_dir.display()
        ));
    } else {
        pos.finished = true;
        if lead {
            checkpoint::save(&run_dir.join(FINAL_DIR), &model, &pos.meta())?;
            runlog.info(&format!("final model saved to {FINAL_DIR}/"));
        }
    }
    if lead {
        plot::training_curves(run_dir).ok();
    }
    // No rank returns (and, under MPI, finalises) before rank 0 has written the results.
    collective.barrier();
    Ok(TrainResult {
        model,
        run_dir: run_dir.to_path_buf(),
        iterations: pos.iteration,
        seconds,
        final_loss,
        finished: !stopped,
        best_miou: pos.best.map(|b| b.0),
    })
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

#[cfg(test)]
mod tests {
    #[test]
    fn utc_dates() {
        assert_eq!(super::utc(0), "1970-01-01 00:00:00");
        assert_eq!(super::utc(951_782_400), "2000-02-29 00:00:00");
        assert_eq!(super::utc(1_796_980_000), "2026-12-11 09:06:40");
    }
}
