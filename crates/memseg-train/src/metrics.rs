//! Confusion matrix and the segmentation scores computed from it.

use serde::{Deserialize, Serialize};

/// How classes with no ground-truth and no predicted pixel enter the mean IoU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MiouConvention {
    /// The official MemSeg code: IoU = I / (U + 1e-10), mean over all classes, so such a class
    /// counts as 0.
    Official,
    /// mmsegmentation: such classes are NaN and skipped (nanmean).
    Present,
    /// RELLIS-3D benchmark: class 0 (void and dirt merged) is ignored; the mean runs over all
    /// rows with row 0 scored 0 (the README table's "mean over 19").
    Rellis19,
    /// RELLIS-3D benchmark, mean over the 18 real classes (rows 1..).
    Rellis18,
}

impl MiouConvention {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "official" => Some(Self::Official),
            "present" => Some(Self::Present),
            "rellis19" => Some(Self::Rellis19),
            "rellis18" => Some(Self::Rellis18),
            _ => None,
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Self::Official => "official (classes absent from GT and prediction count as 0)",
            Self::Present => "present (classes absent from GT and prediction skipped, as mmsegmentation)",
            Self::Rellis19 => "rellis19 (class 0 ignored, mean over all rows with row 0 = 0, as the RELLIS-3D table)",
            Self::Rellis18 => "rellis18 (class 0 ignored, mean over the other classes)",
        }
    }
}

/// counts[gt * k + pred]; pixels labelled 255 (or any id >= k) are not counted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfusionMatrix {
    pub classes: usize,
    pub counts: Vec<u64>,
}

impl ConfusionMatrix {
    pub fn new(classes: usize) -> Self {
        Self {
            classes,
            counts: vec![0; classes * classes],
        }
    }

    pub fn add(&mut self, gt: &[u8], pred: &[u8]) {
        assert_eq!(gt.len(), pred.len(), "ground truth and prediction sizes differ");
        let k = self.classes;
        for (&g, &p) in gt.iter().zip(pred) {
            let (g, p) = (g as usize, p as usize);
            if g < k && p < k {
                self.counts[g * k + p] += 1;
            }
        }
    }

    pub fn merge(&mut self, other: &Self) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
    }

    fn row(&self, c: usize) -> u64 {
        self.counts[c * self.classes..(c + 1) * self.classes].iter().sum()
    }

    fn col(&self, c: usize) -> u64 {
        (0..self.classes).map(|g| self.counts[g * self.classes + c]).sum()
    }

    /// IoU per class; `None` where the class has neither ground truth nor prediction.
    pub fn iou(&self) -> Vec<Option<f64>> {
        (0..self.classes)
            .map(|c| {
                let i = self.counts[c * self.classes + c];
                let u = self.row(c) + self.col(c) - i;
                (u > 0).then(|| i as f64 / u as f64)
            })
            .collect()
    }

    /// Accuracy per class (recall); `None` where the class has no ground truth.
    pub fn class_accuracy(&self) -> Vec<Option<f64>> {
        (0..self.classes)
            .map(|c| {
                let t = self.row(c);
                (t > 0).then(|| self.counts[c * self.classes + c] as f64 / t as f64)
            })
            .collect()
    }

    pub fn miou(&self, convention: MiouConvention) -> f64 {
        self.under(convention).mean_iou(convention)
    }

    pub fn macc(&self, convention: MiouConvention) -> f64 {
        let cm = self.under(convention);
        mean_under(&cm.class_accuracy(), convention)
    }

    /// The matrix a convention scores: the RELLIS ones drop every pixel whose ground truth is
    /// class 0 and score row 0 as 0.
    fn under(&self, convention: MiouConvention) -> ConfusionMatrix {
        let mut cm = self.clone();
        if matches!(convention, MiouConvention::Rellis19 | MiouConvention::Rellis18) {
            for p in 0..self.classes {
                cm.counts[p] = 0;
            }
        }
        cm
    }

    fn mean_iou(&self, convention: MiouConvention) -> f64 {
        mean_under(&self.iou(), convention)
    }

    /// Overall pixel accuracy.
    pub fn aacc(&self) -> f64 {
        let total: u64 = self.counts.iter().sum();
        let correct: u64 = (0..self.classes).map(|c| self.counts[c * self.classes + c]).sum();
        if total == 0 { 0.0 } else { correct as f64 / total as f64 }
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}

fn mean_under(values: &[Option<f64>], convention: MiouConvention) -> f64 {
    match convention {
        MiouConvention::Official => values.iter().map(|v| v.unwrap_or(0.0)).sum::<f64>() / values.len().max(1) as f64,
        MiouConvention::Rellis19 => {
            values.iter().skip(1).map(|v| v.unwrap_or(0.0)).sum::<f64>() / values.len().max(1) as f64
        }
        MiouConvention::Rellis18 => {
            values.iter().skip(1).map(|v| v.unwrap_or(0.0)).sum::<f64>() / values.len().saturating_sub(1).max(1) as f64
        }
        MiouConvention::Present => {
            let present: Vec<f64> = values.iter().flatten().copied().collect();
            if present.is_empty() {
                0.0
            } else {
                present.iter().sum::<f64>() / present.len() as f64
            }
        }
    }
}

/// Scores of one evaluation, ready to print or serialise.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Scores {
    pub convention: MiouConvention,
    pub miou: f64,
    pub macc: f64,
    pub aacc: f64,
    pub per_class_iou: Vec<Option<f64>>,
    pub class_names: Vec<String>,
}

impl Scores {
    pub fn from_matrix(cm: &ConfusionMatrix, convention: MiouConvention, class_names: Vec<String>) -> Self {
        Self {
            convention,
            miou: cm.miou(convention),
            macc: cm.macc(convention),
            aacc: cm.aacc(),
            per_class_iou: cm.iou(),
            class_names,
        }
    }

    /// A Markdown table of per-class IoU (classes with no pixels at all shown as "-").
    pub fn class_table(&self) -> String {
        let mut s = String::from("| class | IoU (%) |\n|---|---|\n");
        for (name, iou) in self.class_names.iter().zip(&self.per_class_iou) {
            match iou {
                Some(v) => s.push_str(&format!("| {name} | {:.2} |\n", 100.0 * v)),
                None => s.push_str(&format!("| {name} | - |\n")),
            }
        }
        s
    }
}

/// Mean and sample standard deviation (NaN for fewer than two values), for spreads over runs.
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        f64::NAN
    };
    (m, sd)
}
