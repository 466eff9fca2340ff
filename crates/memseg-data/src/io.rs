//! File input and output with errors that name the file, and atomic writes.

use anyhow::{Context, Result, bail};
use image::{ImageEncoder, RgbImage};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// reader never sees a half-written file.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create folder", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file path", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let mut f = std::fs::File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    f.write_all(bytes)
        .with_context(|| format!("{}: write failed", tmp.display()))?;
    f.sync_all().ok();
    drop(f);
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot move into place", path.display()))?;
    Ok(())
}

/// PNG bytes of an RGB image.
pub fn encode_png_rgb(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8)
        .context("PNG encoding failed")?;
    Ok(out)
}

/// PNG bytes of a single-channel image (ids).
pub fn encode_png_gray(width: u32, height: u32, values: &[u8]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(values, width, height, image::ExtendedColorType::L8)
        .context("PNG encoding failed")?;
    Ok(out)
}

pub fn write_png_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    atomic_write(path, &encode_png_rgb(img)?)
}

/// Reads an image (PNG or JPEG) as 8-bit RGB; the error names the file and what is wrong.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read image file", path.display()))?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a readable image ({e})", path.display()))?;
    Ok(img.to_rgb8())
}

/// Reads a label image as stored: RGB colours, or single-channel ids.
pub enum RawLabel {
    Color(RgbImage),
    Ids { width: u32, height: u32, ids: Vec<u8> },
}

pub fn read_label(path: &Path) -> Result<RawLabel> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read label file", path.display()))?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a readable label image ({e})", path.display()))?;
    Ok(match img.color() {
        image::ColorType::L8 => {
            let g = img.to_luma8();
            RawLabel::Ids {
                width: g.width(),
                height: g.height(),
                ids: g.into_raw(),
            }
        }
        image::ColorType::L16 | image::ColorType::La16 => {
            bail!(
                "{}: 16-bit label images are not supported; store ids as 8-bit PNG",
                path.display()
            )
        }
        _ => RawLabel::Color(img.to_rgb8()),
    })
}
