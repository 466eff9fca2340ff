//! `memseg runs`: the run folders under a directory, with their state and best validation mIoU.

use crate::checkpoint::{self, BEST_DIR, FINAL_DIR};
use crate::plot::METRICS_FILE;
use serde::Serialize;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub model: String,
    /// `finished`, `stopped` (resumable) or `no checkpoint`.
    pub status: String,
    pub epoch: usize,
    pub epochs: usize,
    pub iteration: usize,
    pub best_miou: Option<f64>,
    pub best_iteration: Option<usize>,
    pub last_loss: Option<f64>,
}

/// A folder is a run folder when it holds the resolved `config.toml` the trainer writes.
fn is_run(dir: &Path) -> bool {
    dir.join("config.toml").exists() && (dir.join(METRICS_FILE).exists() || dir.join(FINAL_DIR).exists())
}

/// The loss of the last line of a metrics file, reading only its tail.
fn last_loss(path: &Path) -> Option<f64> {
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(4096))).ok()?;
    let mut tail = String::new();
    f.read_to_string(&mut tail).ok()?;
    let line = tail.lines().rev().find(|l| l.starts_with('{'))?;
    serde_json::from_str::<serde_json::Value>(line).ok()?["loss"].as_f64()
}

fn summarize(dir: &Path) -> RunSummary {
    let final_meta = checkpoint::load_meta(&dir.join(FINAL_DIR)).ok();
    let state_meta = checkpoint::states(dir)
        .pop()
        .and_then(|(_, d)| checkpoint::load_meta(&d).ok());
    let best_meta = checkpoint::load_meta(&dir.join(BEST_DIR)).ok();
    let cfg = crate::Config::load_resolved(&dir.join("config.toml")).ok();
    let meta = final_meta.as_ref().or(state_meta.as_ref());
    let status = match (&final_meta, &state_meta) {
        (Some(_), _) => "finished",
        (None, Some(_)) => "stopped",
        _ => "no checkpoint",
    };
    RunSummary {
        dir: dir.to_path_buf(),
        model: cfg.as_ref().map(|c| c.model.name.clone()).unwrap_or_else(|| "?".into()),
        status: status.into(),
        epoch: meta.map(|m| m.epoch).unwrap_or(0),
        epochs: cfg.as_ref().map(|c| c.train.epochs).unwrap_or(0),
        iteration: meta.map(|m| m.iteration).unwrap_or(0),
        best_miou: meta
            .and_then(|m| m.best_miou)
            .or(best_meta.as_ref().and_then(|m| m.best_miou)),
        best_iteration: meta
            .and_then(|m| m.best_iteration)
            .or(best_meta.as_ref().and_then(|m| m.best_iteration)),
        last_loss: last_loss(&dir.join(METRICS_FILE)),
    }
}

/// The run folders at or under `root` (down to `depth` levels), sorted by path.
pub fn list_runs(root: &Path, depth: usize) -> Vec<RunSummary> {
    let mut out = Vec::new();
    let mut stack = vec![(root.to_path_buf(), 0)];
    while let Some((dir, d)) = stack.pop() {
        if is_run(&dir) {
            out.push(summarize(&dir));
            continue;
        }
        if d < depth
            && let Ok(entries) = std::fs::read_dir(&dir)
        {
            for e in entries.flatten() {
                if e.path().is_dir() {
                    stack.push((e.path(), d + 1));
                }
            }
        }
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    out
}
