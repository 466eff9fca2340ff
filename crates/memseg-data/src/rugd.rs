//! RUGD as its authors ship it: `RUGD_frames-with-annotations/<seq>/<seq>_NNNNN.png` and colour
//! labels under `RUGD_annotations/<seq>/` with the same names, split by sequence.

use crate::dataset::Sample;
use crate::synth::{FRAMES_DIR, LABELS_DIR};
use anyhow::{Result, bail};
use std::path::Path;

/// The sequence split most loaders use (docs/reference-facts.md, "RUGD"): 4,779 / 733 / 1,924 frames.
pub const TRAIN: [&str; 12] = [
    "park-2", "trail", "trail-3", "trail-4", "trail-6", "trail-9", "trail-10", "trail-11", "trail-12", "trail-14",
    "trail-15", "village",
];
pub const VAL: [&str; 2] = ["park-8", "trail-5"];
pub const TEST: [&str; 4] = ["creek", "park-1", "trail-7", "trail-13"];

/// Which published split: the standard one, or GA-Nav's, whose val and test lists are swapped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RugdSplit {
    Standard,
    GaNav,
}

impl RugdSplit {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "standard" => Some(Self::Standard),
            "ganav" => Some(Self::GaNav),
            _ => None,
        }
    }

    pub fn sequences(self, split: &str) -> Result<&'static [&'static str]> {
        Ok(match (self, split) {
            (_, "train") => &TRAIN,
            (Self::Standard, "val") | (Self::GaNav, "test") => &VAL,
            (Self::Standard, "test") | (Self::GaNav, "val") => &TEST,
            (_, other) => bail!("RUGD split '{other}': expected train, val or test"),
        })
    }
}

/// Every (frame, label) pair of `split`, and the faults found while listing them (a missing
/// sequence folder, a frame without its label, a label without its frame), not stopping at the first.
pub fn scan(root: &Path, split: &str, variant: RugdSplit) -> Result<(Vec<Sample>, Vec<String>)> {
    let (mut out, mut faults) = (Vec::new(), Vec::new());
    let listing = |dir: &Path| -> Result<Vec<String>> {
        let mut names: Vec<String> = std::fs::read_dir(dir)?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".png") || n.ends_with(".jpg"))
            .collect();
        names.sort();
        Ok(names)
    };
    for seq in variant.sequences(split)? {
        let frames = root.join(FRAMES_DIR).join(seq);
        let labels = root.join(LABELS_DIR).join(seq);
        let Ok(names) = listing(&frames) else {
            faults.push(format!(
                "{}: RUGD sequence folder missing or unreadable",
                frames.display()
            ));
            continue;
        };
        if names.is_empty() {
            faults.push(format!("{}: RUGD sequence folder holds no frames", frames.display()));
        }
        for n in &names {
            let label = labels.join(Path::new(n).with_extension("png"));
            if !label.exists() {
                faults.push(format!(
                    "{}: frame has no label (expected {})",
                    frames.join(n).display(),
                    label.display()
                ));
                continue;
            }
            out.push(Sample {
                image: frames.join(n),
                label,
            });
        }
        let stems: std::collections::HashSet<&std::ffi::OsStr> =
            names.iter().filter_map(|n| Path::new(n).file_stem()).collect();
        for l in listing(&labels).unwrap_or_default() {
            if !stems.contains(Path::new(&l).file_stem().unwrap_or_default()) {
                faults.push(format!("{}: label has no frame", labels.join(&l).display()));
            }
        }
    }
    Ok((out, faults))
}

/// Every (frame, label) pair of `split`. A missing sequence folder or a frame without its label
/// is an error naming the path.
pub fn samples(root: &Path, split: &str, variant: RugdSplit) -> Result<Vec<Sample>> {
    let (out, faults) = scan(root, split, variant)?;
    crate::dataset::fail_on_faults(out, &faults)
}
