//! The Python side of `bench --vs` and `bench-train --vs-pytorch` (PyTorch, ONNX Runtime,
//! OpenVINO): which Python runs it, where the scripts of tools/reference/ are, and a script kept
//! loaded as a server that times work on request, so that memseg's and the peer's turns can
//! alternate in rounds.

use anyhow::{Context, Result, bail};
use std::path::PathBuf;

/// The Python that runs the peers: `--python`, else `$MEMSEG_PYTHON`, else `python3` on PATH (a
/// venv with `pip install -r tools/reference/requirements.txt`).
fn python(arg: &Option<PathBuf>) -> PathBuf {
    arg.clone()
        .or_else(|| std::env::var_os("MEMSEG_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("python3"))
}

/// The scripts the peers run, built into the binary: an installed `memseg`, away from its
/// checkout, carries them.
const SCRIPTS: [(&str, &str); 6] = [
    ("serve.py", include_str!("../../../tools/reference/serve.py")),
    (
        "bench_pytorch.py",
        include_str!("../../../tools/reference/bench_pytorch.py"),
    ),
    ("bench_onnx.py", include_str!("../../../tools/reference/bench_onnx.py")),
    (
        "train_bench_pytorch.py",
        include_str!("../../../tools/reference/train_bench_pytorch.py"),
    ),
    (
        "networks_golden.py",
        include_str!("../../../tools/reference/networks_golden.py"),
    ),
    (
        "memory_golden.py",
        include_str!("../../../tools/reference/memory_golden.py"),
    ),
];

/// A script of tools/reference/: from `$MEMSEG_REFERENCE_DIR` when set (other copies, such as a
/// checkout's), else the built-in copy, written with the scripts it imports to a folder of the
/// system's temporary directory.
fn reference_script(name: &str) -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("MEMSEG_REFERENCE_DIR") {
        return Ok(PathBuf::from(dir).join(name));
    }
    if !SCRIPTS.iter().any(|(file, _)| *file == name) {
        bail!("{name}: not one of memseg's built-in reference scripts");
    }
    // Written once per process, atomically: a folder left by another build of the same version,
    // or a run beside this one, never serves a different script.
    static WRITTEN: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    let dir = WRITTEN
        .get_or_init(|| {
            let dir = std::env::temp_dir().join(format!("memseg-reference-{}", env!("CARGO_PKG_VERSION")));
            for (file, text) in SCRIPTS {
                memseg_data::io::atomic_write(&dir.join(file), text.as_bytes()).map_err(|e| format!("{e:#}"))?;
            }
            Ok(dir)
        })
        .clone()
        .map_err(anyhow::Error::msg)?;
    Ok(dir.join(name))
}

/// The command that runs `script` of tools/reference/ with `args` on `threads` threads, and the
/// script's path.
fn command(
    python_arg: &Option<PathBuf>,
    script: &str,
    args: &[String],
    threads: usize,
) -> Result<(std::process::Command, PathBuf)> {
    let script = reference_script(script)?;
    let mut cmd = std::process::Command::new(python(python_arg));
    cmd.arg(&script).args(args).env("THREADS", threads.to_string());
    Ok((cmd, script))
}

/// A peer's benchmark script kept loaded (`--serve`): warmed up once, then timed on request,
/// one JSON line per request (the protocol is written at the top of each script).
pub(crate) struct Server {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    what: String,
    /// The ready line: what the script says it runs (framework, device).
    pub ready: serde_json::Value,
}

impl Server {
    pub(crate) fn start(python: &Option<PathBuf>, script: &str, args: &[String], threads: usize) -> Result<Self> {
        let (mut cmd, script) = command(python, script, args, threads)?;
        let what = format!("{} {}", script.display(), args.join(" "));
        let mut child = cmd
            .arg("--serve")
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .with_context(|| {
                format!(
                    "{}: cannot run the Python of the peers (--python)",
                    cmd.get_program().display()
                )
            })?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut server = Self {
            child,
            stdin,
            stdout,
            what,
            ready: serde_json::Value::Null,
        };
        let ready = server.reply()?;
        if ready["ready"] != true {
            bail!("{}: expected a ready line, got {ready}", server.what);
        }
        server.ready = ready;
        Ok(server)
    }

    fn reply(&mut self) -> Result<serde_json::Value> {
        use std::io::BufRead;
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("{}: the script exited early (its error is printed above)", self.what);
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
            .with_context(|| format!("{}: the script stopped reading", self.what))?;
        self.reply()
    }

    /// Sends `request` ("run N ..."), which must answer with `n` timings; they come back in
    /// seconds.
    pub(crate) fn times(&mut self, request: &str, n: usize) -> Result<Vec<f64>> {
        let v = self.request(request)?;
        let times: Vec<f64> = v["times_ms"]
            .as_array()
            .map(|t| t.iter().filter_map(|x| x.as_f64()).map(|ms| ms / 1e3).collect())
            .unwrap_or_default();
        if times.len() != n {
            bail!("{}: asked for {n} timings, got {v}", self.what);
        }
        Ok(times)
    }

    /// Ends the server; its last line (peak memory).
    pub(crate) fn finish(mut self) -> Result<serde_json::Value> {
        let v = self.request("done")?;
        let _ = self.child.wait();
        Ok(v)
    }
}

/// `rounds` rounds in which each of `sides` sides takes one turn (`turn(round, side)`), in
/// reverse order every other round, after a pause that lets the previous side's threads go idle
/// (OpenMP spins a while after a loop); `label(round, side)` names the turn on the progress bar.
pub(crate) fn alternate_rounds(
    rounds: usize,
    sides: usize,
    title: &'static str,
    label: impl Fn(usize, usize) -> String,
    mut turn: impl FnMut(usize, usize) -> Result<()>,
) -> Result<()> {
    let bar = memseg_train::progress::bar((rounds * sides) as u64, title);
    for round in 0..rounds {
        let mut order: Vec<usize> = (0..sides).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for side in order {
            bar.set_message(label(round, side));
            std::thread::sleep(std::time::Duration::from_millis(100));
            turn(round, side)?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(())
}

/// Median (the upper middle value) and p90 of `times` (sorted in place).
pub(crate) fn median_p90(times: &mut [f64]) -> (f64, f64) {
    times.sort_by(|p, q| p.total_cmp(q));
    (times[times.len() / 2], nearest_rank(times, 0.9))
}

/// `sorted[ceil(q·n) - 1]`: the nearest-rank percentile of sorted values (q in (0, 1]).
pub(crate) fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// The bootstrap 95% interval of the median of a benchmark's per-round figures (2000
/// resamples, a fixed seed, so that a run's report is reproducible from its rounds).
pub(crate) fn median_interval(values: &[f64]) -> [f64; 2] {
    memseg_train::bootstrap::median_interval(values, 2000, 0.95, 0)
}

/// Median (the mean of the middle two for an even count), smallest and largest of `values`.
pub(crate) fn median_range(values: &[f64]) -> (f64, f64, f64) {
    let (lo, hi) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    (memseg_train::bootstrap::median(values), lo, hi)
}
