//! `memseg bench`: inference latency, frames per second and peak memory of Burn and the fast
//! runtime, with PyTorch timed beside them (tools/reference/bench_pytorch.py), and the helpers
//! the training benchmark shares (peak RSS, the PyTorch scripts).

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use memseg_models::{BuildOptions, Segmentor, lookup};
use std::path::{Path, PathBuf};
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
    /// autocast) in the same run, with this Python (default: $MEMSEG_PYTHON or /work/venv/bin/python):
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

/// The Python that runs the PyTorch side of a benchmark: `--python`, else `$MEMSEG_PYTHON`,
/// else the venv of tools/reference.
fn pytorch_python(arg: &Option<PathBuf>) -> PathBuf {
    arg.clone()
        .or_else(|| std::env::var_os("MEMSEG_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("/work/venv/bin/python"))
}

/// A script of tools/reference/ (`$MEMSEG_REFERENCE_DIR` overrides the source tree's folder,
/// for a binary run away from its checkout).
fn reference_script(name: &str) -> PathBuf {
    std::env::var_os("MEMSEG_REFERENCE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/reference"))
        .join(name)
}

/// The command that runs `script` of tools/reference/ with `args` on `threads` threads, and the
/// script's path.
fn pytorch_command(
    python: &Option<PathBuf>,
    script: &str,
    args: &[String],
    threads: usize,
) -> (std::process::Command, PathBuf) {
    let script = reference_script(script);
    let mut cmd = std::process::Command::new(pytorch_python(python));
    cmd.arg(&script).args(args).env("THREADS", threads.to_string());
    (cmd, script)
}

/// Runs a PyTorch script of tools/reference/ on `threads` threads and reads the one JSON
/// value it prints.
pub(crate) fn run_pytorch(
    python: &Option<PathBuf>,
    script: &str,
    args: &[String],
    threads: usize,
) -> Result<serde_json::Value> {
    let (mut cmd, script) = pytorch_command(python, script, args, threads);
    let out = cmd
        .output()
        .with_context(|| format!("{}: cannot run PyTorch (--python)", cmd.get_program().display()))?;
    if !out.status.success() {
        bail!(
            "{}: PyTorch benchmark failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        );
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("{}: unreadable output", script.display()))
}

/// One side of the interleaved comparison: memseg's forwards run here, PyTorch's in a server.
enum Runner<'a> {
    Ours(Box<dyn FnMut() + 'a>),
    Torch(PytorchServer),
}

/// A PyTorch benchmark kept loaded (`bench_pytorch.py --serve`): warmed up once, then timed on
/// request, one JSON line per request.
struct PytorchServer {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    what: String,
}

impl PytorchServer {
    fn start(python: &Option<PathBuf>, args: &[String], threads: usize) -> Result<Self> {
        let (mut cmd, script) = pytorch_command(python, "bench_pytorch.py", args, threads);
        let what = format!("{} {}", script.display(), args.join(" "));
        let mut child = cmd
            .arg("--serve")
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .with_context(|| format!("{}: cannot run PyTorch (--python)", cmd.get_program().display()))?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut server = Self {
            child,
            stdin,
            stdout,
            what,
        };
        let ready = server.reply()?;
        if ready["ready"] != true {
            bail!("{}: expected a ready line, got {ready}", server.what);
        }
        Ok(server)
    }

    fn reply(&mut self) -> Result<serde_json::Value> {
        use std::io::BufRead;
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("{}: PyTorch exited early (its error is printed above)", self.what);
        }
        let v: serde_json::Value =
            serde_json::from_str(&line).with_context(|| format!("{}: unreadable reply {line:?}", self.what))?;
        if let Some(e) = v.get("error") {
            bail!("{}: {e}", self.what);
        }
        Ok(v)
    }

    fn request(&mut self, line: &str) -> Result<serde_json::Value> {
        use std::io::Write;
        writeln!(self.stdin, "{line}")
            .and_then(|_| self.stdin.flush())
            .with_context(|| format!("{}: PyTorch stopped reading", self.what))?;
        self.reply()
    }

    /// Times `n` forwards after one untimed one, in seconds.
    fn run(&mut self, n: usize) -> Result<Vec<f64>> {
        let v = self.request(&format!("run {n} 1"))?;
        let times: Vec<f64> = v["times_ms"]
            .as_array()
            .map(|t| t.iter().filter_map(|x| x.as_f64()).map(|ms| ms / 1e3).collect())
            .unwrap_or_default();
        if times.len() != n {
            bail!("{}: asked for {n} timings, got {v}", self.what);
        }
        Ok(times)
    }

    /// Ends the server; its peak RSS in MB.
    fn finish(mut self) -> Result<Option<f64>> {
        let v = self.request("done")?;
        let _ = self.child.wait();
        Ok(v["peak_rss_mb"].as_f64())
    }
}

/// Median and p90 of `times` (sorted in place).
fn median_p90(times: &mut [f64]) -> (f64, f64) {
    times.sort_by(|p, q| p.total_cmp(q));
    let p90 = times[((times.len() as f64 * 0.9).ceil() as usize).min(times.len()) - 1];
    (times[times.len() / 2], p90)
}

/// PyTorch's modes, timed in this order ahead of memseg's variants.
const MODES: [&str; 3] = ["nchw", "channels_last", "bf16"];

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
            rows.push(serde_json::json!({
                "kind": "alone", "model": name, "engine": engine, "input": [h, w], "iterations": a.iters,
                "warmup": a.warmup, "median_ms": median * 1e3, "p90_ms": p90 * 1e3, "fps": 1.0 / median,
                "peak_rss_mb": peak_rss().map(|b| b as f64 / 1e6), "gmacs": gmacs, "threads": threads,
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
fn interleaved(s: &Setup, alone: &[serde_json::Value], threads: usize) -> Result<Vec<serde_json::Value>> {
    let (a, names, engines, (h, w)) = (s.a, &s.names, &s.engines, s.hw);
    let mut runners: Vec<(String, String, Runner)> = Vec::new();
    for mode in MODES {
        let args = [
            names[0].clone(),
            format!("{h}x{w}"),
            a.warmup.to_string(),
            a.iters.to_string(),
            mode.into(),
        ];
        let server = PytorchServer::start(&a.python, &args, threads)?;
        runners.push((names[0].clone(), format!("pytorch {mode}"), Runner::Torch(server)));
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
            runners.push((name.clone(), engine.to_string(), Runner::Ours(run)));
        }
    }
    let bar = memseg_train::progress::bar((a.rounds * runners.len()) as u64, "interleaved rounds");
    let mut times: Vec<Vec<Vec<f64>>> = vec![Vec::new(); runners.len()];
    for round in 0..a.rounds {
        let mut order: Vec<usize> = (0..runners.len()).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for i in order {
            bar.set_message(format!("{} {}", runners[i].0, runners[i].1));
            // Let the other side's threads go idle first (OpenMP spins a while after a loop).
            std::thread::sleep(std::time::Duration::from_millis(100));
            // Each turn starts with one untimed forward, on both sides: the caches and the
            // threads are cold after the other side's turn.
            let t = match &mut runners[i].2 {
                Runner::Ours(run) => timed_runs(1, a.iters, run),
                Runner::Torch(server) => server.run(a.iters)?,
            };
            times[i].push(t);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let round_medians: Vec<Vec<f64>> = times
        .iter()
        .map(|rounds| rounds.iter().map(|t| median_p90(&mut t.clone()).0).collect())
        .collect();
    let mut out = Vec::new();
    for (i, (model, engine, runner)) in runners.into_iter().enumerate() {
        let mut pooled: Vec<f64> = times[i].concat();
        let (median, p90) = median_p90(&mut pooled);
        let rss = match runner {
            Runner::Torch(server) => server.finish()?,
            Runner::Ours(_) => alone
                .iter()
                .find(|r| r["model"] == model.as_str() && r["engine"] == engine.as_str())
                .and_then(|r| r["peak_rss_mb"].as_f64()),
        };
        out.push(serde_json::json!({
            "kind": "interleaved", "model": model, "engine": engine, "input": [h, w], "rounds": a.rounds,
            "iterations": a.iters, "median_ms": median * 1e3, "p90_ms": p90 * 1e3, "fps": 1.0 / median,
            "round_medians_ms": round_medians[i].iter().map(|t| t * 1e3).collect::<Vec<_>>(),
            "peak_rss_mb": rss, "threads": threads,
        }));
    }
    // Per round: ours over the faster of PyTorch's two fp32 layouts, and over its bf16.
    let fp32_best: Vec<f64> = (0..a.rounds)
        .map(|r| round_medians[0][r].min(round_medians[1][r]))
        .collect();
    let ours: Vec<(serde_json::Value, serde_json::Value)> = out[MODES.len()..]
        .iter()
        .map(|r| (r["model"].clone(), r["engine"].clone()))
        .collect();
    for (i, (model, engine)) in ours.into_iter().enumerate() {
        let medians = &round_medians[MODES.len() + i];
        for (against, reference) in [("pytorch fp32 best", &fp32_best), ("pytorch bf16", &round_medians[2])] {
            let per_round: Vec<f64> = (0..a.rounds).map(|r| medians[r] / reference[r]).collect();
            let (median, _) = median_p90(&mut per_round.clone());
            out.push(serde_json::json!({
                "kind": "ratio", "model": model, "engine": engine, "against": against,
                "per_round": per_round, "median": median,
            }));
        }
    }
    // What the memory module adds, per round: the two variants ran seconds apart there, where
    // the alone pass timed them a whole variant apart.
    for (j, engine) in engines.iter().enumerate() {
        let (base, mem) = (
            &round_medians[MODES.len() + j],
            &round_medians[MODES.len() + engines.len() + j],
        );
        let per_round_ms: Vec<f64> = (0..a.rounds).map(|r| 1e3 * (mem[r] - base[r])).collect();
        let per_round_pct: Vec<f64> = (0..a.rounds).map(|r| 100.0 * (mem[r] / base[r] - 1.0)).collect();
        out.push(serde_json::json!({
            "kind": "memory_cost", "model": names[1], "engine": engine,
            "per_round_ms": per_round_ms, "median_ms": median_p90(&mut per_round_ms.clone()).0,
            "median_percent": median_p90(&mut per_round_pct.clone()).0,
        }));
    }
    Ok(out)
}

fn print_tables(s: &Setup, rows: &[serde_json::Value], threads: usize) {
    let (a, base, (h, w)) = (s.a, &s.names[0], s.hw);
    let table = |kind: &str| {
        println!(
            "{:<34} {:<22} {:>11} {:>9} {:>7} {:>14}",
            "model", "engine", "median (ms)", "p90 (ms)", "fps", "peak RSS (MB)"
        );
        for r in rows.iter().filter(|r| r["kind"] == kind) {
            let median = r["median_ms"].as_f64().unwrap_or(f64::NAN);
            println!(
                "{:<34} {:<22} {:>11.1} {:>9.1} {:>7.2} {:>14}",
                r["model"].as_str().unwrap_or("?"),
                r["engine"].as_str().unwrap_or("?"),
                median,
                r["p90_ms"].as_f64().unwrap_or(f64::NAN),
                1e3 / median,
                r["peak_rss_mb"]
                    .as_f64()
                    .map(|v| format!("{v:.0}"))
                    .unwrap_or_else(|| "-".into()),
            );
        }
    };
    println!(
        "CPU, batch 1, 3x{h}x{w}, {} warm-up + {} timed forwards, {threads} threads",
        a.warmup, a.iters
    );
    table("alone");
    let find = |model: &str, engine: &str| {
        rows.iter()
            .find(|r| r["kind"] == "alone" && r["model"] == model && r["engine"] == engine)
            .and_then(|r| r["median_ms"].as_f64())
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
    for r in rows.iter().filter(|r| r["kind"] == "memory_cost") {
        println!(
            "{}: memory adds {:+.1} ms ({:+.1}%), median of the rounds' differences",
            r["engine"].as_str().unwrap_or("?"),
            r["median_ms"].as_f64().unwrap_or(f64::NAN),
            r["median_percent"].as_f64().unwrap_or(f64::NAN),
        );
    }
    for r in rows.iter().filter(|r| r["kind"] == "ratio") {
        let per_round: Vec<String> = r["per_round"]
            .as_array()
            .map(|v| v.iter().filter_map(|x| x.as_f64()).map(|x| format!("{x:.2}")).collect())
            .unwrap_or_default();
        println!(
            "{} {} / {}: {:.2}x (median of rounds: {})",
            r["model"].as_str().unwrap_or("?"),
            r["engine"].as_str().unwrap_or("?"),
            r["against"].as_str().unwrap_or("?"),
            r["median"].as_f64().unwrap_or(f64::NAN),
            per_round.join(" ")
        );
    }
}
