//! Label conversion (`memseg data convert`): colour PNGs to train-id PNGs and back, and
//! RELLIS-3D raw-id PNGs to either, through a class table.

use crate::dataset::{IdMap, colors_to_ids, decode_ids, unknown_error};
use crate::io::{RawLabel, atomic_write, encode_png_gray, read_label, write_png_rgb};
use crate::palette::{IGNORE, Palette};
use crate::rellis::{self, RellisMapping};
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

/// What a label becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelTarget {
    /// A single-channel PNG of train ids (255: ignore).
    Ids,
    /// An RGB PNG of the class colours (ignore: the palette's first void colour).
    Colors,
}

/// The palettes label files can be converted with, by the names `memseg data convert
/// --palette` takes.
pub const PALETTE_NAMES: [&str; 3] = ["rugd", "rellis", "rellis-benchmark"];

fn rellis_mapping(name: &str) -> Option<RellisMapping> {
    match name {
        "rellis" => Some(RellisMapping::Memseg),
        "rellis-benchmark" => Some(RellisMapping::Benchmark),
        _ => None,
    }
}

/// The palette named `name` (one of [`PALETTE_NAMES`]): RUGD's 24 classes, or RELLIS-3D's 19 in
/// memseg's or the benchmark's mapping.
pub fn named_palette(name: &str) -> Result<Palette> {
    if name == "rugd" {
        return Ok(Palette::rugd());
    }
    match rellis_mapping(name) {
        Some(mapping) => Ok(rellis::palette(mapping)),
        None => bail!("palette {name}: expected {}", PALETTE_NAMES.join(", ")),
    }
}

/// The table from RELLIS-3D's raw ids to the train ids of the RELLIS palette named `name`.
pub fn rellis_raw_ids(name: &str) -> Result<IdMap> {
    match rellis_mapping(name) {
        Some(mapping) => rellis::id_map(mapping, false, false),
        None => bail!("raw RELLIS-3D ids need the rellis or rellis-benchmark palette, not {name}"),
    }
}

/// The label files `input` names with where each goes under `out`: every PNG under a folder
/// (recursively, sorted, relative paths kept), or one file.
pub fn label_files(input: &Path, out: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let files: Vec<(PathBuf, PathBuf)> = if input.is_dir() {
        let mut v = Vec::new();
        pngs_under(input, &mut v)?;
        v.into_iter()
            .map(|p| {
                let rel = p.strip_prefix(input).expect("under input").to_path_buf();
                (p, out.join(rel))
            })
            .collect()
    } else if input.is_file() {
        let name = input
            .file_name()
            .with_context(|| format!("{}: not a file", input.display()))?;
        vec![(input.to_path_buf(), out.join(Path::new(name).with_extension("png")))]
    } else {
        bail!("{}: no such file or folder", input.display());
    };
    if files.is_empty() {
        bail!("{}: no PNG files", input.display());
    }
    Ok(files)
}

fn pngs_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot read folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            pngs_under(&p, out)?;
        } else if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            out.push(p);
        }
    }
    Ok(())
}

/// Converts the label `src` into `dst` as `target` says; with `raw`, `src` holds raw ids mapped
/// through it. A label that is already the target kind, or holds an id or colour the table
/// lacks, is an error naming the file.
pub fn convert_label(
    src: &Path,
    dst: &Path,
    target: LabelTarget,
    palette: &Palette,
    raw: Option<&IdMap>,
) -> Result<()> {
    let to_ids = target == LabelTarget::Ids;
    let k = palette.num_classes();
    let (width, height, ids) = match (read_label(src)?, raw) {
        (RawLabel::Ids { width, height, ids }, Some(m)) => {
            let d = decode_ids(width, height, ids, k, Some(m));
            unknown_error(src, &d.unknown, &format!("the {} id mapping", m.name))?;
            (width, height, d.ids)
        }
        (RawLabel::Color(_), Some(_)) => bail!(
            "{}: a colour image; --rellis-raw expects RELLIS-3D raw-id PNGs (pylon_camera_node_label_id)",
            src.display()
        ),
        (RawLabel::Color(img), None) if to_ids => {
            let ids = colors_to_ids(src, &img, palette)?;
            (img.width(), img.height(), ids)
        }
        (RawLabel::Color(_), None) => bail!(
            "{}: a colour image; --to colors expects single-channel train-id PNGs",
            src.display()
        ),
        (RawLabel::Ids { .. }, None) if to_ids => bail!("{}: already a single-channel id image", src.display()),
        (RawLabel::Ids { width, height, ids }, None) => {
            if let Some(i) = ids.iter().position(|&v| v as usize >= k && v != IGNORE) {
                bail!(
                    "{}: id {} at x={}, y={} is not a train id (0..{} or 255)",
                    src.display(),
                    ids[i],
                    i as u32 % width,
                    i as u32 / width,
                    k - 1
                );
            }
            (width, height, ids)
        }
    };
    if to_ids {
        return atomic_write(dst, &encode_png_gray(width, height, &ids)?);
    }
    let void = palette.void_colors.first().copied().unwrap_or([0, 0, 0]);
    let mut img = image::RgbImage::new(width, height);
    for (p, &v) in img.pixels_mut().zip(&ids) {
        p.0 = if v == IGNORE { void } else { palette.color_of(v) };
    }
    write_png_rgb(dst, &img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn palettes_by_name_and_their_errors() {
        assert_eq!(named_palette("rugd").unwrap().num_classes(), 24);
        assert_eq!(named_palette("rellis").unwrap().num_classes(), 19);
        assert_eq!(named_palette("rellis-benchmark").unwrap().num_classes(), 19);
        let e = named_palette("cityscapes").unwrap_err().to_string();
        assert!(e.contains("cityscapes") && e.contains("rellis-benchmark"), "{e}");
        assert!(rellis_raw_ids("rellis").is_ok());
        let e = rellis_raw_ids("rugd").unwrap_err().to_string();
        assert!(e.contains("not rugd"), "{e}");
    }
}
