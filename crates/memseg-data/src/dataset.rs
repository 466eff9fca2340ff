//! Datasets as lists of (image, label) pairs, with labels as RUGD-style colour PNGs or id PNGs.

use crate::io::{RawLabel, read_label, read_rgb};
use crate::palette::{IGNORE, Palette};
use anyhow::{Context, Result, bail};
use image::RgbImage;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sample {
    pub image: PathBuf,
    pub label: PathBuf,
}

/// How label files encode classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelEncoding {
    /// RGB colours matched exactly against the palette (RUGD's annotations).
    Color,
    /// 8-bit train ids, 255 = ignore.
    Ids,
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
            image: root.join(parts[0]),
            label: root.join(parts[1]),
        });
    }
    if out.is_empty() {
        bail!("{}: list file has no entries", list.display());
    }
    Ok(out)
}

/// Colour label image to train ids by exact palette match. Unknown colours are an error naming
/// the file, the colour, its pixel count and its first position.
pub fn colors_to_ids(path: &Path, img: &RgbImage, palette: &Palette) -> Result<Vec<u8>> {
    let mut ids = Vec::with_capacity((img.width() * img.height()) as usize);
    let mut unknown: Option<([u8; 3], usize, (u32, u32))> = None;
    let mut unknown_total = 0usize;
    for (x, y, p) in img.enumerate_pixels() {
        match palette.id_of(p.0) {
            Some(id) => ids.push(id),
            None => {
                unknown_total += 1;
                match &mut unknown {
                    Some((c, n, _)) if *c == p.0 => *n += 1,
                    None => unknown = Some((p.0, 1, (x, y))),
                    _ => {}
                }
                ids.push(IGNORE);
            }
        }
    }
    if let Some((c, n, (x, y))) = unknown {
        bail!(
            "{}: colour ({}, {}, {}) is not in the palette ({n} pixels, first at x={x}, y={y}; {unknown_total} unknown pixels in all)",
            path.display(),
            c[0],
            c[1],
            c[2]
        );
    }
    Ok(ids)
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

    /// Decodes sample `i`, checking that image and label agree in size and that every label
    /// value is a known class or ignore.
    pub fn load(&self, i: usize) -> Result<Decoded> {
        let s = &self.samples[i];
        let image = read_rgb(&s.image)?;
        let (lw, lh, labels) = match read_label(&s.label)? {
            RawLabel::Color(c) => {
                if self.encoding == LabelEncoding::Ids {
                    bail!(
                        "{}: expected a single-channel id PNG, found a colour image",
                        s.label.display()
                    );
                }
                (c.width(), c.height(), colors_to_ids(&s.label, &c, &self.palette)?)
            }
            RawLabel::Ids { width, height, ids } => {
                if self.encoding == LabelEncoding::Color {
                    bail!(
                        "{}: expected a colour label PNG, found a single-channel image",
                        s.label.display()
                    );
                }
                let k = self.num_classes() as u8;
                if let Some(bad) = ids.iter().find(|&&v| v >= k && v != IGNORE) {
                    bail!(
                        "{}: label id {bad} is outside 0..{} and not 255",
                        s.label.display(),
                        k - 1
                    );
                }
                (width, height, ids)
            }
        };
        if (lw, lh) != image.dimensions() {
            bail!(
                "{}: label is {lw}x{lh} but its image {} is {}x{}",
                s.label.display(),
                s.image.display(),
                image.width(),
                image.height()
            );
        }
        Ok(Decoded { image, labels })
    }
}
