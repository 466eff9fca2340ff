//! Bootstrap intervals. Paired over evaluation frames: how sure a difference in mIoU between two
//! arms is, given which frames happened to be in the test split (both arms are scored on the same
//! resampled frames each time, so what the frames share, an easy sequence or a hard one, cancels).
//! Over a benchmark's rounds: how far the median of its per-round figures could move had other
//! rounds been drawn.

use crate::metrics::{ConfusionMatrix, MiouConvention};
use rand::{Rng, SeedableRng};

/// The difference `b - a` of the arms' mean mIoU and its percentile interval.
#[derive(Clone, Debug, PartialEq)]
pub struct PairedInterval {
    /// On all frames (no resampling).
    pub difference: f64,
    pub low: f64,
    pub high: f64,
    /// The interval's coverage, e.g. 0.95.
    pub level: f64,
    pub resamples: usize,
}

/// mIoU over the frames `weights` selects (each frame counted `weights[f]` times), averaged over
/// an arm's runs.
fn arm_miou(runs: &[Vec<ConfusionMatrix>], weights: &[u64], convention: MiouConvention) -> f64 {
    let miou = |frames: &Vec<ConfusionMatrix>| {
        let mut total = ConfusionMatrix::new(frames[0].classes);
        for (cm, &w) in frames.iter().zip(weights).filter(|(_, w)| **w > 0) {
            for (t, c) in total.counts.iter_mut().zip(&cm.counts) {
                *t += w * c;
            }
        }
        total.miou(convention)
    };
    runs.iter().map(miou).sum::<f64>() / runs.len() as f64
}

/// Paired bootstrap of `mean mIoU(b) - mean mIoU(a)`: `a[run][frame]` and `b[run][frame]` are
/// per-frame confusion matrices of each arm's runs (seeds) over the same frames in the same
/// order. Each resample draws the frames with replacement once and scores every run of both
/// arms on it; the interval is the percentile one at `level`. `seed` makes it reproducible.
pub fn paired_miou_difference(
    a: &[Vec<ConfusionMatrix>],
    b: &[Vec<ConfusionMatrix>],
    convention: MiouConvention,
    resamples: usize,
    level: f64,
    seed: u64,
) -> PairedInterval {
    let frames = a[0].len();
    assert!(frames > 0 && resamples > 0, "a bootstrap needs frames and resamples");
    assert!(
        a.iter().chain(b).all(|run| run.len() == frames),
        "every run must be scored on the same frames"
    );
    let all = vec![1u64; frames];
    let difference = arm_miou(b, &all, convention) - arm_miou(a, &all, convention);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let diffs: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut weights = vec![0u64; frames];
            for _ in 0..frames {
                weights[rng.random_range(0..frames)] += 1;
            }
            arm_miou(b, &weights, convention) - arm_miou(a, &weights, convention)
        })
        .collect();
    let [low, high] = percentile_interval(diffs, level);
    PairedInterval {
        difference,
        low,
        high,
        level,
        resamples,
    }
}

/// The percentile interval at `level` of a bootstrap's resampled statistics (at least one).
fn percentile_interval(mut stats: Vec<f64>, level: f64) -> [f64; 2] {
    stats.sort_by(|p, q| p.total_cmp(q));
    let n = stats.len();
    let tail = (1.0 - level) / 2.0;
    let at = |q: f64| stats[((q * n as f64).floor() as usize).min(n - 1)];
    [at(tail), at(1.0 - tail)]
}

/// The median of `values`: the middle one, or the mean of the two middle ones (NaN if empty).
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|p, q| p.total_cmp(q));
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Percentile bootstrap interval at `level` of the median of `values` (e.g. a benchmark's
/// per-round ratios): each resample draws as many values with replacement. `seed` makes it
/// reproducible; no values give NaNs.
pub fn median_interval(values: &[f64], resamples: usize, level: f64, seed: u64) -> [f64; 2] {
    let n = values.len();
    if n == 0 || resamples == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut draw = vec![0.0; n];
    let medians: Vec<f64> = (0..resamples)
        .map(|_| {
            draw.iter_mut().for_each(|d| *d = values[rng.random_range(0..n)]);
            median(&draw)
        })
        .collect();
    percentile_interval(medians, level)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-class frame of `n` pixels: class 0 predicted right on `right0` of its `n / 2` pixels
    /// (the rest called 1), class 1 always right.
    fn frame(n: u64, right0: u64) -> ConfusionMatrix {
        ConfusionMatrix {
            classes: 2,
            counts: vec![right0, n / 2 - right0, 0, n / 2],
        }
    }

    #[test]
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn the_median_interval_holds_the_median_and_narrows_with_rounds() {
        // Constant rounds: every resample has the same median.
        assert_eq!(median_interval(&[0.7; 5], 500, 0.95, 1), [0.7, 0.7]);
        assert!(median_interval(&[], 500, 0.95, 1).iter().all(|v| v.is_nan()));
        // Rounds spread evenly over [0.5, 1.5): the interval lies inside the range, holds the
        // median, and is narrower with 4x the rounds.
        let rounds = |n: usize| -> Vec<f64> { (0..n).map(|i| 0.5 + (i * 7 % n) as f64 / n as f64).collect() };
        let width = |n: usize| {
            let v = rounds(n);
            let [lo, hi] = median_interval(&v, 2000, 0.95, 3);
            let m = median(&v);
            assert!(
                0.5 <= lo && lo <= m && m <= hi && hi < 1.5,
                "{n} rounds: [{lo}, {hi}], median {m}"
            );
            hi - lo
        };
        let (few, many) = (width(11), width(44));
        assert!(many < 0.7 * few, "11 rounds: {few}, 44 rounds: {many}");
        // The same seed gives the same interval.
        assert_eq!(
            median_interval(&rounds(11), 300, 0.9, 5),
            median_interval(&rounds(11), 300, 0.9, 5)
        );
    }

    #[test]
    fn identical_arms_differ_by_exactly_zero() {
        let run: Vec<_> = (0..10).map(|f| frame(100, 10 + 4 * f)).collect();
        let runs = std::slice::from_ref(&run);
        let r = paired_miou_difference(runs, runs, MiouConvention::Present, 200, 0.95, 1);
        assert_eq!((r.difference, r.low, r.high), (0.0, 0.0, 0.0));
    }

    #[test]
    fn pairing_cancels_what_the_frames_share() {
        // Frames range from hard to easy; arm b gets 5 more class-0 pixels right on every frame.
        let a: Vec<_> = (0..20).map(|f| frame(100, 2 * f)).collect();
        let b: Vec<_> = (0..20).map(|f| frame(100, 2 * f + 5)).collect();
        let r = paired_miou_difference(
            std::slice::from_ref(&a),
            std::slice::from_ref(&b),
            MiouConvention::Present,
            500,
            0.95,
            7,
        );
        let full = |frames: &[ConfusionMatrix]| {
            let mut t = ConfusionMatrix::new(2);
            frames.iter().for_each(|f| t.merge(f));
            t.miou(MiouConvention::Present)
        };
        assert!((r.difference - (full(&b) - full(&a))).abs() < 1e-12);
        assert!(r.low > 0.0 && r.low <= r.difference && r.difference <= r.high, "{r:?}");
        // Unpaired, the frames' own spread (class-0 IoU from 0 to ~0.6 between frames) would
        // dominate; paired, the interval is a small fraction of it.
        assert!(r.high - r.low < 0.5 * r.difference, "{r:?}");
        // The same seed gives the same interval.
        assert_eq!(
            r,
            paired_miou_difference(&[a], &[b], MiouConvention::Present, 500, 0.95, 7)
        );
    }

    #[test]
    fn each_arm_is_the_mean_of_its_runs() {
        let a = vec![(0..4).map(|_| frame(100, 20)).collect::<Vec<_>>()];
        let b = vec![
            (0..4).map(|_| frame(100, 20)).collect::<Vec<_>>(),
            (0..4).map(|_| frame(100, 40)).collect::<Vec<_>>(),
        ];
        let r = paired_miou_difference(&a, &b, MiouConvention::Present, 50, 0.9, 3);
        let miou = |right0: u64| frame(100, right0).miou(MiouConvention::Present);
        let expected = (miou(20) + miou(40)) / 2.0 - miou(20);
        // Identical frames: every resample gives the same value.
        assert!(
            (r.difference - expected).abs() < 1e-12 && (r.high - r.low).abs() < 1e-12,
            "{r:?}"
        );
    }
}
