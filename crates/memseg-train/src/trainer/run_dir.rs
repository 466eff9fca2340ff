//! The run folder's lifecycle: whether a run may start or resume there, the preflight checks,
//! clearing a forced start, and cutting the logs back to a resumed checkpoint.

use super::TrainOptions;
use super::run_log::RUN_LOG_FILE;
use crate::checkpoint::{self, BEST_DIR, FINAL_DIR, STATES_DIR};
use crate::config::Config;
use crate::plot::{METRICS_FILE, VALIDATION_FILE};
use anyhow::{Context, Result, bail};
use memseg_data::io::atomic_write;
use std::path::{Path, PathBuf};

/// Free bytes on the file system holding `path`.
#[cfg(unix)]
fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs is a plain C struct of integers, for which all zeroes is a valid value.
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

/// The training state to resume from (`--resume`: the newest, which must be of the same
/// configuration and unfinished), or `None` for a fresh start, which a folder holding results
/// allows only with `--force`.
pub(super) fn resume_point(cfg: &Config, run_dir: &Path, opts: &TrainOptions) -> Result<Option<PathBuf>> {
    if !opts.resume {
        let has_results = [FINAL_DIR, STATES_DIR, BEST_DIR, METRICS_FILE]
            .iter()
            .any(|p| run_dir.join(p).exists());
        if has_results && !opts.force {
            bail!(
                "{}: run folder already holds results; pass --force to overwrite it, or --resume to continue it",
                run_dir.display()
            );
        }
        return Ok(None);
    }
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
    Ok(Some(dir))
}

/// A fresh start: with `force`, removes what an earlier run left (checkpoints, logs, events);
/// then writes the run's `config.toml`.
pub(super) fn start_fresh(run_dir: &Path, cfg: &Config, force: bool) -> Result<()> {
    if force {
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
    std::fs::remove_file(run_dir.join(RUN_LOG_FILE)).ok();
    atomic_write(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())
}

/// A resume at `iteration` (`batch_in_epoch` into its epoch) drops the log lines that came
/// after its checkpoint.
pub(super) fn truncate_logs(run_dir: &Path, iteration: usize, batch_in_epoch: usize) -> Result<()> {
    truncate_jsonl(&run_dir.join(METRICS_FILE), iteration)?;
    // A validation at the checkpoint's iteration came before it only at an epoch end.
    let val_limit = iteration + usize::from(batch_in_epoch == 0);
    truncate_jsonl(&run_dir.join(VALIDATION_FILE), val_limit)
}

/// Keeps the JSONL lines whose `iteration` is below `limit`, atomically.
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

/// Opens `path` for appending, creating it.
pub(super) fn append(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("{}: cannot write", path.display()))
}
