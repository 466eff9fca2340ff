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

/// Viridis-like colour of `t` in [0, 1] (dark blue to yellow).
pub fn heat(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let stops = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = t * 4.0;
    let i = (x.floor() as usize).min(3);
    let f = x - i as f32;
    let c = |k: usize| (stops[i][k] + (stops[i + 1][k] - stops[i][k]) * f) as u8;
    [c(0), c(1), c(2)]
}

/// A square heatmap of a row-major `k x k` matrix with values in [lo, hi], `cell` pixels a cell.
pub fn heatmap(values: &[f32], k: usize, lo: f32, hi: f32, cell: u32) -> RgbImage {
    let mut img = RgbImage::new(k as u32 * cell, k as u32 * cell);
    for (n, &v) in values.iter().enumerate() {
        let color = image::Rgb(heat((v - lo) / (hi - lo).max(1e-12)));
        let (i, j) = ((n / k) as u32, (n % k) as u32);
        for dy in 0..cell {
            for dx in 0..cell {
                img.put_pixel(j * cell + dx, i * cell + dy, color);
            }
        }
    }
    img
}

/// The confusion matrix normalised per ground-truth row (recall), as a heatmap with the class
/// index written along both axes.
pub fn confusion_png(cm: &crate::metrics::ConfusionMatrix) -> RgbImage {
    let k = cm.classes;
    let mut v = vec![0.0f32; k * k];
    for g in 0..k {
        let row: u64 = cm.counts[g * k..(g + 1) * k].iter().sum();
        for p in 0..k {
            v[g * k + p] = if row > 0 {
                cm.counts[g * k + p] as f32 / row as f32
            } else {
                0.0
            };
        }
    }
    let cell = 18u32;
    let margin = 24u32;
    let map = heatmap(&v, k, 0.0, 1.0, cell);
    let mut img = RgbImage::from_pixel(map.width() + margin, map.height() + margin, image::Rgb([255, 255, 255]));
    image::imageops::replace(&mut img, &map, margin as i64, margin as i64);
    for c in 0..k {
        let label = c.to_string();
        let off = (cell as i64 - 4 * label.len() as i64 * 2 + 2) / 2;
        crate::plot::draw_text(
            &mut img,
            (margin + c as u32 * cell) as i64 + off,
            6,
            &label,
            2,
            image::Rgb([0, 0, 0]),
        );
        crate::plot::draw_text(
            &mut img,
            2,
            (margin + c as u32 * cell) as i64 + 4,
            &label,
            2,
            image::Rgb([0, 0, 0]),
        );
    }
    img
}

/// Per-class values in [0, 1] as bars in the class colours, class index under each bar; classes
/// with no value are left empty.
pub fn class_bars(values: &[Option<f64>], colors: &[[u8; 3]]) -> RgbImage {
    let (bar, gap, height, left, bottom) = (22u32, 6u32, 240u32, 44u32, 20u32);
    let width = left + values.len() as u32 * (bar + gap) + gap;
    let mut img = RgbImage::from_pixel(width, height + bottom + 10, image::Rgb([255, 255, 255]));
    for tick in 0..=4 {
        let y = 10 + height - height * tick / 4;
        for x in left..width {
            img.put_pixel(x, y, image::Rgb([210, 210, 210]));
        }
        crate::plot::draw_text(
            &mut img,
            2,
            y as i64 - 5,
            &format!("{}", tick * 25),
            2,
            image::Rgb([0, 0, 0]),
        );
    }
    for (c, v) in values.iter().enumerate() {
        let x0 = left + gap + c as u32 * (bar + gap);
        if let Some(v) = v {
            let h = (v.clamp(0.0, 1.0) * height as f64).round() as u32;
            let color = image::Rgb(colors.get(c).copied().unwrap_or([100, 100, 100]));
            for y in (10 + height - h)..(10 + height) {
                for x in x0..x0 + bar {
                    img.put_pixel(x, y, color);
                }
            }
        }
        crate::plot::draw_text(
            &mut img,
            x0 as i64 + 2,
            (height + 14) as i64,
            &c.to_string(),
            2,
            image::Rgb([0, 0, 0]),
        );
    }
    img
}
