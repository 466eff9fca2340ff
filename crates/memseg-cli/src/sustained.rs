//! `memseg bench --duration S`: forwards back to back for S seconds per variant and engine, as a
//! robot's segmentation node runs them. A median of a few forwards hides what a deployment is
//! judged on: the tail of the latency (p99, the worst forward) and its drift over minutes (a
//! fanless computer that throttles as it heats runs slower at the end than at the start).
//! `--plot` draws every forward's latency over the run's time.

use crate::peers::{median_p90, nearest_rank};
use anyhow::{Result, bail};
use memseg_train::plot::{COLORS, Chart, Series, write_chart};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// Every forward of a sustained run: (seconds from the run's start to the forward's start,
/// its latency in milliseconds).
pub(crate) type Trace = Vec<(f64, f64)>;

/// Forwards back to back until `seconds` have passed (at least one).
pub(crate) fn run_for(seconds: f64, mut run: impl FnMut()) -> Trace {
    let start = Instant::now();
    let mut trace = Vec::new();
    loop {
        let t = Instant::now();
        run();
        trace.push((t.duration_since(start).as_secs_f64(), t.elapsed().as_secs_f64() * 1e3));
        if start.elapsed().as_secs_f64() >= seconds {
            return trace;
        }
    }
}

/// What a sustained run's latencies were.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub(crate) struct Sustained {
    /// Wall time of the timed forwards.
    pub seconds: f64,
    pub forwards: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Median latency of the first and of the last tenth of the forwards (at least one each).
    pub first_tenth_ms: f64,
    pub last_tenth_ms: f64,
    /// The last tenth's median against the first's, in percent.
    pub drift_percent: f64,
}

/// The summary of a non-empty trace.
pub(crate) fn summarise(trace: &[(f64, f64)]) -> Sustained {
    assert!(!trace.is_empty(), "a sustained run has at least one forward");
    let n = trace.len();
    let tenth = n.div_ceil(10);
    let latencies: Vec<f64> = trace.iter().map(|&(_, ms)| ms).collect();
    let median = |v: &[f64]| median_p90(&mut v.to_vec()).0;
    let (first, last) = (median(&latencies[..tenth]), median(&latencies[n - tenth..]));
    let mut sorted = latencies;
    let (p50, p90) = median_p90(&mut sorted);
    let (t_last, ms_last) = trace[n - 1];
    Sustained {
        seconds: t_last + ms_last / 1e3,
        forwards: n,
        p50_ms: p50,
        p90_ms: p90,
        p99_ms: nearest_rank(&sorted, 0.99),
        max_ms: sorted[n - 1],
        first_tenth_ms: first,
        last_tenth_ms: last,
        drift_percent: 100.0 * (last - first) / first,
    }
}

/// `--duration`'s value: a finite number of seconds above zero.
pub(crate) fn parse_duration(seconds: f64) -> Result<f64> {
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--duration {seconds}: expected a number of seconds above 0");
    }
    Ok(seconds)
}

/// One line per run for the report.
pub(crate) fn describe(s: &Sustained) -> String {
    format!(
        "{} forwards in {:.1} s: p50 {:.1}, p90 {:.1}, p99 {:.1}, max {:.1} ms; median of the first tenth {:.1} ms, of the last {:.1} ms ({:+.1}%)",
        s.forwards,
        s.seconds,
        s.p50_ms,
        s.p90_ms,
        s.p99_ms,
        s.max_ms,
        s.first_tenth_ms,
        s.last_tenth_ms,
        s.drift_percent
    )
}

/// The chart of every forward's latency over time, one series per (label, trace), written as a
/// PNG (atomically).
pub(crate) fn plot(path: &Path, runs: &[(String, Trace)], title: &str) -> Result<()> {
    let mut chart = Chart::new(title, "time from the run's start (s)", "latency (ms)");
    for (i, (label, trace)) in runs.iter().enumerate() {
        let series = Series::new(label.clone(), trace.clone(), COLORS[i % COLORS.len()]);
        chart = chart.series(if trace.len() < 50 {
            series.with_markers()
        } else {
            series
        });
    }
    write_chart(&chart, path, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_takes_nearest_rank_percentiles_and_the_drift_of_the_tenths() {
        // 20 forwards: 10 ms for the first 18, then 30 and 50 ms (a heating machine's tail).
        let mut trace: Trace = (0..18).map(|i| (i as f64 * 0.01, 10.0)).collect();
        trace.push((0.18, 30.0));
        trace.push((0.21, 50.0));
        let s = summarise(&trace);
        assert_eq!(s.forwards, 20);
        assert_eq!((s.p50_ms, s.p90_ms, s.max_ms), (10.0, 10.0, 50.0));
        // ceil(0.99 * 20) = 20: the largest.
        assert_eq!(s.p99_ms, 50.0);
        // Tenths of two forwards: [10, 10] and [30, 50], upper middle values 10 and 50.
        assert_eq!((s.first_tenth_ms, s.last_tenth_ms), (10.0, 50.0));
        assert!((s.drift_percent - 400.0).abs() < 1e-9);
        assert!((s.seconds - 0.26).abs() < 1e-9);
        // One forward: every figure is that forward's.
        let one = summarise(&[(0.0, 7.0)]);
        assert_eq!(
            (one.p50_ms, one.p99_ms, one.first_tenth_ms, one.drift_percent),
            (7.0, 7.0, 7.0, 0.0)
        );
    }

    #[test]
    fn runs_last_at_least_the_duration() {
        let mut calls = 0;
        let trace = run_for(0.05, || {
            calls += 1;
            std::thread::sleep(std::time::Duration::from_millis(5));
        });
        assert_eq!(trace.len(), calls);
        let s = summarise(&trace);
        assert!(s.seconds >= 0.05, "{s:?}");
        assert!(s.p50_ms >= 5.0, "{s:?}");
        assert!(trace.windows(2).all(|w| w[1].0 > w[0].0), "start times increase");
    }

    #[test]
    fn durations_must_be_positive_and_finite() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(parse_duration(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_duration(2.5).unwrap(), 2.5);
    }
}
