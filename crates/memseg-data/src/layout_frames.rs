//! Synthetic frames written in the file layout of RUGD (colour PNG labels) or RELLIS-3D (JPEG
//! images, raw-id PNG labels), opened as the dataset the real tree would give: what the training
//! loader's benchmark (`memseg data bench`) reads, so that it decodes the formats it meets.

use crate::dataset::{LabelEncoding, Sample, SegDataset};
use crate::io::{atomic_write, encode_png_gray, write_png_rgb};
use crate::palette::{IGNORE, Palette};
use crate::rellis::{self, RellisMapping};
use crate::synth::{Lighting, render_frame};
use anyhow::{Context, Result};
use std::path::Path;
use std::sync::Arc;

/// Which dataset's files to imitate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameLayout {
    Rugd,
    Rellis,
}

impl FrameLayout {
    pub fn name(self) -> &'static str {
        match self {
            Self::Rugd => "RUGD",
            Self::Rellis => "RELLIS-3D",
        }
    }
}

/// Writes `n` synthetic w x h frames under `dir` in `layout` and returns them as a dataset
/// (RUGD colours, or RELLIS-3D raw ids mapped to memseg's 19 classes; a RUGD class RELLIS-3D
/// lacks becomes dirt).
pub fn write_frames(dir: &Path, layout: FrameLayout, w: usize, h: usize, n: usize) -> Result<SegDataset> {
    let rugd = Palette::rugd();
    let light = Lighting {
        exposure: 1.0,
        gamma: 1.0,
        temperature: 0.0,
        shadow_prob: 0.3,
        shadow_strength: 0.5,
        bad_exposure_prob: 0.0,
    };
    // RUGD train id -> RELLIS raw id of the same name (dirt when RELLIS has no such class).
    let raw_of: Vec<u8> = rugd
        .classes
        .iter()
        .map(|c| rellis::CLASSES.iter().find(|r| r.2 == c.name).map_or(1, |r| r.0))
        .collect();
    let mut samples = Vec::new();
    for f in 0..n {
        let (img, ids) = render_frame(&rugd, 7, f, n, w, h, &light);
        let stem = format!("frame{f:06}-0");
        let (image, label) = match layout {
            FrameLayout::Rellis => {
                let seq = dir.join("00000");
                let image = seq.join(rellis::IMAGE_DIR).join(format!("{stem}.jpg"));
                let mut jpg = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 90)
                    .encode_image(&img)
                    .context("JPEG encoding failed")?;
                atomic_write(&image, &jpg)?;
                let raw: Vec<u8> = ids
                    .iter()
                    .map(|&t| if t == IGNORE { rellis::VOID } else { raw_of[t as usize] })
                    .collect();
                let label = seq.join(rellis::LABEL_DIR).join(format!("{stem}.png"));
                atomic_write(&label, &encode_png_gray(w as u32, h as u32, &raw)?)?;
                (image, label)
            }
            FrameLayout::Rugd => {
                let image = dir.join("frames").join(format!("{stem}.png"));
                write_png_rgb(&image, &img)?;
                let mut color = image::RgbImage::new(w as u32, h as u32);
                for (p, &t) in color.pixels_mut().zip(&ids) {
                    p.0 = rugd.color_of(t);
                }
                let label = dir.join("labels").join(format!("{stem}.png"));
                write_png_rgb(&label, &color)?;
                (image, label)
            }
        };
        samples.push(Sample { image, label });
    }
    let (palette, encoding) = match layout {
        FrameLayout::Rellis => (
            rellis::palette(RellisMapping::Memseg),
            LabelEncoding::Remap(Arc::new(rellis::id_map(RellisMapping::Memseg, false, false)?)),
        ),
        FrameLayout::Rugd => (rugd, LabelEncoding::Color),
    };
    Ok(SegDataset {
        root: dir.to_path_buf(),
        samples,
        palette,
        encoding,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both layouts load back, with labels that are valid class ids and the frame's size.
    #[test]
    fn frames_load_back_in_both_layouts() {
        let dir = tempfile::tempdir().unwrap();
        for layout in [FrameLayout::Rugd, FrameLayout::Rellis] {
            let ds = write_frames(&dir.path().join(layout.name()), layout, 40, 24, 2).unwrap();
            assert_eq!(ds.len(), 2);
            for i in 0..ds.len() {
                let s = ds.load(i).unwrap();
                assert_eq!((s.image.width(), s.image.height()), (40, 24), "{layout:?}");
                assert_eq!(s.labels.len(), 40 * 24);
                let k = ds.num_classes() as u8;
                assert!(s.labels.iter().all(|&l| l < k || l == IGNORE), "{layout:?}: label ids");
                assert!(s.labels.iter().any(|&l| l < k), "{layout:?}: some labelled pixels");
            }
        }
    }
}
