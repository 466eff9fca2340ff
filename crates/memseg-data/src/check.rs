//! Checking a whole dataset: every pair of every split is read, every fault collected (missing
//! or unreadable files, size mismatches, label values outside the class table), and the pixels
//! of each class counted, from which a class-weight vector is suggested.

use crate::dataset::{LabelValue, SegDataset};
use crate::io::{read_label, read_rgb};
use crate::palette::IGNORE;
use rayon::prelude::*;
use std::path::PathBuf;

/// A label value outside the class table over a whole split.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnknownSummary {
    pub value: LabelValue,
    pub pixels: u64,
    pub files: usize,
    pub first_file: PathBuf,
    pub first_at: (u32, u32),
}

/// One split's result.
#[derive(Clone, Debug)]
pub struct SplitReport {
    pub name: String,
    pub pairs: usize,
    /// Pairs that loaded without any fault.
    pub good_pairs: usize,
    /// Pixels of each train id, over every label that could be decoded.
    pub pixels: Vec<u64>,
    pub ignored: u64,
    pub unknown: Vec<UnknownSummary>,
    /// Every fault, each naming its file, in sample order.
    pub faults: Vec<String>,
}

impl SplitReport {
    /// Every fault of the split, the unknown label values included (one line per value).
    pub fn all_faults(&self, table: &str) -> Vec<String> {
        let mut out = self.faults.clone();
        for u in &self.unknown {
            out.push(format!(
                "{}: {} is not in {table}: {} pixels in {} file{} of {} (first here, at x={}, y={})",
                u.first_file.display(),
                u.value,
                u.pixels,
                u.files,
                if u.files == 1 { "" } else { "s" },
                self.name,
                u.first_at.0,
                u.first_at.1
            ));
        }
        out
    }

    /// Fraction of the labelled (not ignored) pixels in each class.
    pub fn frequencies(&self) -> Vec<f64> {
        let total: u64 = self.pixels.iter().sum();
        self.pixels
            .iter()
            .map(|&p| if total == 0 { 0.0 } else { p as f64 / total as f64 })
            .collect()
    }
}

struct PairResult {
    faults: Vec<String>,
    pixels: Vec<u64>,
    ignored: u64,
    unknown: Vec<crate::dataset::Unknown>,
}

fn check_pair(ds: &SegDataset, i: usize) -> PairResult {
    let s = &ds.samples[i];
    let mut r = PairResult {
        faults: Vec::new(),
        pixels: vec![0; ds.num_classes()],
        ignored: 0,
        unknown: Vec::new(),
    };
    let image = read_rgb(&s.image).map_err(|e| r.faults.push(format!("{e:#}"))).ok();
    let label = read_label(&s.label)
        .and_then(|raw| ds.decode_label(&s.label, raw))
        .map_err(|e| r.faults.push(format!("{e:#}")))
        .ok();
    let Some(label) = label else { return r };
    if let Some(img) = &image
        && img.dimensions() != (label.width, label.height)
    {
        r.faults.push(format!(
            "{}: label is {}x{} but its image {} is {}x{}",
            s.label.display(),
            label.width,
            label.height,
            s.image.display(),
            img.width(),
            img.height()
        ));
    }
    for &v in &label.ids {
        match r.pixels.get_mut(v as usize) {
            Some(n) => *n += 1,
            None => r.ignored += u64::from(v == IGNORE),
        }
    }
    // Unknown values were counted as ignore above; they are reported on their own.
    r.ignored -= label.unknown.iter().map(|u| u.pixels as u64).sum::<u64>();
    r.unknown = label.unknown;
    r
}

/// Reads every pair of `ds` (in parallel) and collects its faults, `listing_faults` (those found
/// while listing the split) first.
pub fn check_split(name: &str, ds: &SegDataset, listing_faults: Vec<String>) -> SplitReport {
    let results: Vec<PairResult> = (0..ds.len()).into_par_iter().map(|i| check_pair(ds, i)).collect();
    let mut report = SplitReport {
        name: name.to_string(),
        pairs: ds.len(),
        good_pairs: 0,
        pixels: vec![0; ds.num_classes()],
        ignored: 0,
        unknown: Vec::new(),
        faults: listing_faults,
    };
    for (i, r) in results.into_iter().enumerate() {
        if r.faults.is_empty() && r.unknown.is_empty() {
            report.good_pairs += 1;
        }
        report.faults.extend(r.faults);
        for (a, b) in report.pixels.iter_mut().zip(&r.pixels) {
            *a += b;
        }
        report.ignored += r.ignored;
        for u in r.unknown {
            match report.unknown.iter_mut().find(|s| s.value == u.value) {
                Some(s) => {
                    s.pixels += u.pixels as u64;
                    s.files += 1;
                }
                None => report.unknown.push(UnknownSummary {
                    value: u.value,
                    pixels: u.pixels as u64,
                    files: 1,
                    first_file: ds.samples[i].label.clone(),
                    first_at: u.first,
                }),
            }
        }
    }
    report
}

/// ENet's class weighting (Paszke et al. 2016): w_c = 1 / ln(1.02 + p_c), p_c the fraction of
/// labelled pixels in class c. Bounded by 1 / ln(1.02) = 50.5, which a class without pixels gets:
/// it has no ground-truth pixel to weight, so the value has no effect on the loss.
pub fn enet_class_weights(pixels: &[u64]) -> Vec<f32> {
    let total: u64 = pixels.iter().sum();
    pixels
        .iter()
        .map(|&p| {
            let f = if total == 0 { 0.0 } else { p as f64 / total as f64 };
            (1.0 / (1.02 + f).ln()) as f32
        })
        .collect()
}

/// The TOML line `train.class_weights` accepts, four decimals.
pub fn class_weights_toml(weights: &[f32]) -> String {
    let v: Vec<String> = weights.iter().map(|w| format!("{w:.4}")).collect();
    format!("class_weights = [{}]", v.join(", "))
}
