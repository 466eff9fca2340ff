//! `memseg bench-train`: training throughput (images per second, step time, peak memory) of a
//! registry network with and without memory, on the CPU or a GPU, beside PyTorch running the
//! same steps (tools/reference/train_bench_pytorch.py) in the same run.

use crate::bench::{peak_rss, reset_peak_rss, run_pytorch};
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::Args;
use memseg_data::loader::Batch;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{optimizer, train_step};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct TrainBenchArgs {
    /// Registry model (without `-mem`: both variants are measured).
    #[arg(long, default_value = "resnet18-os16-deeplabv3")]
    pub model: String,
    /// Images per step.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Crop HxW.
    #[arg(long, default_value = "512x512")]
    pub input: String,
    /// `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// Also time PyTorch's training steps in the same run (`--python`, else $MEMSEG_PYTHON,
    /// else /work/venv/bin/python).
    #[arg(long)]
    pub vs_pytorch: bool,
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// A batch of normal-ish images and uniform labels with a grid of ignored pixels.
fn random_batch(b: usize, h: usize, w: usize, classes: usize) -> Batch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let images = (0..b * 3 * h * w).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    let labels = (0..b * h * w)
        .map(|i| {
            if (i / w).is_multiple_of(7) && i.is_multiple_of(5) {
                255
            } else {
                rng.random_range(0..classes) as u8
            }
        })
        .collect();
    Batch {
        batch: b,
        height: h,
        width: w,
        images,
        labels,
        indices: (0..b).collect(),
    }
}

fn measure(name: &str, a: &TrainBenchArgs, [h, w]: [usize; 2], device: &Device) -> Result<serde_json::Value> {
    let mut cfg = Config::default();
    cfg.model.name = name.to_string();
    cfg.model.classes = a.classes;
    cfg.model.memory_items = a.classes;
    cfg.train.batch_size = a.batch;
    cfg.train.crop = [h, w];
    let device = device.clone().autodiff();
    let mut model = Some(build_model(&cfg, &device)?);
    let mut optim = optimizer(&cfg);
    let batch = random_batch(a.batch, h, w, a.classes);
    reset_peak_rss();
    let mut times = Vec::new();
    for i in 0..a.warmup + a.iters {
        let t = Instant::now();
        let (m, parts) = train_step(
            model.take().expect("model"),
            &mut optim,
            &cfg,
            &batch,
            0.01,
            None,
            &device,
        )
        .with_context(|| format!("{name}: training step {i}"))?;
        device
            .sync()
            .map_err(|e| anyhow::anyhow!("{name}: device error: {e:?}"))?;
        model = Some(m);
        if i >= a.warmup {
            times.push(t.elapsed().as_secs_f64());
        }
        tracing::info!(
            "{name}: step {i} loss {:.4} in {:.2}s",
            parts[0],
            t.elapsed().as_secs_f64()
        );
    }
    times.sort_by(|p, q| p.total_cmp(q));
    let median = times[times.len() / 2];
    let p90 = times[((times.len() as f64 * 0.9).ceil() as usize).min(times.len()) - 1];
    let (peak, kind) = match device.memory_pool_usage() {
        Some(u) if a.device.trim() != "cpu" => (Some(u.bytes_reserved as f64 / 1e6), "device pool reserved (end)"),
        _ => (peak_rss().map(|b| b as f64 / 1e6), "peak RSS"),
    };
    Ok(serde_json::json!({
        "model": name, "framework": "memseg (Burn)", "device": a.device, "batch": a.batch,
        "median_ms": median * 1e3, "p90_ms": p90 * 1e3, "images_per_s": a.batch as f64 / median,
        "peak_mb": peak, "peak_kind": kind,
    }))
}

pub fn run(a: TrainBenchArgs) -> Result<()> {
    let [h, w] = crate::commands::parse_hw("--input", &a.input)?;
    if a.batch == 0 || a.iters == 0 {
        bail!("--batch and --iters must be at least 1");
    }
    let base = a.model.strip_suffix("-mem").unwrap_or(&a.model).to_string();
    memseg_models::lookup(&base).map_err(anyhow::Error::msg)?;
    let device = crate::device::parse(&a.device)?;
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for (name, memory) in [(base.clone(), false), (format!("{base}-mem"), true)] {
        rows.push(measure(&name, &a, [h, w], &device)?);
        if a.vs_pytorch {
            let args = [
                base.clone(),
                a.batch.to_string(),
                format!("{h}x{w}"),
                a.warmup.to_string(),
                a.iters.to_string(),
                a.device.clone(),
                if memory { "mem" } else { "nomem" }.to_string(),
            ];
            rows.push(run_pytorch(&a.python, "train_bench_pytorch.py", &args, threads)?);
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "training steps on {}, batch {} of 3x{h}x{w}, {} warm-up + {} timed steps, {threads} CPU threads",
        a.device, a.batch, a.warmup, a.iters
    );
    println!(
        "{:<34} {:<22} {:>11} {:>9} {:>8} {:>10}",
        "model", "framework", "median (ms)", "p90 (ms)", "img/s", "peak (MB)"
    );
    for r in &rows {
        println!(
            "{:<34} {:<22} {:>11.1} {:>9.1} {:>8.2} {:>10}",
            r["model"].as_str().unwrap_or("?"),
            r["framework"].as_str().unwrap_or("?"),
            r["median_ms"].as_f64().unwrap_or(f64::NAN),
            r["p90_ms"].as_f64().unwrap_or(f64::NAN),
            r["images_per_s"].as_f64().unwrap_or(f64::NAN),
            r["peak_mb"]
                .as_f64()
                .map(|v| format!("{v:.0}"))
                .unwrap_or_else(|| "-".into()),
        );
    }
    for pair in rows.chunks(2).filter(|p| p.len() == 2 && a.vs_pytorch) {
        if let (Some(ours), Some(theirs)) = (pair[0]["median_ms"].as_f64(), pair[1]["median_ms"].as_f64()) {
            println!(
                "{}: memseg / PyTorch step time {:.2}x",
                pair[0]["model"].as_str().unwrap_or("?"),
                ours / theirs
            );
        }
    }
    Ok(())
}
