//! A dataset of the user's own: `images/<stem>.{png,jpg,jpeg}` and `masks/<stem>.png` under one
//! root, a TOML class file, and optional `train.txt` / `val.txt` / `test.txt` lists of stems.
//!
//! Without lists the split is by a hash of the stem (FNV-1a, 64 bit): remainder 0-7 of 10 is
//! train, 8 val, 9 test, so adding images never moves the others. Masks must be PNG: JPEG is
//! lossy, its colours and ids are not the ones painted, and a JPEG mask is rejected.
//!
//! The class file:
//!
//! ```toml
//! mask = "colors"               # or "ids"
//! ignore_colors = [[0, 0, 0]]   # mask = "colors": colours that are ignored (255)
//! ignore_ids = [0]              # mask = "ids": stored values that are ignored (255 always is)
//! [[classes]]
//! name = "grass"
//! color = [0, 102, 0]           # required for colour masks, optional for id masks
//! id = 1                        # mask = "ids": the stored value (default: the class's position)
//! ```
//!
//! Train ids are the positions in `classes`.

use crate::dataset::{IdMap, LabelEncoding, Sample};
use crate::palette::{ClassInfo, IGNORE, Palette};
use anyhow::{Context, Result, bail};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub const IMAGES_DIR: &str = "images";
pub const MASKS_DIR: &str = "masks";
pub const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ClassFileToml {
    mask: String,
    #[serde(default)]
    ignore_colors: Vec<[u8; 3]>,
    #[serde(default)]
    ignore_ids: Vec<u8>,
    classes: Vec<ClassEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ClassEntry {
    name: String,
    color: Option<[u8; 3]>,
    id: Option<u8>,
}

/// A parsed class file: the palette (train ids are positions) and how masks encode classes.
#[derive(Clone, Debug)]
pub struct ClassFile {
    pub palette: Palette,
    pub encoding: LabelEncoding,
}

/// A colour for a class given none (id masks): spread over the colour cube.
fn generated_color(i: usize) -> [u8; 3] {
    let i = i as u32;
    [
        (40 + i * 97 % 216) as u8,
        (60 + i * 57 % 196) as u8,
        (20 + (i * 151 + 80) % 236) as u8,
    ]
}

impl ClassFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("{}: cannot read class file", path.display()))?;
        Self::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let f: ClassFileToml = toml::from_str(text).map_err(|e| {
            e.to_string()
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .collect::<Vec<_>>()
                .join(" ")
        })?;
        if f.classes.is_empty() {
            return Err("no [[classes]]".into());
        }
        if f.classes.len() > 255 {
            return Err(format!("{} classes: at most 255 are supported", f.classes.len()));
        }
        match f.mask.as_str() {
            "colors" => {
                if !f.ignore_ids.is_empty() {
                    return Err("ignore_ids applies to mask = \"ids\"; use ignore_colors for colour masks".into());
                }
                let mut classes = Vec::new();
                for c in &f.classes {
                    if c.id.is_some() {
                        return Err(format!(
                            "class '{}': 'id' applies to mask = \"ids\"; colour masks use 'color'",
                            c.name
                        ));
                    }
                    let color = c
                        .color
                        .ok_or_else(|| format!("class '{}' has no color (required for mask = \"colors\")", c.name))?;
                    classes.push(ClassInfo {
                        name: c.name.clone(),
                        color,
                    });
                }
                Ok(Self {
                    palette: Palette::new(classes, f.ignore_colors)?,
                    encoding: LabelEncoding::Color,
                })
            }
            "ids" => {
                if !f.ignore_colors.is_empty() {
                    return Err("ignore_colors applies to mask = \"colors\"; use ignore_ids for id masks".into());
                }
                let mut pairs: Vec<(u8, u8)> = Vec::new();
                let mut classes = Vec::new();
                for (i, c) in f.classes.iter().enumerate() {
                    let raw = match c.id {
                        Some(v) => v,
                        None => u8::try_from(i).map_err(|_| format!("class '{}': give it an id", c.name))?,
                    };
                    if let Some(&(_, other)) = pairs.iter().find(|p| p.0 == raw) {
                        return Err(format!(
                            "classes '{}' and '{}' share the id {raw}",
                            f.classes[other as usize].name, c.name
                        ));
                    }
                    if f.ignore_ids.contains(&raw) {
                        return Err(format!("class '{}': id {raw} is also in ignore_ids", c.name));
                    }
                    pairs.push((raw, i as u8));
                    classes.push(ClassInfo {
                        name: c.name.clone(),
                        color: c.color.unwrap_or_else(|| generated_color(i)),
                    });
                }
                for &v in &f.ignore_ids {
                    pairs.push((v, IGNORE));
                }
                if !pairs.iter().any(|p| p.0 == IGNORE) {
                    pairs.push((IGNORE, IGNORE));
                }
                let palette = Palette::new(classes, vec![])
                    .map_err(|e| format!("{e} (give the classes explicit, distinct colours)"))?;
                Ok(Self {
                    palette,
                    encoding: LabelEncoding::Remap(Arc::new(IdMap::new("the class file's", &pairs))),
                })
            }
            other => Err(format!("mask = \"{other}\": expected \"colors\" or \"ids\"")),
        }
    }
}

/// FNV-1a over the stem's bytes.
fn stem_hash(stem: &str) -> u64 {
    stem.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The hash split of a stem: "train" (remainder 0-7 of 10), "val" (8) or "test" (9).
pub fn hash_split(stem: &str) -> &'static str {
    match stem_hash(stem) % 10 {
        8 => "val",
        9 => "test",
        _ => "train",
    }
}

/// Whether the root has list files (then they define the split).
pub fn has_lists(root: &Path) -> bool {
    ["train", "val", "test"]
        .iter()
        .any(|s| root.join(format!("{s}.txt")).is_file())
}

/// Stem -> extensions of the image files in `dir` (sorted).
fn stems_in(dir: &Path) -> Result<BTreeMap<String, Vec<String>>> {
    let rd = std::fs::read_dir(dir).with_context(|| format!("{}: folder missing or unreadable", dir.display()))?;
    let mut out: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for e in rd.filter_map(|e| e.ok()) {
        let p = e.path();
        let (Some(ext), Some(stem)) = (p.extension(), p.file_stem()) else {
            continue;
        };
        let ext = ext.to_string_lossy().into_owned();
        if IMAGE_EXTENSIONS.contains(&ext.as_str()) {
            out.entry(stem.to_string_lossy().into_owned()).or_default().push(ext);
        }
    }
    for exts in out.values_mut() {
        exts.sort();
    }
    Ok(out)
}

/// The pairs of `split` and the faults found while listing them (an image without its mask, a
/// JPEG mask, a mask without its image, a listed stem without an image), not stopping at the
/// first. `None` when lists define the split and this split has none (only val may be absent).
pub fn scan(root: &Path, split: &str) -> Result<Option<(Vec<Sample>, Vec<String>)>> {
    if !["train", "val", "test"].contains(&split) {
        bail!("split '{split}': expected train, val or test");
    }
    let images_dir = root.join(IMAGES_DIR);
    let masks_dir = root.join(MASKS_DIR);
    let images = stems_in(&images_dir)?;
    let masks = stems_in(&masks_dir)?;
    let mut faults = Vec::new();
    let stems: Vec<String> = if has_lists(root) {
        let list = root.join(format!("{split}.txt"));
        if !list.is_file() {
            if split == "val" {
                return Ok(None);
            }
            bail!(
                "{}: missing ({} lists define the split; train.txt and test.txt are required)",
                list.display(),
                root.display()
            );
        }
        let text = std::fs::read_to_string(&list).with_context(|| format!("{}: cannot read list", list.display()))?;
        text.lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(String::from)
            .collect()
    } else {
        for (m, exts) in &masks {
            if hash_split(m) == split && !images.contains_key(m) {
                faults.push(format!(
                    "{}: mask has no image",
                    masks_dir.join(format!("{m}.{}", exts[0])).display()
                ));
            }
        }
        images.keys().filter(|s| hash_split(s) == split).cloned().collect()
    };
    let mut out = Vec::new();
    for stem in stems {
        let image = match images.get(&stem).map(Vec::as_slice) {
            None | Some([]) => {
                faults.push(format!(
                    "{}: no image for '{stem}' (expected {stem}.png or {stem}.jpg)",
                    images_dir.display()
                ));
                continue;
            }
            Some([ext]) => images_dir.join(format!("{stem}.{ext}")),
            Some(many) => {
                faults.push(format!(
                    "{}: several images for '{stem}' ({})",
                    images_dir.display(),
                    many.join(", ")
                ));
                continue;
            }
        };
        let mask = masks_dir.join(format!("{stem}.png"));
        if !mask.is_file() {
            let lossy = masks
                .get(&stem)
                .and_then(|exts| exts.iter().find(|e| !e.eq_ignore_ascii_case("png")));
            if let Some(ext) = lossy {
                faults.push(format!(
                    "{}: JPEG masks are lossy (colours and ids change); store masks as PNG",
                    masks_dir.join(format!("{stem}.{ext}")).display()
                ));
            } else {
                faults.push(format!(
                    "{}: image has no mask (expected {})",
                    image.display(),
                    mask.display()
                ));
            }
            continue;
        }
        out.push(Sample { image, label: mask });
    }
    Ok(Some((out, faults)))
}

/// The pairs of `split` (`None`: no val list); the first listing fault is an error.
pub fn samples(root: &Path, split: &str) -> Result<Option<Vec<Sample>>> {
    let Some((out, faults)) = scan(root, split)? else {
        return Ok(None);
    };
    crate::dataset::fail_on_faults(out, &faults).map(Some)
}

/// The class file of a folder dataset: `classes_file` relative to `root` unless absolute.
pub fn class_file_path(root: &Path, classes_file: &Path) -> PathBuf {
    if classes_file.is_absolute() {
        classes_file.to_path_buf()
    } else {
        root.join(classes_file)
    }
}
