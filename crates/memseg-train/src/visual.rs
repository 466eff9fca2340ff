//! Pictures: colour masks and overlays.

use image::RgbImage;
use memseg_data::palette::Palette;

/// One colour per pixel from the palette (ignore is black).
pub fn color_mask(ids: &[u8], width: usize, height: usize, palette: &Palette) -> RgbImage {
    let mut img = RgbImage::new(width as u32, height as u32);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = image::Rgb(palette.color_of(ids[i]));
    }
    img
}

/// The mask blended over the image at `alpha`.
pub fn overlay(image: &RgbImage, mask: &RgbImage, alpha: f32) -> RgbImage {
    let mut out = image.clone();
    for (o, m) in out.pixels_mut().zip(mask.pixels()) {
        for c in 0..3 {
            o.0[c] = ((1.0 - alpha) * o.0[c] as f32 + alpha * m.0[c] as f32).round() as u8;
        }
    }
    out
}

/// Images side by side (same height).
pub fn hstack(images: &[&RgbImage]) -> RgbImage {
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let w: u32 = images.iter().map(|i| i.width()).sum::<u32>() + 4 * images.len().saturating_sub(1) as u32;
    let mut out = RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let mut x0 = 0;
    for img in images {
        image::imageops::replace(&mut out, *img, x0 as i64, 0);
        x0 += img.width() + 4;
    }
    out
}
