//! `memseg bench`: inference latency, frames per second and peak memory of Burn and the fast
//! runtime, with PyTorch timed beside them (tools/reference/bench_pytorch.py), and the peak-RSS
//! helpers the training benchmark shares.

use crate::pytorch::{Server, median_p90};
use anyhow::{Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use memseg_models::{BuildOptions, Segmentor, lookup};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct BenchArgs {
    /// Registry model (without `-mem`: both variants are measured).
    #[arg(long, default_value = "resnet18-os16-deeplabv3")]
    pub model: String,
    /// Input HxW.
    #[arg(long, default_value = "688x512")]
    pub input: String,
    /// `burn` (Burn Flex), `fast` (memseg's runtime) or `both`.
    #[arg(long, default_value = "both")]
    pub engine: String,
    /// `cpu` or `cuda[:N]` (Burn's CUDA backend, a build with `--features cuda`; Burn engine only).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Also time PyTorch (tools/reference/bench_pytorch.py, fp32 NCHW and channels_last, bf16
    /// autocast) in the same run, with `--python` (else $MEMSEG_PYTHON, else python3 on PATH):
    /// in `--rounds` rounds of `--iters` forwards, memseg's and PyTorch's in turn.
    #[arg(long)]
    pub vs_pytorch: bool,
    /// With --vs-pytorch: rounds of interleaved timing. The machine's speed can drift over
    /// minutes; alternating the two sides gives each the same conditions, and the ratio is
    /// taken per round.
    #[arg(long, default_value_t = 15)]
    pub rounds: usize,
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, default_value_t = 7)]
    pub iters: usize,
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    #[arg(long)]
    pub json: bool,
}

/// The CPU's model and the vector extensions the kernels dispatch on, e.g. "AMD EPYC (AVX2, FMA;
/// no AVX-512)", for benchmark reports: figures from different CPUs are not comparable.
pub(crate) fn cpu_description() -> String {
    static DESCRIPTION: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DESCRIPTION.get_or_init(read_cpu_description).clone()
}

fn read_cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let flags: Vec<String> = field("flags")
        .unwrap_or_default()
        .split_whitespace()
        .map(str::to_string)
        .collect();
    let has = |f: &str| flags.iter().any(|x| x == f);
    let mut isa: Vec<&str> = [("avx512f", "AVX-512"), ("avx2", "AVX2"), ("fma", "FMA")]
        .into_iter()
        .filter(|(flag, _)| has(flag))
        .map(|(_, name)| name)
        .collect();
    if flags.is_empty() {
        return model;
    }
    if !has("avx512f") {
        isa.push("no AVX-512");
    }
    format!("{model} ({})", isa.join(", ").replacen(", no", "; no", 1))
}

/// Peak resident set size of this process so far, in bytes (Linux).
pub(crate) fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kb| kb * 1024)
}

/// Resets the peak so that each variant's peak is its own (Linux: "5" to clear_refs).
pub(crate) fn reset_peak_rss() {
    // The runtime keeps freed blocks in the heap between forwards; hand what the previous
    // model freed back to the kernel first, so the peak is this model's own.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free heap memory.
    unsafe {
        libc::malloc_trim(0);
    }
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The times of `iters` runs (seconds), after `warmup` untimed ones.
fn timed_runs(warmup: usize, iters: usize, mut run: impl FnMut()) -> Vec<f64> {
    for _ in 0..warmup {
        run();
    }
    (0..iters)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

fn timings(warmup: usize, iters: usize, run: impl FnMut()) -> (f64, f64) {
    median_p90(&mut timed_runs(warmup, iters, run))
}

/// One side of the interleaved comparison: memseg's forwards run here, PyTorch's in a server.
enum Runner<'a> {
    Ours(Box<dyn FnMut() + 'a>),
    Torch(Server),
}

/// PyTorch's modes, timed in this order ahead of memseg's variants.
const MODES: [&str; 3] = ["nchw", "channels_last", "bf16"];

/// Latency of one variant on one engine: timed alone (`kind` "alone") or in the rounds
/// ("interleaved").
#[derive(Clone, Debug, Serialize)]
struct LatencyRow {
    kind: &'static str,
    model: String,
    engine: String,
    input: [usize; 2],
    iterations: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    warmup: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rounds: Option<usize>,
    median_ms: f64,
    p90_ms: f64,
    fps: f64,
    peak_rss_mb: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gmacs: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    round_medians_ms: Option<Vec<f64>>,
    threads: usize,
    /// The host CPU's model and vector extensions.
    cpu: String,
}

/// One of our engines' round medians over a PyTorch reference's, round by round.
#[derive(Clone, Debug, Serialize)]
struct RatioRow {
    kind: &'static str,
    model: String,
    engine: String,
    against: &'static str,
    per_round: Vec<f64>,
    median: f64,
}

/// What the memory module adds on one engine, from the two variants' round medians.
#[derive(Clone, Debug, Serialize)]
struct MemoryCostRow {
    kind: &'static str,
    model: String,
    engine: String,
    per_round_ms: Vec<f64>,
    median_ms: f64,
    median_percent: f64,
}

#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
enum Row {
    Latency(LatencyRow),
    Ratio(RatioRow),
    MemoryCost(MemoryCostRow),
}

impl Row {
    fn latency(&self, kind: &str) -> Option<&LatencyRow> {
        match self {
            Row::Latency(r) if r.kind == kind => Some(r),
            _ => None,
        }
    }
}

/// One timed variant in the rounds, its times per round (seconds).
struct Turn<'a> {
    model: String,
    engine: String,
    runner: Runner<'a>,
    times: Vec<Vec<f64>>,
}

impl Turn<'_> {
    fn round_medians(&self) -> Vec<f64> {
        self.times.iter().map(|t| median_p90(&mut t.clone()).0).collect()
    }
}

/// What every timed variant is built from.
struct Setup<'a> {
    a: &'a BenchArgs,
    hw: (usize, usize),
    device: Device,
    /// The network without and with memory.
    names: [String; 2],
    engines: Vec<&'static str>,
}

impl Setup<'_> {
    fn model(&self, name: &str) -> Result<Segmentor> {
        let (spec, _) = lookup(name).map_err(anyhow::Error::msg)?;
        Ok(Segmentor::new(spec, &BuildOptions::new(self.a.classes), &self.device).valid())
    }

    fn input(&self) -> Tensor<4> {
        let (h, w) = self.hw;
        Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &self.device)
    }

    fn fast_input(&self, x: Tensor<4>) -> memseg_runtime::Feat {
        let (h, w) = self.hw;
        let v = x.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 input");
        memseg_runtime::Feat::from_nchw(1, 3, h, w, &v)
    }
}

pub fn bench(a: BenchArgs) -> Result<()> {
    let [h, w] = crate::commands::parse_hw("--input", &a.input)?;
    let cpu = a.device.trim() == "cpu";
    let engines: Vec<&'static str> = match (a.engine.as_str(), cpu) {
        ("both", true) => vec!["burn", "fast"],
        ("both", false) | ("burn", _) => vec!["burn"],
        ("fast", true) => vec!["fast"],
        ("fast", false) => bail!(
            "--engine fast is memseg's CPU runtime; with --device {} use --engine burn",
            a.device
        ),
        (other, _) => bail!("--engine {other}: expected burn, fast or both"),
    };
    if a.iters == 0 || (a.vs_pytorch && a.rounds == 0) {
        bail!("--iters and --rounds must be at least 1");
    }
    let base = a.model.strip_suffix("-mem").unwrap_or(&a.model).to_string();
    let s = Setup {
        a: &a,
        hw: (h, w),
        device: crate::device::parse(&a.device)?,
        names: [base.clone(), format!("{base}-mem")],
        engines,
    };
    let mut rows = Vec::new();
    let threads = rayon::current_num_threads();
    // Alone: each variant by itself, so that its peak RSS is its own.
    for name in &s.names {
        for &engine in &s.engines {
            let model = s.model(name)?;
            let gmacs = model.cost([h, w]).total() as f64 / 1e9;
            let x = s.input();
            let (median, p90) = if engine == "burn" {
                reset_peak_rss();
                timings(a.warmup, a.iters, || {
                    let _ = model.forward(x.clone()).into_data(); // wait for the result
                })
            } else {
                let fast = memseg_runtime::FastModel::compile(&model);
                let input = s.fast_input(x);
                drop(model);
                reset_peak_rss();
                let t = timings(a.warmup, a.iters, || {
                    let _ = fast.predict(&input);
                });
                let report = memseg_runtime::profile::take_report();
                let runs = (a.warmup + a.iters) as f64;
                for (kind, secs, calls) in report {
                    eprintln!(
                        "  {name} fast: {kind:<28} {:>8.1} ms/forward ({} calls)",
                        1e3 * secs / runs,
                        calls as f64 / runs
                    );
                }
                t
            };
            rows.push(Row::Latency(LatencyRow {
                kind: "alone",
                model: name.clone(),
                engine: engine.to_string(),
                input: [h, w],
                iterations: a.iters,
                warmup: Some(a.warmup),
                rounds: None,
                median_ms: median * 1e3,
                p90_ms: p90 * 1e3,
                fps: 1.0 / median,
                peak_rss_mb: peak_rss().map(|b| b as f64 / 1e6),
                gmacs: Some(gmacs),
                round_medians_ms: None,
                threads,
                cpu: cpu_description(),
            }));
        }
    }
    if a.vs_pytorch {
        rows.extend(interleaved(&s, &rows, threads)?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    print_tables(&s, &rows, threads);
    Ok(())
}

/// Rounds of `--iters` forwards of every variant of ours and of PyTorch in each mode, in turn
/// (the order reversed every other round); rows of pooled timings, and per engine and variant
/// the ratio to PyTorch's best fp32 layout, round by round.
fn interleaved(s: &Setup, alone: &[Row], threads: usize) -> Result<Vec<Row>> {
    let (a, names, engines, (h, w)) = (s.a, &s.names, &s.engines, s.hw);
    let mut turns: Vec<Turn> = Vec::new();
    for mode in MODES {
        let args = [
            names[0].clone(),
            format!("{h}x{w}"),
            a.warmup.to_string(),
            a.iters.to_string(),
            mode.into(),
        ];
        let server = Server::start(&a.python, "bench_pytorch.py", &args, threads)?;
        turns.push(Turn {
            model: names[0].clone(),
            engine: format!("pytorch {mode}"),
            runner: Runner::Torch(server),
            times: Vec::new(),
        });
    }
    for name in names {
        for &engine in engines {
            let model = s.model(name)?;
            let x = s.input();
            let mut run: Box<dyn FnMut()> = if engine == "burn" {
                Box::new(move || {
                    let _ = model.forward(x.clone()).into_data();
                })
            } else {
                let fast = memseg_runtime::FastModel::compile(&model);
                let feat = s.fast_input(x);
                Box::new(move || {
                    let _ = fast.predict(&feat);
                })
            };
            timed_runs(a.warmup, 0, &mut run);
            turns.push(Turn {
                model: name.clone(),
                engine: engine.to_string(),
                runner: Runner::Ours(run),
                times: Vec::new(),
            });
        }
    }
    let bar = memseg_train::progress::bar((a.rounds * turns.len()) as u64, "interleaved rounds");
    for round in 0..a.rounds {
        let mut order: Vec<usize> = (0..turns.len()).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for i in order {
            let turn = &mut turns[i];
            bar.set_message(format!("{} {}", turn.model, turn.engine));
            // Let the other side's threads go idle first (OpenMP spins a while after a loop).
            std::thread::sleep(std::time::Duration::from_millis(100));
            // Each turn starts with one untimed forward, on both sides: the caches and the
            // threads are cold after the other side's turn.
            let t = match &mut turn.runner {
                Runner::Ours(run) => timed_runs(1, a.iters, run),
                Runner::Torch(server) => server.times(&format!("run {} 1", a.iters), a.iters)?,
            };
            turn.times.push(t);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let medians_of = |model: &str, engine: &str| -> Vec<f64> {
        turns
            .iter()
            .find(|t| t.model == model && t.engine == engine)
            .map(Turn::round_medians)
            .expect("every variant took its turns")
    };
    // Per round: ours over the faster of PyTorch's two fp32 layouts, and over its bf16.
    let (nchw, channels_last) = (
        medians_of(&names[0], "pytorch nchw"),
        medians_of(&names[0], "pytorch channels_last"),
    );
    let fp32_best: Vec<f64> = nchw.iter().zip(&channels_last).map(|(p, q)| p.min(*q)).collect();
    let bf16 = medians_of(&names[0], "pytorch bf16");
    let mut derived = Vec::new();
    for name in names {
        for &engine in engines {
            let medians = medians_of(name, engine);
            for (against, reference) in [("pytorch fp32 best", &fp32_best), ("pytorch bf16", &bf16)] {
                let per_round: Vec<f64> = medians.iter().zip(reference).map(|(m, r)| m / r).collect();
                let (median, _) = median_p90(&mut per_round.clone());
                derived.push(Row::Ratio(RatioRow {
                    kind: "ratio",
                    model: name.clone(),
                    engine: engine.to_string(),
                    against,
                    per_round,
                    median,
                }));
            }
        }
    }
    // What the memory module adds, per round: the two variants ran seconds apart there, where
    // the alone pass timed them a whole variant apart.
    for &engine in engines {
        let (base, mem) = (medians_of(&names[0], engine), medians_of(&names[1], engine));
        let per_round_ms: Vec<f64> = base.iter().zip(&mem).map(|(b, m)| 1e3 * (m - b)).collect();
        let mut per_round_pct: Vec<f64> = base.iter().zip(&mem).map(|(b, m)| 100.0 * (m / b - 1.0)).collect();
        derived.push(Row::MemoryCost(MemoryCostRow {
            kind: "memory_cost",
            model: names[1].clone(),
            engine: engine.to_string(),
            median_ms: median_p90(&mut per_round_ms.clone()).0,
            per_round_ms,
            median_percent: median_p90(&mut per_round_pct).0,
        }));
    }
    let mut out = Vec::new();
    for turn in turns {
        let round_medians = turn.round_medians();
        let (median, p90) = median_p90(&mut turn.times.concat());
        let peak_rss_mb = match turn.runner {
            Runner::Torch(server) => server.finish()?["peak_rss_mb"].as_f64(),
            Runner::Ours(_) => alone
                .iter()
                .filter_map(|r| r.latency("alone"))
                .find(|r| r.model == turn.model && r.engine == turn.engine)
                .and_then(|r| r.peak_rss_mb),
        };
        out.push(Row::Latency(LatencyRow {
            kind: "interleaved",
            model: turn.model,
            engine: turn.engine,
            input: [h, w],
            iterations: a.iters,
            warmup: None,
            rounds: Some(a.rounds),
            median_ms: median * 1e3,
            p90_ms: p90 * 1e3,
            fps: 1.0 / median,
            peak_rss_mb,
            gmacs: None,
            round_medians_ms: Some(round_medians.iter().map(|t| t * 1e3).collect()),
            threads,
            cpu: cpu_description(),
        }));
    }
    out.extend(derived);
    Ok(out)
}

fn print_tables(s: &Setup, rows: &[Row], threads: usize) {
    let (a, base, (h, w)) = (s.a, &s.names[0], s.hw);
    let table = |kind: &str| {
        println!(
            "{:<34} {:<22} {:>11} {:>9} {:>7} {:>14}",
            "model", "engine", "median (ms)", "p90 (ms)", "fps", "peak RSS (MB)"
        );
        for r in rows.iter().filter_map(|r| r.latency(kind)) {
            println!(
                "{:<34} {:<22} {:>11.1} {:>9.1} {:>7.2} {:>14}",
                r.model,
                r.engine,
                r.median_ms,
                r.p90_ms,
                1e3 / r.median_ms,
                r.peak_rss_mb.map(|v| format!("{v:.0}")).unwrap_or_else(|| "-".into()),
            );
        }
    };
    println!(
        "{}, batch 1, 3x{h}x{w}, {} warm-up + {} timed forwards, {threads} threads",
        cpu_description(),
        a.warmup,
        a.iters
    );
    table("alone");
    let find = |model: &str, engine: &str| {
        rows.iter()
            .filter_map(|r| r.latency("alone"))
            .find(|r| r.model == model && r.engine == engine)
            .map(|r| r.median_ms)
    };
    for &engine in &s.engines {
        if let (Some(t0), Some(t1)) = (find(base, engine), find(&s.names[1], engine)) {
            println!(
                "{engine}: memory adds {:+.1} ms ({:+.1}%) to the median latency (timed apart)",
                t1 - t0,
                100.0 * (t1 - t0) / t0
            );
        }
    }
    if !a.vs_pytorch {
        return;
    }
    println!(
        "\nInterleaved with PyTorch ({base}, no memory): {} rounds of {} forwards each, in turn",
        a.rounds, a.iters
    );
    table("interleaved");
    for r in rows {
        match r {
            Row::MemoryCost(r) => println!(
                "{}: memory adds {:+.1} ms ({:+.1}%), median of the rounds' differences",
                r.engine, r.median_ms, r.median_percent
            ),
            Row::Ratio(r) => {
                let per_round: Vec<String> = r.per_round.iter().map(|x| format!("{x:.2}")).collect();
                println!(
                    "{} {} / {}: {:.2}x (median of rounds: {})",
                    r.model,
                    r.engine,
                    r.against,
                    r.median,
                    per_round.join(" ")
                );
            }
            Row::Latency(_) => {}
        }
    }
}
