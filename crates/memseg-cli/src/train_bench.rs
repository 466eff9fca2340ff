//! `memseg bench-train`: training throughput (step time, images per second, peak memory) of a
//! registry network with and without memory, on the CPU or a GPU, beside PyTorch running the
//! same steps (tools/reference/train_bench_pytorch.py). The sides take turns in rounds and each
//! ratio is taken within a round, because the machine's speed drifts over minutes.

use crate::bench::{cpu_description, peak_rss, reset_peak_rss};
use crate::peers::{Server, alternate_rounds, median_interval, median_p90, median_range};
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::Args;
use memseg_data::loader::Batch;
use memseg_models::Segmentor;
use memseg_nn::precision::Precision;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{Optimizer, optimizer, train_step};
use rand::{Rng, SeedableRng};
use serde::Serialize;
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
    /// Untimed steps of each variant before the rounds (its peak memory is read over them).
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Timed steps of each side in each round.
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    /// Rounds: in each, every variant of memseg (and of PyTorch with --vs-pytorch) takes its
    /// turn, in reverse order every other round.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// Also time PyTorch's training steps, kept loaded and alternating with memseg's.
    #[arg(long)]
    pub vs_pytorch: bool,
    /// The Python with torch for --vs-pytorch (else $MEMSEG_PYTHON, else python3 on PATH).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Threads for memseg and for PyTorch (default: RAYON_NUM_THREADS, else every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the rows as a JSON array instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Train on Burn's own operations instead of memseg's CPU kernels (convolution, fused batch
    /// norm + activation, resize), to see what the kernels give.
    #[arg(long)]
    pub burn_ops: bool,
    /// memseg's training precision (`train.precision`): `f32`, or mixed `bf16` / `f16`
    /// convolutions (PyTorch's side stays fp32).
    #[arg(long, default_value = "f32", value_parser = parse_precision)]
    pub precision: Precision,
}

fn parse_precision(s: &str) -> std::result::Result<Precision, String> {
    Precision::parse(s).ok_or_else(|| format!("expected one of {}", Precision::NAMES.join(", ")))
}

/// Step times of one variant on one side.
#[derive(Serialize)]
struct StepRow {
    kind: &'static str,
    model: String,
    framework: String,
    device: String,
    /// The host CPU's model and vector extensions.
    cpu: String,
    /// Threads on each side.
    threads: usize,
    batch: usize,
    input: [usize; 2],
    rounds: usize,
    steps_per_round: usize,
    /// Over all timed steps of all rounds.
    median_ms: f64,
    p90_ms: f64,
    images_per_s: f64,
    round_medians_ms: Vec<f64>,
    peak_mb: Option<f64>,
    peak_kind: String,
}

/// memseg's step time over PyTorch's, round by round, for one variant.
#[derive(Serialize)]
struct RatioRow {
    kind: &'static str,
    model: String,
    per_round: Vec<f64>,
    median: f64,
    /// The bootstrap 95% interval of the median over the rounds.
    interval: [f64; 2],
    min: f64,
    max: f64,
}

/// What the memory module adds to a step on one side: the two variants' medians within each
/// round.
#[derive(Serialize)]
struct MemoryCostRow {
    kind: &'static str,
    framework: String,
    per_round_ms: Vec<f64>,
    per_round_percent: Vec<f64>,
    median_ms: f64,
    median_percent: f64,
    /// The bootstrap 95% interval of `median_percent` over the rounds.
    interval_percent: [f64; 2],
    min_percent: f64,
    max_percent: f64,
}

#[derive(Serialize)]
#[serde(untagged)]
enum Row {
    Steps(StepRow),
    Ratio(RatioRow),
    MemoryCost(MemoryCostRow),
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

/// memseg's side of one variant: a model, its optimiser and a batch, ready for timed steps.
struct OurTrainer {
    name: String,
    cfg: Config,
    model: Option<Segmentor>,
    optim: Optimizer,
    batch: Batch,
    device: Device,
    steps: usize,
}

impl OurTrainer {
    fn new(name: &str, a: &TrainBenchArgs, [h, w]: [usize; 2], device: &Device) -> Result<Self> {
        let mut cfg = Config::default();
        cfg.model.name = name.to_string();
        cfg.model.classes = a.classes;
        cfg.model.memory_items = a.classes;
        cfg.train.batch_size = a.batch;
        cfg.train.crop = [h, w];
        cfg.train.precision = a.precision;
        let device = device.clone().autodiff();
        Ok(Self {
            name: name.to_string(),
            model: Some(build_model(&cfg, &device)?),
            optim: optimizer(&cfg),
            batch: random_batch(a.batch, h, w, a.classes),
            cfg,
            device,
            steps: 0,
        })
    }

    /// One training step, waited for; its time in seconds.
    fn step(&mut self) -> Result<f64> {
        let t = Instant::now();
        let model = self.model.take().expect("a model between steps");
        let (model, parts) = train_step(
            model,
            &mut self.optim,
            &self.cfg,
            &self.batch,
            0.01,
            None,
            &self.device,
            &memseg_nn::dist::Group::solo(),
        )
        .with_context(|| format!("{}: training step {}", self.name, self.steps))?;
        self.device
            .sync()
            .map_err(|e| anyhow::anyhow!("{}: device error: {e:?}", self.name))?;
        self.model = Some(model);
        let secs = t.elapsed().as_secs_f64();
        tracing::info!(
            "{}: step {} loss {:.4} in {secs:.2}s",
            self.name,
            self.steps,
            parts.total
        );
        self.steps += 1;
        Ok(secs)
    }
}

/// One side's variant in the rounds.
enum Side {
    Ours(Box<OurTrainer>),
    Torch(Server),
}

struct Runner {
    model: String,
    framework: String,
    side: Side,
    peak: (Option<f64>, String),
    times: Vec<Vec<f64>>,
}

pub fn run(a: TrainBenchArgs) -> Result<()> {
    let [h, w] = crate::commands::parse_hw("--input", &a.input)?;
    if a.batch == 0 || a.iters == 0 || a.rounds == 0 {
        bail!("--batch, --iters and --rounds must be at least 1");
    }
    let base = a.model.strip_suffix("-mem").unwrap_or(&a.model).to_string();
    memseg_models::lookup(&base).map_err(anyhow::Error::msg)?;
    let device = crate::device::parse(&a.device)?;
    crate::bench::use_threads(a.threads)?;
    let threads = rayon::current_num_threads();
    let variants = [(base.clone(), false), (format!("{base}-mem"), true)];
    memseg_nn::set_cpu_kernels(!a.burn_ops);
    let ours_framework = format!(
        "memseg {}{}{}",
        env!("CARGO_PKG_VERSION"),
        if a.burn_ops { " (Burn's ops)" } else { "" },
        match a.precision {
            Precision::F32 => String::new(),
            p => format!(" ({p} convolutions)"),
        }
    );
    let bar = memseg_train::progress::bar((2 * a.warmup.max(1)) as u64, "warm-up steps");
    let mut runners = Vec::new();
    // Each variant by itself first, so that its peak memory is its own; then rebuilt for the
    // rounds (the same weights: the build is seeded).
    for (name, _) in &variants {
        let mut ours = OurTrainer::new(name, &a, [h, w], &device)?;
        reset_peak_rss();
        for _ in 0..a.warmup.max(1) {
            bar.set_message(name.clone());
            ours.step()?;
            bar.inc(1);
        }
        let peak = match device.memory_pool_usage() {
            Some(u) if a.device.trim() != "cpu" => {
                (Some(u.bytes_reserved as f64 / 1e6), "device pool reserved (end)".into())
            }
            _ => (peak_rss().map(|b| b as f64 / 1e6), "peak RSS".into()),
        };
        drop(ours);
        runners.push(Runner {
            model: name.clone(),
            framework: ours_framework.clone(),
            side: Side::Ours(Box::new(OurTrainer::new(name, &a, [h, w], &device)?)),
            peak,
            times: Vec::new(),
        });
    }
    bar.finish_and_clear();
    for r in &mut runners {
        if let Side::Ours(ours) = &mut r.side {
            ours.step()?; // the optimiser's state exists from the first step on
        }
    }
    if a.vs_pytorch {
        for (name, memory) in &variants {
            let args = [
                base.clone(),
                a.batch.to_string(),
                format!("{h}x{w}"),
                a.warmup.to_string(),
                "0".into(),
                a.device.clone(),
                if *memory { "mem" } else { "nomem" }.to_string(),
            ];
            let server = Server::start(&a.python, "train_bench_pytorch.py", &args, threads)?;
            runners.push(Runner {
                model: name.clone(),
                framework: server.ready["framework"].as_str().unwrap_or("pytorch").to_string(),
                side: Side::Torch(server),
                peak: (None, String::new()),
                times: Vec::new(),
            });
        }
    }
    run_rounds(&a, &mut runners)?;
    let rows = rows(&a, [h, w], runners)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    print_tables(&a, [h, w], threads, &rows);
    Ok(())
}

/// `--rounds` rounds of `--iters` steps of every runner, in turn.
fn run_rounds(a: &TrainBenchArgs, runners: &mut [Runner]) -> Result<()> {
    let labels: Vec<String> = runners.iter().map(|r| format!("{} {}", r.model, r.framework)).collect();
    alternate_rounds(
        a.rounds,
        runners.len(),
        "rounds",
        |round, i| format!("round {} {}", round + 1, labels[i]),
        |_, i| {
            let r = &mut runners[i];
            let t = match &mut r.side {
                Side::Ours(ours) => (0..a.iters).map(|_| ours.step()).collect::<Result<Vec<_>>>()?,
                Side::Torch(server) => server.times(&format!("run {}", a.iters), a.iters)?,
            };
            r.times.push(t);
            Ok(())
        },
    )
}

fn rows(a: &TrainBenchArgs, input: [usize; 2], runners: Vec<Runner>) -> Result<Vec<Row>> {
    // memseg's rows and PyTorch's, each a variant without and then with memory.
    let (mut ours, mut torch) = (Vec::new(), Vec::new());
    for r in runners {
        let ((peak_mb, peak_kind), side) = match r.side {
            Side::Torch(server) => {
                let v = server.finish()?;
                (
                    (v["peak_mb"].as_f64(), v["peak_kind"].as_str().unwrap_or("").to_string()),
                    &mut torch,
                )
            }
            Side::Ours(_) => (r.peak, &mut ours),
        };
        let (median, p90) = median_p90(&mut r.times.concat());
        side.push(StepRow {
            kind: "steps",
            model: r.model,
            framework: r.framework,
            device: a.device.clone(),
            cpu: cpu_description(),
            threads: rayon::current_num_threads(),
            batch: a.batch,
            input,
            rounds: a.rounds,
            steps_per_round: a.iters,
            median_ms: median * 1e3,
            p90_ms: p90 * 1e3,
            images_per_s: a.batch as f64 / median,
            round_medians_ms: r.times.iter().map(|t| 1e3 * median_p90(&mut t.clone()).0).collect(),
            peak_mb,
            peak_kind,
        });
    }
    let mut derived = Vec::new();
    for (mine, theirs) in ours.iter().zip(&torch) {
        let per_round: Vec<f64> = mine
            .round_medians_ms
            .iter()
            .zip(&theirs.round_medians_ms)
            .map(|(m, t)| m / t)
            .collect();
        let (median, min, max) = median_range(&per_round);
        derived.push(Row::Ratio(RatioRow {
            kind: "ratio",
            model: mine.model.clone(),
            interval: median_interval(&per_round),
            per_round,
            median,
            min,
            max,
        }));
    }
    for side in [&ours, &torch].into_iter().filter(|side| side.len() == 2) {
        let (no, with) = (&side[0].round_medians_ms, &side[1].round_medians_ms);
        let per_round_ms: Vec<f64> = no.iter().zip(with).map(|(n, w)| w - n).collect();
        let per_round_percent: Vec<f64> = no.iter().zip(with).map(|(n, w)| 100.0 * (w / n - 1.0)).collect();
        let (median_percent, min_percent, max_percent) = median_range(&per_round_percent);
        derived.push(Row::MemoryCost(MemoryCostRow {
            kind: "memory_cost",
            framework: side[0].framework.clone(),
            median_ms: median_range(&per_round_ms).0,
            interval_percent: median_interval(&per_round_percent),
            per_round_ms,
            per_round_percent,
            median_percent,
            min_percent,
            max_percent,
        }));
    }
    Ok(ours.into_iter().chain(torch).map(Row::Steps).chain(derived).collect())
}

fn print_tables(a: &TrainBenchArgs, [h, w]: [usize; 2], threads: usize, rows: &[Row]) {
    println!(
        "training steps on {}, batch {} of 3x{h}x{w}, {threads} threads on {}: {} rounds of {} timed steps per side, in turn",
        a.device,
        a.batch,
        cpu_description(),
        a.rounds,
        a.iters
    );
    println!(
        "{:<40} {:<24} {:>11} {:>9} {:>8} {:>10}",
        "model", "framework", "median (ms)", "p90 (ms)", "img/s", "peak (MB)"
    );
    for row in rows {
        match row {
            Row::Steps(r) => println!(
                "{:<40} {:<24} {:>11.1} {:>9.1} {:>8.2} {:>10}",
                r.model,
                r.framework,
                r.median_ms,
                r.p90_ms,
                r.images_per_s,
                r.peak_mb.map(|v| format!("{v:.0}")).unwrap_or_else(|| "-".into()),
            ),
            Row::Ratio(r) => println!(
                "{}: memseg / PyTorch step time {:.2}x, median of {} rounds (95% interval {:.2}-{:.2}x; range {:.2}-{:.2}x)",
                r.model,
                r.median,
                r.per_round.len(),
                r.interval[0],
                r.interval[1],
                r.min,
                r.max
            ),
            Row::MemoryCost(r) => println!(
                "{}: memory adds {:+.1} ms ({:+.1}%) per step, median of the rounds' differences (95% interval {:+.1}% to {:+.1}%; range {:+.1}% to {:+.1}%)",
                r.framework,
                r.median_ms,
                r.median_percent,
                r.interval_percent[0],
                r.interval_percent[1],
                r.min_percent,
                r.max_percent
            ),
        }
    }
}
