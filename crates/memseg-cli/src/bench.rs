//! `memseg bench`: inference latency, frames per second and peak memory of Burn and the fast
//! runtime, with peers timed beside them in alternating rounds (PyTorch eager through
//! tools/reference/bench_pytorch.py; ONNX Runtime and OpenVINO on memseg's ONNX export through
//! tools/reference/bench_onnx.py), and the peak-RSS helpers the training benchmark shares.

use crate::peers::{Server, alternate_rounds, median_interval, median_p90, median_range};
use anyhow::{Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_runtime::onnx::{OnnxOptions, OnnxOutput};
use memseg_runtime::{FastModel, Int8Layers, WinogradPolicy};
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
    /// `burn` (Burn Flex), `fast` (memseg's runtime), `int8` (the runtime quantised, calibrated
    /// on the benchmark's input) or `both` (burn and fast); a comma-separated list for several.
    #[arg(long, default_value = "both")]
    pub engine: String,
    /// `cpu` or `cuda[:N]` (Burn's CUDA backend, a build with `--features cuda`; Burn engine only).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Also time PyTorch (tools/reference/bench_pytorch.py, fp32 NCHW and channels_last, bf16
    /// autocast) in the same run: the same as `--vs pytorch`.
    #[arg(long)]
    pub vs_pytorch: bool,
    /// Peers timed in the same run, comma-separated: `pytorch` (the networks in PyTorch eager),
    /// `onnxruntime` and `openvino` (tools/reference/bench_onnx.py running the ONNX file memseg
    /// exports for each variant: fp32, batch 1, the uint8 mask as output). They run with
    /// `--python` (else $MEMSEG_PYTHON, else python3 on PATH), in `--rounds` rounds of `--iters`
    /// forwards, memseg's and each peer's in turn.
    #[arg(long, value_delimiter = ',')]
    pub vs: Vec<String>,
    /// With peers: rounds of interleaved timing. The machine's speed can drift over minutes;
    /// alternating the sides gives each the same conditions, and the ratio is taken per round.
    #[arg(long, default_value_t = 15)]
    pub rounds: usize,
    /// Threads for memseg and for every peer (default: RAYON_NUM_THREADS, else every core).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, default_value_t = 7)]
    pub iters: usize,
    /// Instead of `--iters` forwards, run forwards back to back for this many seconds per
    /// variant and engine, and report the latency's tail (p99, max) and its drift (the last
    /// tenth of the forwards against the first): what a robot's node sees over minutes, such as
    /// a fanless computer slowing as it heats. memseg's engines only (no `--vs`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// With `--duration`: a PNG chart of every forward's latency over the run.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    #[arg(long)]
    pub json: bool,
}

/// The CPU's model and the vector extensions the kernels dispatch on, e.g. "AMD EPYC (AVX2, FMA;
/// no AVX-512, no VNNI)", for benchmark reports: figures from different CPUs are not comparable.
pub(crate) fn cpu_description() -> String {
    static DESCRIPTION: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DESCRIPTION
        .get_or_init(|| describe_cpu(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default()))
        .clone()
}

/// The kernel path of memseg's int8 engine, for its rows.
fn int8_kernels(engine: &str) -> Option<&'static str> {
    (engine == "int8").then(|| memseg_runtime::quant::Isa::in_use().name())
}

/// The float path of memseg's runtime engines (the f32 engine's, the int8 engine's f32 layers'),
/// for their rows.
fn float_kernels(engine: &str) -> Option<&'static str> {
    matches!(engine, "fast" | "int8").then(|| memseg_nn::simd::FloatIsa::in_use().name())
}

/// [`cpu_description`] from the text of `/proc/cpuinfo` (its first processor).
fn describe_cpu(info: &str) -> String {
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
    if flags.is_empty() {
        return model;
    }
    let has = |f: &str| flags.iter().any(|x| x == f);
    let mut isa: Vec<&str> = [
        ("avx512f", "AVX-512"),
        ("avx512_vnni", "AVX-512 VNNI"),
        ("avx2", "AVX2"),
        ("avx_vnni", "AVX-VNNI"),
        ("fma", "FMA"),
    ]
    .into_iter()
    .filter(|(flag, _)| has(flag))
    .map(|(_, name)| name)
    .collect();
    let missing: Vec<&str> = [
        (!has("avx512f"), "no AVX-512"),
        (!has("avx512_vnni") && !has("avx_vnni"), "no VNNI"),
    ]
    .into_iter()
    .filter(|(absent, _)| *absent)
    .map(|(_, name)| name)
    .collect();
    if missing.is_empty() {
        return format!("{model} ({})", isa.join(", "));
    }
    if isa.is_empty() {
        isa.push("SSE2");
    }
    format!("{model} ({}; {})", isa.join(", "), missing.join(", "))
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

/// Runs of the memory read timed by itself, after as many untimed: it takes a hundredth of a
/// forward, so a median of a few runs moves with every hiccup of the machine.
const MEMORY_READ_RUNS: usize = 100;

/// The median time (ms) of `fast`'s memory read by itself on the encoder's features of `input`
/// (`None` without memory), over [`MEMORY_READ_RUNS`] runs. The read works in place, so each run
/// gets a fresh copy of the features, made outside the timed span.
fn memory_read_alone(fast: &FastModel, input: &memseg_runtime::Feat) -> Option<f64> {
    let read = fast.memory_read()?;
    let features = fast.encoder_features(input);
    let (warmup, iters) = (MEMORY_READ_RUNS, MEMORY_READ_RUNS);
    let mut times: Vec<f64> = (0..warmup + iters)
        .map(|_| {
            let f = features.clone();
            let t = Instant::now();
            let g = std::hint::black_box(read.forward(f));
            let elapsed = t.elapsed().as_secs_f64();
            // Freed after the clock stops: in a forward the read's map lives on (it is read in
            // place and passed to the decoder).
            drop(g);
            elapsed
        })
        .skip(warmup)
        .collect();
    Some(1e3 * median_p90(&mut times).0)
}

/// One side of the interleaved comparison: memseg's forwards run here, a peer's in a server
/// (a reference script kept loaded).
enum Runner<'a> {
    Ours(Box<dyn FnMut() + 'a>),
    Peer(Server),
}

/// PyTorch's modes, timed in this order ahead of the other sides.
const MODES: [&str; 3] = ["nchw", "channels_last", "bf16"];

/// The deployment runtimes that run memseg's ONNX export, in the order they are timed.
const ONNX_PEERS: [&str; 2] = ["onnxruntime", "openvino"];

/// The peers timed beside memseg (`--vs`, `--vs-pytorch`).
#[derive(Default)]
struct Peers {
    pytorch: bool,
    onnx: Vec<&'static str>,
}

impl Peers {
    fn parse(a: &BenchArgs) -> Result<Self> {
        let mut peers = Peers {
            pytorch: a.vs_pytorch,
            onnx: Vec::new(),
        };
        for name in a.vs.iter().map(|v| v.trim()).filter(|v| !v.is_empty()) {
            if name == "pytorch" {
                peers.pytorch = true;
            } else if let Some(&peer) = ONNX_PEERS.iter().find(|p| **p == name) {
                if !peers.onnx.contains(&peer) {
                    peers.onnx.push(peer);
                }
            } else {
                bail!("--vs {name}: expected pytorch, onnxruntime or openvino (comma-separated)");
            }
        }
        Ok(peers)
    }

    fn any(&self) -> bool {
        self.pytorch || !self.onnx.is_empty()
    }

    fn describe(&self) -> String {
        let mut names: Vec<&str> = Vec::new();
        if self.pytorch {
            names.push("PyTorch");
        }
        names.extend(self.onnx.iter().copied());
        names.join(", ")
    }
}

/// A folder of the system's temporary directory for the ONNX files the peers load, removed
/// when the benchmark ends.
struct OnnxFiles(PathBuf);

impl OnnxFiles {
    fn new() -> Self {
        Self(std::env::temp_dir().join(format!("memseg-bench-{}", std::process::id())))
    }

    /// `model` exported as memseg's deployment file for `name` (the mask at the benchmark's
    /// size, batch 1, the weights as trained: no Winograd transform).
    fn write(&self, name: &str, model: &Segmentor, (h, w): (usize, usize)) -> Result<PathBuf> {
        self.write_compiled(
            name,
            &FastModel::compile_with(model, WinogradPolicy::Off),
            (h, w),
            "mask",
        )
    }

    /// An exported file of a compiled network (`tag` tells the variants' files apart).
    fn write_compiled(&self, name: &str, fast: &FastModel, (h, w): (usize, usize), tag: &str) -> Result<PathBuf> {
        let options = OnnxOptions {
            size: Some((h, w)),
            batch: Some(1),
            output: OnnxOutput::Mask,
            normalize: None,
            metadata: vec![("model".into(), name.into())],
        };
        let bytes = fast
            .to_onnx(&options)
            .map_err(|e| anyhow::anyhow!("{name}: cannot export ONNX for the peers: {e}"))?;
        let path = self.0.join(format!("{name}-{h}x{w}-{tag}.onnx"));
        memseg_data::io::atomic_write(&path, &bytes)?;
        Ok(path)
    }
}

impl Drop for OnnxFiles {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Latency of one variant on one engine: timed alone (`kind` "alone") or in the rounds
/// ("interleaved").
#[derive(Clone, Debug, Serialize)]
struct LatencyRow {
    kind: &'static str,
    model: String,
    engine: String,
    /// What a peer said it runs (its version and settings).
    #[serde(skip_serializing_if = "Option::is_none")]
    framework: Option<String>,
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
    /// The int8 engine's kernel path (`MEMSEG_INT8_ISA`, else the widest the CPU has).
    #[serde(skip_serializing_if = "Option::is_none")]
    int8_kernels: Option<&'static str>,
    /// The runtime engines' float path (`MEMSEG_F32_ISA`, else the widest the CPU has).
    #[serde(skip_serializing_if = "Option::is_none")]
    float_kernels: Option<&'static str>,
    /// With `--duration`: the sustained run's tail and drift.
    #[serde(skip_serializing_if = "Option::is_none")]
    sustained: Option<Box<crate::sustained::Sustained>>,
    /// memseg's engines with memory: the median time of the memory read by itself, on the
    /// encoder's features of the same input.
    #[serde(skip_serializing_if = "Option::is_none")]
    memory_read_ms: Option<f64>,
}

/// One of our engines' round medians over a peer's, round by round.
#[derive(Clone, Debug, Serialize)]
struct RatioRow {
    kind: &'static str,
    model: String,
    engine: String,
    against: String,
    per_round: Vec<f64>,
    median: f64,
    /// The bootstrap 95% interval of the median over the rounds.
    interval: [f64; 2],
    /// The smallest and largest per-round ratio.
    range: [f64; 2],
}

impl RatioRow {
    fn new(model: &str, engine: &str, against: String, ours: &[f64], reference: &[f64]) -> Self {
        let per_round: Vec<f64> = ours.iter().zip(reference).map(|(m, r)| m / r).collect();
        let (median, _) = median_p90(&mut per_round.clone());
        let (_, lo, hi) = median_range(&per_round);
        RatioRow {
            kind: "ratio",
            model: model.to_string(),
            engine: engine.to_string(),
            against,
            interval: median_interval(&per_round),
            per_round,
            median,
            range: [lo, hi],
        }
    }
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
    /// The bootstrap 95% interval of `median_percent` over the rounds.
    interval_percent: [f64; 2],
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

impl<'a> Turn<'a> {
    fn new(model: &str, engine: &str, runner: Runner<'a>) -> Self {
        Turn {
            model: model.to_string(),
            engine: engine.to_string(),
            runner,
            times: Vec::new(),
        }
    }

    fn round_medians(&self) -> Vec<f64> {
        self.times.iter().map(|t| median_p90(&mut t.clone()).0).collect()
    }

    /// The turn's row of pooled timings; a peer's server is told it is done and gives its
    /// peak memory, ours takes the peak of its alone pass.
    fn finish(self, s: &Setup, alone: &[Row], threads: usize) -> Result<LatencyRow> {
        let round_medians = self.round_medians();
        let (median, p90) = median_p90(&mut self.times.concat());
        let (peak_rss_mb, framework) = match self.runner {
            Runner::Peer(server) => {
                let framework = server.ready["framework"].as_str().map(str::to_string);
                (server.finish()?["peak_rss_mb"].as_f64(), framework)
            }
            Runner::Ours(_) => (
                alone
                    .iter()
                    .filter_map(|r| r.latency("alone"))
                    .find(|r| r.model == self.model && r.engine == self.engine)
                    .and_then(|r| r.peak_rss_mb),
                None,
            ),
        };
        let (int8_kernels, float_kernels) = (int8_kernels(&self.engine), float_kernels(&self.engine));
        Ok(LatencyRow {
            kind: "interleaved",
            model: self.model,
            engine: self.engine,
            framework,
            input: [s.hw.0, s.hw.1],
            iterations: s.a.iters,
            warmup: None,
            rounds: Some(s.a.rounds),
            median_ms: median * 1e3,
            p90_ms: p90 * 1e3,
            fps: 1.0 / median,
            peak_rss_mb,
            gmacs: None,
            round_medians_ms: Some(round_medians.iter().map(|t| t * 1e3).collect()),
            threads,
            cpu: cpu_description(),
            int8_kernels,
            float_kernels,
            sustained: None,
            memory_read_ms: None,
        })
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
    peers: Peers,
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

    /// memseg's runtime for `engine`: `fast`, or `int8` calibrated on the benchmark's own input
    /// (its speed does not depend on the ranges).
    fn compile(&self, model: &Segmentor, engine: &str, input: &memseg_runtime::Feat) -> FastModel {
        if engine != "int8" {
            return FastModel::compile_with(model, crate::settings::winograd());
        }
        calibrated_int8(model, input, crate::settings::winograd(), Int8Layers::Paying)
    }

    /// The deployment peers' labels: each runtime on the f32 file, and with the int8 engine
    /// also on the int8 (QDQ) file.
    fn peer_labels(&self) -> Vec<String> {
        let mut labels: Vec<String> = self.peers.onnx.iter().map(|p| p.to_string()).collect();
        if self.engines.contains(&"int8") {
            labels.extend(self.peers.onnx.iter().map(|p| format!("{p} int8")));
        }
        labels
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
    let mut engines: Vec<&'static str> = Vec::new();
    for e in a.engine.split(',').map(str::trim) {
        let add: &[&'static str] = match (e, cpu) {
            ("both", true) => &["burn", "fast"],
            ("both", false) | ("burn", _) => &["burn"],
            ("fast", true) => &["fast"],
            ("int8", true) => &["int8"],
            ("fast" | "int8", false) => bail!(
                "--engine {e} is memseg's CPU runtime; with --device {} use --engine burn",
                a.device
            ),
            (other, _) => bail!("--engine {other}: expected burn, fast, int8 or both (or a comma-separated list)"),
        };
        for &x in add {
            if !engines.contains(&x) {
                engines.push(x);
            }
        }
    }
    let peers = Peers::parse(&a)?;
    if a.iters == 0 || (peers.any() && a.rounds == 0) {
        bail!("--iters and --rounds must be at least 1");
    }
    let duration = a.duration.map(crate::sustained::parse_duration).transpose()?;
    if duration.is_some() && peers.any() {
        bail!("--duration times memseg's engines alone: leave out --vs and --vs-pytorch");
    }
    if a.plot.is_some() && duration.is_none() {
        bail!("--plot draws a sustained run's latencies: give --duration too");
    }
    if let Some(note) = capped_paths_note(&peers.onnx, std::env::var("ONEDNN_MAX_CPU_ISA").ok()) {
        tracing::warn!("{note}");
    }
    use_threads(a.threads)?;
    let base = a.model.strip_suffix("-mem").unwrap_or(&a.model).to_string();
    let s = Setup {
        a: &a,
        hw: (h, w),
        device: crate::device::parse(&a.device)?,
        names: [base.clone(), format!("{base}-mem")],
        engines,
        peers,
    };
    let mut rows = Vec::new();
    let mut traces: Vec<(String, crate::sustained::Trace)> = Vec::new();
    let threads = rayon::current_num_threads();
    // Alone: each variant by itself, so that its peak RSS is its own.
    for name in &s.names {
        for &engine in &s.engines {
            let model = s.model(name)?;
            let gmacs = model.cost([h, w]).total() as f64 / 1e9;
            let x = s.input();
            // Median and p90 (seconds); with --duration also the trace and its summary.
            let measure = |run: &mut dyn FnMut()| match duration {
                Some(d) => {
                    for _ in 0..a.warmup {
                        run();
                    }
                    let trace = crate::sustained::run_for(d, run);
                    let summary = crate::sustained::summarise(&trace);
                    ((summary.p50_ms / 1e3, summary.p90_ms / 1e3), Some((trace, summary)))
                }
                None => (timings(a.warmup, a.iters, run), None),
            };
            let mut memory_read_ms = None;
            let ((median, p90), trace) = if engine == "burn" {
                reset_peak_rss();
                measure(&mut || {
                    let _ = model.forward(x.clone()).into_data(); // wait for the result
                })
            } else {
                let input = s.fast_input(x);
                let fast = s.compile(&model, engine, &input);
                drop(model);
                // The int8 engine's calibration forward is not one of the timed ones.
                let _ = memseg_runtime::profile::take_report();
                reset_peak_rss();
                let t = measure(&mut || {
                    let _ = fast.predict(&input);
                });
                let report = memseg_runtime::profile::take_report();
                let timed = t.1.as_ref().map_or(a.iters, |(_, s)| s.forwards);
                let runs = (a.warmup + timed) as f64;
                for (kind, secs, calls) in report {
                    eprintln!(
                        "  {name} {engine}: {kind:<28} {:>8.1} ms/forward ({} calls)",
                        1e3 * secs / runs,
                        calls as f64 / runs
                    );
                }
                memory_read_ms = memory_read_alone(&fast, &input);
                t
            };
            let sustained = trace.map(|(trace, summary)| {
                traces.push((format!("{name} {engine}"), trace));
                Box::new(summary)
            });
            rows.push(Row::Latency(LatencyRow {
                kind: "alone",
                model: name.clone(),
                engine: engine.to_string(),
                framework: None,
                input: [h, w],
                iterations: sustained.as_ref().map_or(a.iters, |s| s.forwards),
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
                int8_kernels: int8_kernels(engine),
                float_kernels: float_kernels(engine),
                sustained,
                memory_read_ms,
            }));
        }
    }
    if let Some(path) = &a.plot {
        let title = format!("{base}: latency of every forward, 3x{h}x{w}, {threads} threads");
        crate::sustained::plot(path, &traces, &title)?;
    }
    if s.peers.any() {
        rows.extend(interleaved(&s, &rows, threads)?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    print_tables(&s, &rows, threads);
    Ok(())
}

/// `--threads`: the global pool's size for memseg's work (the peers are started with the
/// pool's size), where given; else RAYON_NUM_THREADS or every core.
pub(crate) fn use_threads(threads: Option<usize>) -> Result<()> {
    let Some(n) = threads else { return Ok(()) };
    if n == 0 {
        bail!("--threads must be at least 1");
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| anyhow::anyhow!("--threads {n}: {e}"))
}

/// Rounds of `--iters` forwards of every variant of ours and of every peer, in turn (the order
/// reversed every other round): rows of pooled timings; per engine and variant the ratio to
/// PyTorch's best fp32 layout and to each deployment peer, round by round; and what the memory
/// module adds on each side.
fn interleaved(s: &Setup, alone: &[Row], threads: usize) -> Result<Vec<Row>> {
    // The ONNX files live until every peer has finished.
    let files = OnnxFiles::new();
    let mut turns = start_turns(s, &files, threads)?;
    run_rounds(s.a, &mut turns)?;
    let derived = derived_rows(s, &turns);
    let mut out = Vec::new();
    for turn in turns {
        out.push(Row::Latency(turn.finish(s, alone, threads)?));
    }
    out.extend(derived);
    Ok(out)
}

/// With memseg's kernels held below this CPU's widest paths (`MEMSEG_F32_ISA`,
/// `MEMSEG_INT8_ISA`) and deployment peers beside them: what the peers run instead, so that an
/// emulated AVX2 figure is not read against an AVX-512 one unawares. `onednn_cap` is
/// `ONEDNN_MAX_CPU_ISA`, OpenVINO's own cap.
fn capped_paths_note(peers: &[&str], onednn_cap: Option<String>) -> Option<String> {
    use memseg_nn::simd::FloatIsa;
    use memseg_runtime::quant::Isa;
    let (float, int8) = (FloatIsa::in_use(), Isa::in_use());
    if peers.is_empty() || (float == FloatIsa::widest() && int8 == Isa::cpu_widest()) {
        return None;
    }
    let mut note = format!(
        "memseg's kernels run below this CPU's widest paths (float {float}, int8 {int8}); the peers are not held there:"
    );
    if peers.contains(&"onnxruntime") {
        note.push_str(" ONNX Runtime has no such cap and runs its widest kernels;");
    }
    if peers.contains(&"openvino") {
        match onednn_cap {
            Some(cap) => note.push_str(&format!(" OpenVINO runs at most ONEDNN_MAX_CPU_ISA={cap};")),
            None => note.push_str(" OpenVINO runs its widest kernels unless ONEDNN_MAX_CPU_ISA is set (e.g. AVX2);"),
        }
    }
    note.pop();
    Some(note)
}

/// `model`'s int8 network calibrated on `input`, int8 Winograd as `winograd` says, the layers
/// `layers` names in int8.
fn calibrated_int8(
    model: &Segmentor,
    input: &memseg_runtime::Feat,
    winograd: WinogradPolicy,
    layers: Int8Layers,
) -> FastModel {
    let mut fast = FastModel::compile_with(model, WinogradPolicy::Off);
    let calibration = fast.calibrate([input]);
    fast.apply_calibration_to(&calibration, winograd, layers)
        .expect("a calibration of this very network applies");
    fast
}

/// Every side, loaded and warmed up: PyTorch's modes, then each variant's deployment peers
/// (on the ONNX files of the network memseg's engines run: f32, and the int8 QDQ file `memseg
/// export onnx --int8` writes) and memseg's engines.
fn start_turns<'a>(s: &'a Setup, files: &OnnxFiles, threads: usize) -> Result<Vec<Turn<'a>>> {
    let (a, names, (h, w)) = (s.a, &s.names, s.hw);
    let mut turns: Vec<Turn> = Vec::new();
    if s.peers.pytorch {
        for mode in MODES {
            let args = [
                names[0].clone(),
                format!("{h}x{w}"),
                a.warmup.to_string(),
                a.iters.to_string(),
                mode.into(),
            ];
            let server = Server::start(&a.python, "bench_pytorch.py", &args, threads)?;
            turns.push(Turn::new(&names[0], &format!("pytorch {mode}"), Runner::Peer(server)));
        }
    }
    let mut ours = Vec::new();
    for name in names {
        let model = s.model(name)?;
        if !s.peers.onnx.is_empty() {
            // The f32 file, and with the int8 engine the QDQ file of the network it runs.
            let mut exported = vec![(files.write(name, &model, (h, w))?, "")];
            if s.engines.contains(&"int8") {
                // What `memseg export onnx --int8` writes: every calibrated layer, whichever
                // this CPU's int8 engine keeps f32.
                let x = s.fast_input(s.input());
                let int8 = calibrated_int8(&model, &x, WinogradPolicy::Off, Int8Layers::Calibrated);
                exported.push((files.write_compiled(name, &int8, (h, w), "int8-qdq-mask")?, " int8"));
            }
            for (path, suffix) in &exported {
                for &peer in &s.peers.onnx {
                    let args = [
                        peer.to_string(),
                        path.display().to_string(),
                        format!("{h}x{w}"),
                        a.warmup.to_string(),
                    ];
                    let server = Server::start(&a.python, "bench_onnx.py", &args, threads)?;
                    turns.push(Turn::new(name, &format!("{peer}{suffix}"), Runner::Peer(server)));
                }
            }
        }
        for &engine in &s.engines {
            let x = s.input();
            let mut run: Box<dyn FnMut()> = if engine == "burn" {
                let model = model.clone();
                Box::new(move || {
                    let _ = model.forward(x.clone()).into_data();
                })
            } else {
                let feat = s.fast_input(x);
                let fast = s.compile(&model, engine, &feat);
                Box::new(move || {
                    let _ = fast.predict(&feat);
                })
            };
            timed_runs(a.warmup, 0, &mut run);
            ours.push(Turn::new(name, engine, Runner::Ours(run)));
        }
    }
    turns.extend(ours);
    Ok(turns)
}

/// `--rounds` rounds in which every side takes one turn of one untimed and `--iters` timed
/// forwards, in reverse order every other round.
fn run_rounds(a: &BenchArgs, turns: &mut [Turn]) -> Result<()> {
    let labels: Vec<String> = turns.iter().map(|t| format!("{} {}", t.model, t.engine)).collect();
    alternate_rounds(
        a.rounds,
        turns.len(),
        "interleaved rounds",
        |_, i| labels[i].clone(),
        |_, i| {
            let turn = &mut turns[i];
            // Each turn starts with one untimed forward, on every side: the caches and the
            // threads are cold after the other side's turn.
            let t = match &mut turn.runner {
                Runner::Ours(run) => timed_runs(1, a.iters, run),
                Runner::Peer(server) => server.times(&format!("run {} 1", a.iters), a.iters)?,
            };
            turn.times.push(t);
            Ok(())
        },
    )
}

/// The ratios of our engines to every reference, and the memory module's cost on each side,
/// round by round.
fn derived_rows(s: &Setup, turns: &[Turn]) -> Vec<Row> {
    let (names, engines) = (&s.names, &s.engines);
    let rounds = s.a.rounds;
    let medians_of = |model: &str, engine: &str| -> Vec<f64> {
        turns
            .iter()
            .find(|t| t.model == model && t.engine == engine)
            .map(Turn::round_medians)
            .expect("every variant took its turns")
    };
    let per_round_min = |series: &[Vec<f64>]| -> Vec<f64> {
        (0..rounds)
            .map(|r| series.iter().map(|s| s[r]).fold(f64::INFINITY, f64::min))
            .collect()
    };
    // The references, per variant and round: the faster of PyTorch's two fp32 layouts and its
    // bf16 (of the network without memory, which is what the PyTorch side runs); each
    // deployment peer on the same variant, and the best of them.
    let mut references: Vec<(String, [Vec<f64>; 2])> = Vec::new();
    if s.peers.pytorch {
        let fp32_best = per_round_min(&[
            medians_of(&names[0], "pytorch nchw"),
            medians_of(&names[0], "pytorch channels_last"),
        ]);
        let bf16 = medians_of(&names[0], "pytorch bf16");
        references.push(("pytorch fp32 best".into(), [fp32_best.clone(), fp32_best]));
        references.push(("pytorch bf16".into(), [bf16.clone(), bf16]));
    }
    let labels = s.peer_labels();
    for peer in &labels {
        references.push((peer.clone(), names.clone().map(|n| medians_of(&n, peer))));
    }
    let fp32: Vec<String> = s.peers.onnx.iter().map(|p| p.to_string()).collect();
    let int8: Vec<String> = labels[fp32.len()..].to_vec();
    for group in [fp32, int8] {
        if group.len() > 1 {
            let best = names.clone().map(|n| {
                let series: Vec<Vec<f64>> = group.iter().map(|p| medians_of(&n, p)).collect();
                per_round_min(&series)
            });
            references.push((format!("best of {}", group.join(", ")), best));
        }
    }
    let mut rows = Vec::new();
    for (v, name) in names.iter().enumerate() {
        for &engine in engines {
            let medians = medians_of(name, engine);
            for (against, reference) in &references {
                rows.push(Row::Ratio(RatioRow::new(
                    name,
                    engine,
                    against.clone(),
                    &medians,
                    &reference[v],
                )));
            }
        }
    }
    // The int8 engine against memseg's own f32 one, per round: a ratio the host's drift over
    // the run moves less than the two medians apart.
    if engines.contains(&"fast") && engines.contains(&"int8") {
        for name in names.iter() {
            let (int8, fast) = (medians_of(name, "int8"), medians_of(name, "fast"));
            rows.push(Row::Ratio(RatioRow::new(name, "int8", "fast".into(), &int8, &fast)));
        }
    }
    // What the memory module adds, per round: the two variants ran seconds apart there, where
    // the alone pass timed them a whole variant apart. The deployment peers run both variants
    // too, so their cost is shown beside ours.
    for engine in labels.iter().map(String::as_str).chain(engines.iter().copied()) {
        let (base, mem) = (medians_of(&names[0], engine), medians_of(&names[1], engine));
        let per_round_ms: Vec<f64> = base.iter().zip(&mem).map(|(b, m)| 1e3 * (m - b)).collect();
        let mut per_round_pct: Vec<f64> = base.iter().zip(&mem).map(|(b, m)| 100.0 * (m / b - 1.0)).collect();
        rows.push(Row::MemoryCost(MemoryCostRow {
            kind: "memory_cost",
            model: names[1].clone(),
            engine: engine.to_string(),
            median_ms: median_p90(&mut per_round_ms.clone()).0,
            per_round_ms,
            interval_percent: median_interval(&per_round_pct),
            median_percent: median_p90(&mut per_round_pct).0,
        }));
    }
    rows
}

fn print_tables(s: &Setup, rows: &[Row], threads: usize) {
    let (a, base, (h, w)) = (s.a, &s.names[0], s.hw);
    let table = |kind: &str| {
        println!(
            "{:<40} {:<22} {:>11} {:>9} {:>7} {:>14}",
            "model", "engine", "median (ms)", "p90 (ms)", "fps", "peak RSS (MB)"
        );
        for r in rows.iter().filter_map(|r| r.latency(kind)) {
            println!(
                "{:<40} {:<22} {:>11.1} {:>9.1} {:>7.2} {:>14}",
                r.model,
                r.engine,
                r.median_ms,
                r.p90_ms,
                1e3 / r.median_ms,
                r.peak_rss_mb.map(|v| format!("{v:.0}")).unwrap_or_else(|| "-".into()),
            );
        }
    };
    let timed = match a.duration {
        Some(d) => format!("forwards back to back for {d} s"),
        None => format!("{} timed forwards", a.iters),
    };
    let alone = || rows.iter().filter_map(|r| r.latency("alone"));
    let float = alone()
        .find_map(|r| r.float_kernels)
        .map(|path| format!(", float kernels {path}"))
        .unwrap_or_default();
    let int8 = alone()
        .find_map(|r| r.int8_kernels)
        .map(|path| format!(", int8 kernels {path}"))
        .unwrap_or_default();
    println!(
        "{}, batch 1, 3x{h}x{w}, {} warm-up + {timed}, {threads} threads{float}{int8}",
        cpu_description(),
        a.warmup,
    );
    table("alone");
    for r in rows.iter().filter_map(|r| r.latency("alone")) {
        if let Some(sus) = &r.sustained {
            println!("{} {}: {}", r.model, r.engine, crate::sustained::describe(sus));
        }
    }
    if let Some(path) = &a.plot {
        println!("latency over the run: {}", path.display());
    }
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
    // The difference of two noisy medians can be larger than the read itself: its own time is
    // the cost that does not move with the machine's noise.
    for r in rows.iter().filter_map(|r| r.latency("alone")) {
        if let Some(read) = r.memory_read_ms {
            println!(
                "{} {}: the memory read itself takes {read:.2} ms, {:.2}% of the median forward (timed alone on the encoder's features)",
                r.model,
                r.engine,
                100.0 * read / r.median_ms
            );
        }
    }
    if !s.peers.any() {
        return;
    }
    let pytorch_note = if s.peers.pytorch {
        format!(" (PyTorch runs {base}, no memory)")
    } else {
        String::new()
    };
    println!(
        "\nInterleaved with {}{pytorch_note}: {} rounds of {} forwards each, in turn",
        s.peers.describe(),
        a.rounds,
        a.iters
    );
    table("interleaved");
    let mut said = Vec::new();
    for r in rows.iter().filter_map(|r| r.latency("interleaved")) {
        if let Some(f) = &r.framework
            && !said.contains(&&r.engine)
        {
            println!("  {}: {f}", r.engine);
            said.push(&r.engine);
        }
    }
    for r in rows {
        match r {
            Row::MemoryCost(r) => println!(
                "{}: memory adds {:+.1} ms ({:+.1}%), median of the rounds' differences (95% interval {:+.1}% to {:+.1}%)",
                r.engine, r.median_ms, r.median_percent, r.interval_percent[0], r.interval_percent[1]
            ),
            Row::Ratio(r) => {
                let per_round: Vec<String> = r.per_round.iter().map(|x| format!("{x:.2}")).collect();
                println!(
                    "{} {} / {}: {:.2}x (95% interval {:.2}-{:.2}), range {:.2}-{:.2} (rounds: {})",
                    r.model,
                    r.engine,
                    r.against,
                    r.median,
                    r.interval[0],
                    r.interval[1],
                    r.range[0],
                    r.range[1],
                    per_round.join(" ")
                );
            }
            Row::Latency(_) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::describe_cpu;

    fn cpuinfo(model: &str, flags: &str) -> String {
        format!("processor\t: 0\nmodel name\t: {model}\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: sse2\n")
    }

    #[test]
    fn the_cpu_description_names_the_paths_the_kernels_dispatch_on() {
        let zen1 = cpuinfo("AMD EPYC", "fpu sse2 avx fma avx2 bmi2");
        assert_eq!(describe_cpu(&zen1), "AMD EPYC (AVX2, FMA; no AVX-512, no VNNI)");
        let alder = cpuinfo("12th Gen Intel(R) Core(TM) i7-1265U", "sse2 avx2 fma avx_vnni");
        assert_eq!(
            describe_cpu(&alder),
            "12th Gen Intel(R) Core(TM) i7-1265U (AVX2, AVX-VNNI, FMA; no AVX-512)"
        );
        let ice = cpuinfo(
            "Intel(R) Xeon(R) Platinum 8375C",
            "avx2 fma avx512f avx512bw avx512_vnni",
        );
        assert_eq!(
            describe_cpu(&ice),
            "Intel(R) Xeon(R) Platinum 8375C (AVX-512, AVX-512 VNNI, AVX2, FMA)"
        );
        let skx = cpuinfo("Intel(R) Xeon(R) Gold 6148", "avx2 fma avx512f avx512bw");
        assert_eq!(
            describe_cpu(&skx),
            "Intel(R) Xeon(R) Gold 6148 (AVX-512, AVX2, FMA; no VNNI)"
        );
        assert_eq!(
            describe_cpu(&cpuinfo("Old", "fpu sse2")),
            "Old (SSE2; no AVX-512, no VNNI)"
        );
        assert_eq!(describe_cpu("model name\t: Bare\n"), "Bare");
    }
}
