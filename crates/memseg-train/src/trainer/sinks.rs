//! Where a run's metrics go: one trait, one sink per destination (the console, `metrics.jsonl`
//! and `validation.jsonl`, TensorBoard events, the curve pictures). Rank 0 alone writes files.

use super::run_dir::append;
use crate::plot::{self, METRICS_FILE, VALIDATION_FILE};
use crate::step::StepLog;
use crate::tensorboard::EventWriter;
use crate::validate::Validation;
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A destination of a run's metrics: every step, every validation, and the end of the run.
pub(super) trait MetricsSink {
    fn step(&mut self, entry: &StepLog) -> Result<()>;

    fn validation(&mut self, _v: &Validation) -> Result<()> {
        Ok(())
    }

    /// The run stopped or finished: flush what is buffered.
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The sinks of one rank's run: the console for every rank (silent but for rank 0), the files
/// for rank 0.
pub(super) fn for_run(run_dir: &Path, lead: bool, console: Console) -> Result<Vec<Box<dyn MetricsSink>>> {
    let mut sinks: Vec<Box<dyn MetricsSink>> = vec![Box::new(console)];
    if lead {
        sinks.push(Box::new(Jsonl {
            metrics: append(&run_dir.join(METRICS_FILE))?,
            validation: run_dir.join(VALIDATION_FILE),
        }));
        sinks.push(Box::new(TensorBoard(EventWriter::create(run_dir)?)));
        // After the JSONL sink, whose files it draws.
        sinks.push(Box::new(Curves(run_dir.to_path_buf())));
    }
    Ok(sinks)
}

/// The progress bar and, on rank 0, a tracing line every `log_every` iterations.
pub(super) struct Console {
    pub bar: ProgressBar,
    pub lead: bool,
    pub total: usize,
    pub log_every: usize,
    pub batch_size: usize,
    pub started: Instant,
    pub steps: usize,
}

impl MetricsSink for Console {
    fn step(&mut self, e: &StepLog) -> Result<()> {
        self.steps += 1;
        let rate = (self.steps * self.batch_size) as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        if self.lead && e.iteration.is_multiple_of(self.log_every.max(1)) {
            tracing::info!(
                "epoch {} iter {}/{} lr {:.5} loss {:.4} (main {:.4} aux {:.4} triplet {:.4}) step {:.2}s data-wait {:.3}s, {rate:.1} img/s",
                e.epoch,
                e.iteration,
                self.total,
                e.lr,
                e.loss,
                e.main,
                e.aux,
                e.triplet,
                e.step_s,
                e.data_wait_s
            );
        }
        self.bar.set_message(format!(
            "loss {:.3} (ce {:.3} aux {:.3} trip {:.3}) lr {:.4} {rate:.1} img/s",
            e.loss, e.main, e.aux, e.triplet, e.lr
        ));
        self.bar.inc(1);
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        self.bar.finish_and_clear();
        Ok(())
    }
}

/// `metrics.jsonl` (a line per iteration) and `validation.jsonl` (a line per validation).
struct Jsonl {
    metrics: std::fs::File,
    validation: PathBuf,
}

impl MetricsSink for Jsonl {
    fn step(&mut self, entry: &StepLog) -> Result<()> {
        writeln!(self.metrics, "{}", serde_json::to_string(entry)?).context("writing metrics.jsonl")
    }

    fn validation(&mut self, v: &Validation) -> Result<()> {
        writeln!(append(&self.validation)?, "{}", serde_json::to_string(v)?).context("writing validation.jsonl")
    }

    fn finish(&mut self) -> Result<()> {
        self.metrics.flush().ok();
        Ok(())
    }
}

/// TensorBoard scalars: the losses, rate and timings per step, the scores and the memory's
/// item statistics per validation.
struct TensorBoard(EventWriter);

impl MetricsSink for TensorBoard {
    fn step(&mut self, e: &StepLog) -> Result<()> {
        let mut scalars = vec![
            ("loss/total", e.loss as f32),
            ("loss/main", e.main as f32),
            ("loss/aux", e.aux as f32),
            ("loss/triplet", e.triplet as f32),
            ("loss/compact", e.compact as f32),
            ("lr", e.lr as f32),
            ("time/step_s", e.step_s as f32),
            ("time/data_wait_s", e.data_wait_s as f32),
        ];
        if let Some(scale) = e.loss_scale {
            scalars.push(("loss_scale", scale as f32));
        }
        self.0.scalars(e.iteration, &scalars)
    }

    fn validation(&mut self, v: &Validation) -> Result<()> {
        let mut scalars = vec![
            ("val/miou", v.miou as f32),
            ("val/macc", v.macc as f32),
            ("val/aacc", v.aacc as f32),
        ];
        if let (Some(sim), Some(p)) = (v.item_similarity, &v.item_positions) {
            scalars.push(("memory/item_similarity", sim as f32));
            scalars.push(("memory/items_addressed", p.iter().filter(|&&n| n > 0).count() as f32));
        }
        self.0.scalars(v.iteration, &scalars)?;
        self.0.flush()
    }

    fn finish(&mut self) -> Result<()> {
        self.0.flush()
    }
}

/// `loss.png`, `lr.png` and `miou.png` (with SVG twins), redrawn at every validation and at the
/// end. A picture that cannot be drawn does not stop training.
struct Curves(PathBuf);

impl MetricsSink for Curves {
    fn step(&mut self, _entry: &StepLog) -> Result<()> {
        Ok(())
    }

    fn validation(&mut self, _v: &Validation) -> Result<()> {
        plot::training_curves(&self.0).ok();
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        plot::training_curves(&self.0).ok();
        Ok(())
    }
}
