//! RELLIS-3D as its authors ship it: `Rellis-3D/<seq>/pylon_camera_node/<frame>.jpg` images and
//! `Rellis-3D/<seq>/pylon_camera_node_label_id/<frame>.png` raw-id labels, split by the official
//! `train.lst` / `val.lst` / `test.lst` files ("image label" lines relative to `Rellis-3D/`).
//!
//! Raw ids are not contiguous; [`id_map`] turns them into the 19 train ids of MemSeg's table
//! (docs/reference-facts.md, "Label mappings") or of the RELLIS benchmark's.

use crate::dataset::{IdMap, Sample};
use crate::palette::{ClassInfo, IGNORE, Palette};
use anyhow::{Result, bail};
use std::path::{Path, PathBuf};

/// The folder the distribution unpacks to; `root` may be it or the folder holding it.
pub const DATA_DIR: &str = "Rellis-3D";
pub const IMAGE_DIR: &str = "pylon_camera_node";
pub const LABEL_DIR: &str = "pylon_camera_node_label_id";
/// Where MemSeg keeps the split files (`Rellis_3D_list/{train,val,test}.lst`).
pub const LIST_DIR: &str = "Rellis_3D_list";

/// raw id, train id, name, RGB: MemSeg's table (`data/rellis/rellis_colors.txt`).
pub const CLASSES: [(u8, u8, &str, [u8; 3]); 19] = [
    (1, 0, "dirt", [108, 64, 20]),
    (3, 1, "grass", [0, 102, 0]),
    (4, 2, "tree", [0, 255, 0]),
    (5, 3, "pole", [0, 153, 153]),
    (6, 4, "water", [0, 128, 255]),
    (7, 5, "sky", [0, 0, 255]),
    (8, 6, "vehicle", [255, 255, 0]),
    (9, 7, "object", [255, 0, 127]),
    (10, 8, "asphalt", [64, 64, 64]),
    (12, 9, "building", [255, 0, 0]),
    (15, 10, "log", [102, 0, 0]),
    (17, 11, "person", [204, 153, 255]),
    (18, 12, "fence", [102, 0, 204]),
    (19, 13, "bush", [255, 153, 204]),
    (23, 14, "concrete", [170, 170, 170]),
    (27, 15, "barrier", [41, 121, 255]),
    (31, 16, "puddle", [134, 255, 239]),
    (33, 17, "mud", [99, 66, 34]),
    (34, 18, "rubble", [110, 22, 138]),
];

/// The raw id of void.
pub const VOID: u8 = 0;

/// Which raw id -> train id table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RellisMapping {
    /// MemSeg's: void (0) -> 255, dirt (1) -> 0, 3..34 -> 1..18 as [`CLASSES`].
    Memseg,
    /// The RELLIS benchmark's (HRNet `rellis.py`): void and dirt merged into class 0, which is
    /// ignored (255 here), 3..34 -> 1..18 as MemSeg's, plus 29, 30 -> 1 (grass) and 32 -> 4 (water).
    Benchmark,
}

impl RellisMapping {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "memseg" => Some(Self::Memseg),
            "benchmark" => Some(Self::Benchmark),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Memseg => "memseg",
            Self::Benchmark => "benchmark",
        }
    }
}

/// The raw id -> train id table. `void_as_dirt` reproduces the official MemSeg evaluation quirk
/// (`cal_acc` skips the void -> 255 step, so void is scored as dirt); it only exists for the
/// MemSeg mapping. `unknown_to_ignore` maps raw ids outside the table to 255 instead of failing.
pub fn id_map(mapping: RellisMapping, void_as_dirt: bool, unknown_to_ignore: bool) -> Result<IdMap> {
    let mut pairs: Vec<(u8, u8)> = CLASSES.iter().map(|&(raw, tid, _, _)| (raw, tid)).collect();
    match mapping {
        RellisMapping::Memseg => pairs.push((VOID, if void_as_dirt { 0 } else { IGNORE })),
        RellisMapping::Benchmark => {
            if void_as_dirt {
                bail!(
                    "scoring void as dirt is a quirk of MemSeg's evaluation: it applies to the 'memseg' RELLIS mapping only"
                );
            }
            pairs.retain(|&(raw, _)| raw != 1);
            pairs.extend([(VOID, IGNORE), (1, IGNORE), (29, 1), (30, 1), (32, 4)]);
        }
    }
    let mut name = format!("RELLIS-3D '{}'", mapping.name());
    if void_as_dirt {
        name.push_str(" (void scored as dirt)");
    }
    let mut m = IdMap::new(&name, &pairs);
    m.unknown_to_ignore = unknown_to_ignore;
    Ok(m)
}

/// The 19-class palette; void (0, 0, 0) is ignore. Under the benchmark mapping class 0 holds
/// void and dirt merged and is never supervised; it keeps dirt's colour.
pub fn palette(mapping: RellisMapping) -> Palette {
    let classes = CLASSES
        .iter()
        .map(|&(_, tid, name, color)| ClassInfo {
            name: if tid == 0 && mapping == RellisMapping::Benchmark {
                "void-dirt".to_string()
            } else {
                name.to_string()
            },
            color,
        })
        .collect();
    Palette::new(classes, vec![[0, 0, 0]]).expect("RELLIS table is consistent")
}

/// The folder holding the sequences: `root/Rellis-3D` when it exists, else `root`.
pub fn data_dir(root: &Path) -> PathBuf {
    let d = root.join(DATA_DIR);
    if d.is_dir() { d } else { root.to_path_buf() }
}

/// The split file of `split`, searched in `root`, `root/Rellis_3D_list` and the data folder.
pub fn find_list(root: &Path, split: &str) -> Option<PathBuf> {
    let name = format!("{split}.lst");
    [
        root.join(&name),
        root.join(LIST_DIR).join(&name),
        data_dir(root).join(&name),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

/// Reads a `.lst` file: "image label" per line, relative to the data folder (a leading
/// `Rellis-3D/` is accepted too). Errors name the list and line.
pub fn read_lst(root: &Path, list: &Path) -> Result<Vec<Sample>> {
    let base = data_dir(root);
    crate::dataset::read_list_with(list, |p| {
        let rel = Path::new(p);
        base.join(rel.strip_prefix(DATA_DIR).unwrap_or(rel))
    })
}

/// The official split as frame ranges (docs/reference-facts.md, "RELLIS-3D"), used when no
/// `.lst` file is there: (sequence, first frame, last frame), inclusive.
pub fn frame_ranges(split: &str) -> Result<&'static [(&'static str, u32, u32)]> {
    const TRAIN: [(&str, u32, u32); 4] = [
        ("00000", 308, 1705),
        ("00002", 0, 2157),
        ("00003", 0, u32::MAX),
        ("00004", 0, u32::MAX),
    ];
    const VAL: [(&str, u32, u32); 2] = [("00000", 1707, 2397), ("00001", 1048, 2318)];
    const TEST: [(&str, u32, u32); 3] = [("00000", 0, 306), ("00001", 0, 1046), ("00002", 2159, 4145)];
    Ok(match split {
        "train" => &TRAIN,
        "val" => &VAL,
        "test" => &TEST,
        other => bail!("RELLIS-3D split '{other}': expected train, val or test"),
    })
}

/// The frame number of a RELLIS file name, `frame000308-1581624683_550` -> 308.
pub fn frame_number(stem: &str) -> Option<u32> {
    let digits = stem.strip_prefix("frame")?.split('-').next()?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The pairs of `split` and the faults found while listing them (a missing sequence folder, a
/// frame without its label, a name without a frame number), not stopping at the first. With a
/// `.lst` file its pairs are taken as they are (missing files show when they are read).
pub fn scan(root: &Path, split: &str) -> Result<(Vec<Sample>, Vec<String>)> {
    if let Some(list) = find_list(root, split) {
        return Ok((read_lst(root, &list)?, Vec::new()));
    }
    let ranges = frame_ranges(split)?;
    let base = data_dir(root);
    let (mut out, mut faults) = (Vec::new(), Vec::new());
    let mut seqs: Vec<&str> = ranges.iter().map(|r| r.0).collect();
    seqs.dedup();
    for seq in seqs {
        let frames = base.join(seq).join(IMAGE_DIR);
        let Ok(rd) = std::fs::read_dir(&frames) else {
            faults.push(format!(
                "{}: RELLIS-3D sequence folder missing or unreadable",
                frames.display()
            ));
            continue;
        };
        let mut names: Vec<String> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".jpg") || n.ends_with(".png"))
            .collect();
        names.sort();
        for n in names {
            let stem = Path::new(&n)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let Some(f) = frame_number(&stem) else {
                faults.push(format!(
                    "{}: cannot tell the frame number (expected 'frameNNNNNN-...')",
                    frames.join(&n).display()
                ));
                continue;
            };
            if !ranges.iter().any(|&(s, lo, hi)| s == seq && (lo..=hi).contains(&f)) {
                continue;
            }
            let label = base.join(seq).join(LABEL_DIR).join(format!("{stem}.png"));
            if !label.is_file() {
                faults.push(format!(
                    "{}: frame has no label (expected {})",
                    frames.join(&n).display(),
                    label.display()
                ));
                continue;
            }
            out.push(Sample {
                image: frames.join(&n),
                label,
            });
        }
    }
    if out.is_empty() && faults.is_empty() {
        bail!(
            "{}: no RELLIS-3D frames of the {split} split (and no {split}.lst in {} or {})",
            base.display(),
            root.display(),
            root.join(LIST_DIR).display()
        );
    }
    Ok((out, faults))
}

/// The pairs of `split`; the first listing fault is an error.
pub fn samples(root: &Path, split: &str) -> Result<Vec<Sample>> {
    let (out, faults) = scan(root, split)?;
    crate::dataset::fail_on_faults(out, &faults)
}
