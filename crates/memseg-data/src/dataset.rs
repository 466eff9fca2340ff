//! Datasets as lists of (image, label) pairs, with labels as RUGD-style colour PNGs, train-id
//! PNGs or raw-id PNGs mapped through a table (RELLIS-3D).

use crate::io::{RawLabel, read_label, read_rgb};
use crate::palette::{IGNORE, Palette};
use anyhow::{Context, Result, bail};
use image::RgbImage;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sample {
    pub image: PathBuf,
    pub label: PathBuf,
}

/// How label files encode classes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LabelEncoding {
    /// RGB colours matched exactly against the palette (RUGD's annotations).
    Color,
    /// 8-bit train ids, 255 = ignore.
    Ids,
    /// 8-bit raw ids turned into train ids by a table (RELLIS-3D's `label_id` PNGs, id masks of
    /// a folder dataset).
    Remap(Arc<IdMap>),
}

/// A table from the values stored in single-channel label files to train ids (or [`IGNORE`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IdMap {
    /// Named in errors, e.g. "RELLIS-3D 'memseg'".
    pub name: String,
    /// `table[raw]`: the train id or [`IGNORE`]; `None` for a value outside the mapping.
    pub table: Vec<Option<u8>>,
    /// Map values outside the mapping to [`IGNORE`] instead of failing.
    pub unknown_to_ignore: bool,
}

impl IdMap {
    /// A mapping from (raw, train id) pairs; every other raw value is unknown.
    pub fn new(name: &str, pairs: &[(u8, u8)]) -> Self {
        let mut table = vec![None; 256];
        for &(raw, tid) in pairs {
            table[raw as usize] = Some(tid);
        }
        Self {
            name: name.to_string(),
            table,
            unknown_to_ignore: false,
        }
    }

    /// The train id of a stored value; `None` if it is outside the mapping and not forced to ignore.
    pub fn map(&self, raw: u8) -> Option<u8> {
        self.table
            .get(raw as usize)
            .copied()
            .flatten()
            .or(self.unknown_to_ignore.then_some(IGNORE))
    }
}

/// A stored label value: a colour (colour masks) or a single-channel value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LabelValue {
    Color([u8; 3]),
    Id(u8),
}

impl std::fmt::Display for LabelValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LabelValue::Color(c) => write!(f, "colour ({}, {}, {})", c[0], c[1], c[2]),
            LabelValue::Id(v) => write!(f, "id {v}"),
        }
    }
}

/// A label value outside the class table: how many pixels of one file hold it, and the first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Unknown {
    pub value: LabelValue,
    pub pixels: usize,
    pub first: (u32, u32),
}

/// A label file turned into train ids; unknown values are [`IGNORE`] in `ids` and listed in
/// `unknown` in order of first appearance.
#[derive(Clone, Debug)]
pub struct LabelDecode {
    pub width: u32,
    pub height: u32,
    pub ids: Vec<u8>,
    pub unknown: Vec<Unknown>,
}

/// Tallies unknown values in order of first appearance.
#[derive(Default)]
struct UnknownTally {
    list: Vec<Unknown>,
    index: HashMap<LabelValue, usize>,
}

impl UnknownTally {
    fn add(&mut self, value: LabelValue, x: u32, y: u32) {
        match self.index.get(&value) {
            Some(&i) => self.list[i].pixels += 1,
            None => {
                self.index.insert(value, self.list.len());
                self.list.push(Unknown {
                    value,
                    pixels: 1,
                    first: (x, y),
                });
            }
        }
    }
}

/// One decoded pair: RGB image and one train id per pixel.
#[derive(Clone, Debug)]
pub struct Decoded {
    pub image: RgbImage,
    pub labels: Vec<u8>,
}

#[derive(Clone, Debug)]
pub struct SegDataset {
    pub root: PathBuf,
    pub samples: Vec<Sample>,
    pub palette: Palette,
    pub encoding: LabelEncoding,
}

/// Reads a list file of "image label" lines relative to `root`. Errors name the list and line.
pub fn read_list(root: &Path, list: &Path) -> Result<Vec<Sample>> {
    read_list_with(list, |p| root.join(p))
}

/// Reads a list file of "image label" lines, each path placed by `resolve`.
pub fn read_list_with(list: &Path, resolve: impl Fn(&str) -> PathBuf) -> Result<Vec<Sample>> {
    let text = std::fs::read_to_string(list).with_context(|| format!("{}: cannot read list file", list.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        if parts.len() != 2 {
            bail!("{}:{}: expected 'image label', found '{line}'", list.display(), n + 1);
        }
        out.push(Sample {
            image: resolve(parts[0]),
            label: resolve(parts[1]),
        });
    }
    if out.is_empty() {
        bail!("{}: list file has no entries", list.display());
    }
    Ok(out)
}

/// The samples of a listing, or its first fault as the error (`memseg data check` lists all).
pub fn fail_on_faults(samples: Vec<Sample>, faults: &[String]) -> Result<Vec<Sample>> {
    if let Some(f) = faults.first() {
        if faults.len() > 1 {
            bail!(
                "{f} (and {} more faults; `memseg data check` lists them all)",
                faults.len() - 1
            );
        }
        bail!("{f}");
    }
    Ok(samples)
}

/// Colour label image to train ids by exact palette match; unknown colours become [`IGNORE`]
/// and are listed.
pub fn decode_colors(img: &RgbImage, palette: &Palette) -> LabelDecode {
    let mut ids = Vec::with_capacity((img.width() * img.height()) as usize);
    let mut tally = UnknownTally::default();
    // Labels are large flat regions: remember the last colour looked up.
    let mut last: Option<([u8; 3], Option<u8>)> = None;
    for (x, y, p) in img.enumerate_pixels() {
        let id = match last {
            Some((c, id)) if c == p.0 => id,
            _ => {
                let id = palette.id_of(p.0);
                last = Some((p.0, id));
                id
            }
        };
        match id {
            Some(id) => ids.push(id),
            None => {
                tally.add(LabelValue::Color(p.0), x, y);
                ids.push(IGNORE);
            }
        }
    }
    LabelDecode {
        width: img.width(),
        height: img.height(),
        ids,
        unknown: tally.list,
    }
}

/// Single-channel values to train ids through `map` (`None`: values are train ids already, valid
/// below `classes` or 255); others become [`IGNORE`] and are listed.
pub fn decode_ids(width: u32, height: u32, raw: Vec<u8>, classes: usize, map: Option<&IdMap>) -> LabelDecode {
    let mut tally = UnknownTally::default();
    let mut ids = raw;
    for (i, v) in ids.iter_mut().enumerate() {
        let mapped = match map {
            Some(m) => m.map(*v),
            None => ((*v as usize) < classes || *v == IGNORE).then_some(*v),
        };
        match mapped {
            Some(t) => *v = t,
            None => {
                tally.add(LabelValue::Id(*v), i as u32 % width.max(1), i as u32 / width.max(1));
                *v = IGNORE;
            }
        }
    }
    LabelDecode {
        width,
        height,
        ids,
        unknown: tally.list,
    }
}

/// The error for the unknown values of a decoded label file, if any.
pub fn unknown_error(path: &Path, unknown: &[Unknown], table: &str) -> Result<()> {
    if let Some(u) = unknown.first() {
        let total: usize = unknown.iter().map(|u| u.pixels).sum();
        bail!(
            "{}: {} is not in {table} ({} pixels, first at x={}, y={}; {total} unknown pixels in all)",
            path.display(),
            u.value,
            u.pixels,
            u.first.0,
            u.first.1
        );
    }
    Ok(())
}

/// Colour label image to train ids by exact palette match. Unknown colours are an error naming
/// the file, the colour, its pixel count and its first position.
pub fn colors_to_ids(path: &Path, img: &RgbImage, palette: &Palette) -> Result<Vec<u8>> {
    let d = decode_colors(img, palette);
    unknown_error(path, &d.unknown, "the palette")?;
    Ok(d.ids)
}

impl SegDataset {
    pub fn from_list(root: &Path, list: &Path, palette: Palette, encoding: LabelEncoding) -> Result<Self> {
        let samples = read_list(root, list)?;
        Ok(Self {
            root: root.to_path_buf(),
            samples,
            palette,
            encoding,
        })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn num_classes(&self) -> usize {
        self.palette.num_classes()
    }

    /// What a label file's values are checked against, for messages.
    pub fn table_name(&self) -> String {
        match &self.encoding {
            LabelEncoding::Color => "the palette".into(),
            LabelEncoding::Ids => format!("the train ids 0..{} or 255", self.num_classes().saturating_sub(1)),
            LabelEncoding::Remap(m) => format!("the {} id mapping", m.name),
        }
    }

    /// Decodes a label file as this dataset's encoding says. An error when the file's kind
    /// (colour or single-channel) is the wrong one; unknown values are listed, not an error.
    pub fn decode_label(&self, path: &Path, raw: RawLabel) -> Result<LabelDecode> {
        Ok(match (raw, &self.encoding) {
            (RawLabel::Color(c), LabelEncoding::Color) => decode_colors(&c, &self.palette),
            (RawLabel::Color(_), _) => bail!(
                "{}: expected a single-channel id PNG, found a colour image",
                path.display()
            ),
            (RawLabel::Ids { .. }, LabelEncoding::Color) => bail!(
                "{}: expected a colour label PNG, found a single-channel image",
                path.display()
            ),
            (RawLabel::Ids { width, height, ids }, LabelEncoding::Ids) => {
                decode_ids(width, height, ids, self.num_classes(), None)
            }
            (RawLabel::Ids { width, height, ids }, LabelEncoding::Remap(m)) => {
                decode_ids(width, height, ids, self.num_classes(), Some(m))
            }
        })
    }

    /// Decodes sample `i`, checking that image and label agree in size and that every label
    /// value is a known class or ignore.
    pub fn load(&self, i: usize) -> Result<Decoded> {
        let s = &self.samples[i];
        let image = read_rgb(&s.image)?;
        let d = self.decode_label(&s.label, read_label(&s.label)?)?;
        unknown_error(&s.label, &d.unknown, &self.table_name())?;
        let (lw, lh) = (d.width, d.height);
        if (lw, lh) != image.dimensions() {
            bail!(
                "{}: label is {lw}x{lh} but its image {} is {}x{}",
                s.label.display(),
                s.image.display(),
                image.width(),
                image.height()
            );
        }
        Ok(Decoded { image, labels: d.ids })
    }
}
