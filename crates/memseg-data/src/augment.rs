//! Training augmentation in the official order (random scale, horizontal flip, random crop with
//! padding) and ImageNet normalisation. Images are bilinear (half-pixel centres, as OpenCV's
//! INTER_LINEAR), labels nearest, so every label stays a class id or 255.

use crate::palette::IGNORE;
use crate::photometric::PhotometricConfig;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// ImageNet mean and std on the 0-255 scale (the official code's `value_scale = 255`).
pub const MEAN: [f32; 3] = [123.675, 116.28, 103.53];
pub const STD: [f32; 3] = [58.395, 57.12, 57.375];

/// An image as H x W x 3 floats on the 0-255 scale with its label map.
#[derive(Clone, Debug, PartialEq)]
pub struct Example {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<f32>,
    pub labels: Vec<u8>,
}

impl Example {
    pub fn from_rgb(img: &image::RgbImage, labels: Vec<u8>) -> Self {
        Self {
            width: img.width() as usize,
            height: img.height() as usize,
            pixels: img.as_raw().iter().map(|&v| v as f32).collect(),
            labels,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Random scale range (aspect ratio kept); [0.5, 2.0] in the paper's recipe.
    pub scale_min: f32,
    pub scale_max: f32,
    /// Largest rotation in degrees (the official RandRotate: ±10°) and its probability (0.5).
    pub rotate_max_deg: f32,
    pub rotate_prob: f32,
    /// Probability of the official 5x5 Gaussian blur (0.5).
    pub blur_prob: f32,
    /// Probability of a horizontal flip.
    pub flip_prob: f32,
    /// Crop height and width.
    pub crop: [usize; 2],
    /// Optional photometric jitter after the geometric steps (off by default).
    pub photometric: PhotometricConfig,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            scale_min: 0.5,
            scale_max: 2.0,
            rotate_max_deg: 10.0,
            rotate_prob: 0.5,
            blur_prob: 0.5,
            flip_prob: 0.5,
            crop: [512, 512],
            photometric: PhotometricConfig::default(),
        }
    }
}

/// For each of `dst` output positions along one axis: the two source positions and the weight
/// of the second, with half-pixel centres (PyTorch `align_corners=False`, OpenCV INTER_LINEAR),
/// no antialiasing.
pub fn linear_taps(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|d| {
            let f = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (f as usize).min(src - 1);
            (i0, (i0 + 1).min(src - 1), f - i0 as f32)
        })
        .collect()
}

/// Bilinear resize of an H x W x 3 image with half-pixel centres.
pub fn resize_bilinear(src: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    let mut out = vec![0.0; nw * nh * 3];
    let xs = linear_taps(w, nw);
    for (y, &(y0, y1, ty)) in linear_taps(h, nh).iter().enumerate() {
        for (x, &(x0, x1, tx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let p = |xx: usize, yy: usize| src[(yy * w + xx) * 3 + c];
                let top = p(x0, y0) + (p(x1, y0) - p(x0, y0)) * tx;
                let bot = p(x0, y1) + (p(x1, y1) - p(x0, y1)) * tx;
                out[(y * nw + x) * 3 + c] = top + (bot - top) * ty;
            }
        }
    }
    out
}

/// Nearest-neighbour resize of a label map (OpenCV INTER_NEAREST: src = floor(dst * scale)).
pub fn resize_nearest(src: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    let mut out = vec![0u8; nw * nh];
    for y in 0..nh {
        let sy = ((y as f32 * h as f32 / nh as f32) as usize).min(h - 1);
        for x in 0..nw {
            let sx = ((x as f32 * w as f32 / nw as f32) as usize).min(w - 1);
            out[y * nw + x] = src[sy * w + sx];
        }
    }
    out
}

/// Nearest-neighbour resize of an H x W x 3 image, with the same index mapping as the labels.
pub fn resize_nearest_rgb(src: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    let mut out = vec![0.0; nw * nh * 3];
    for y in 0..nh {
        let sy = ((y as f32 * h as f32 / nh as f32) as usize).min(h - 1);
        for x in 0..nw {
            let sx = ((x as f32 * w as f32 / nw as f32) as usize).min(w - 1);
            out[(y * nw + x) * 3..(y * nw + x) * 3 + 3].copy_from_slice(&src[(sy * w + sx) * 3..(sy * w + sx) * 3 + 3]);
        }
    }
    out
}

/// How the image (not the label, always nearest) is resampled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageResample {
    Bilinear,
    /// Used by the alignment tests: image and label then take the same source pixel.
    Nearest,
}

pub fn scale(ex: &Example, factor: f32) -> Example {
    scale_with(ex, factor, ImageResample::Bilinear)
}

pub fn scale_with(ex: &Example, factor: f32, resample: ImageResample) -> Example {
    let nw = ((ex.width as f32 * factor).round() as usize).max(1);
    let nh = ((ex.height as f32 * factor).round() as usize).max(1);
    let pixels = match resample {
        ImageResample::Bilinear => resize_bilinear(&ex.pixels, ex.width, ex.height, nw, nh),
        ImageResample::Nearest => resize_nearest_rgb(&ex.pixels, ex.width, ex.height, nw, nh),
    };
    Example {
        width: nw,
        height: nh,
        pixels,
        labels: resize_nearest(&ex.labels, ex.width, ex.height, nw, nh),
    }
}

pub fn hflip(ex: &Example) -> Example {
    let (w, h) = (ex.width, ex.height);
    let mut out = ex.clone();
    for y in 0..h {
        for x in 0..w {
            let (d, s) = (y * w + x, y * w + (w - 1 - x));
            out.labels[d] = ex.labels[s];
            out.pixels[d * 3..d * 3 + 3].copy_from_slice(&ex.pixels[s * 3..s * 3 + 3]);
        }
    }
    out
}

/// Crop of `ch` x `cw` starting at (`top`, `left`) of the image padded on the bottom and right
/// (image with the mean, label with 255) up to at least the crop size, as the official
/// `Crop(padding=mean, ignore_label=255)` pads symmetrically: we pad half on each side.
pub fn crop_padded(ex: &Example, ch: usize, cw: usize, top: usize, left: usize) -> Example {
    let (ph, pw) = (ch.saturating_sub(ex.height), cw.saturating_sub(ex.width));
    let (pt, pl) = (ph / 2, pw / 2);
    let mut out = Example {
        width: cw,
        height: ch,
        pixels: vec![0.0; cw * ch * 3],
        labels: vec![IGNORE; cw * ch],
    };
    for y in 0..ch {
        for x in 0..cw {
            let d = y * cw + x;
            let sy = (y + top) as isize - pt as isize;
            let sx = (x + left) as isize - pl as isize;
            if sy >= 0 && sx >= 0 && (sy as usize) < ex.height && (sx as usize) < ex.width {
                let s = sy as usize * ex.width + sx as usize;
                out.labels[d] = ex.labels[s];
                out.pixels[d * 3..d * 3 + 3].copy_from_slice(&ex.pixels[s * 3..s * 3 + 3]);
            } else {
                out.pixels[d * 3..d * 3 + 3].copy_from_slice(&MEAN);
            }
        }
    }
    out
}

/// Rotation by `degrees` (counter-clockwise, about the image centre, output the same size) as
/// OpenCV's `warpAffine(getRotationMatrix2D((w/2, h/2), degrees, 1))`: the image bilinear with
/// the mean outside, the label nearest with 255 outside.
pub fn rotate(ex: &Example, degrees: f32, resample: ImageResample) -> Example {
    let (w, h) = (ex.width, ex.height);
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let (s, c) = degrees.to_radians().sin_cos();
    let mut out = Example {
        width: w,
        height: h,
        pixels: vec![0.0; w * h * 3],
        labels: vec![IGNORE; w * h],
    };
    // Source pixel index of (x, y) if it lies inside the image.
    let inside = |x: f32, y: f32| {
        (x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h).then(|| y as usize * w + x as usize)
    };
    let pixel =
        |x: f32, y: f32| inside(x, y).map_or(MEAN, |i| [ex.pixels[3 * i], ex.pixels[3 * i + 1], ex.pixels[3 * i + 2]]);
    for y in 0..h {
        for x in 0..w {
            // Inverse of the forward map [c s; -s c] about the centre.
            let (dx, dy) = (x as f32 - cx, y as f32 - cy);
            let (sx, sy) = (c * dx - s * dy + cx, s * dx + c * dy + cy);
            let d = y * w + x;
            let (nx, ny) = (sx.round(), sy.round());
            if let Some(i) = inside(nx, ny) {
                out.labels[d] = ex.labels[i];
            }
            let px = match resample {
                ImageResample::Nearest => pixel(nx, ny),
                ImageResample::Bilinear => {
                    let (x0, y0) = (sx.floor(), sy.floor());
                    let (tx, ty) = (sx - x0, sy - y0);
                    let mut acc = [0.0f32; 3];
                    for (ox, oy, wgt) in [
                        (0.0, 0.0, (1.0 - tx) * (1.0 - ty)),
                        (1.0, 0.0, tx * (1.0 - ty)),
                        (0.0, 1.0, (1.0 - tx) * ty),
                        (1.0, 1.0, tx * ty),
                    ] {
                        let v = pixel(x0 + ox, y0 + oy);
                        for k in 0..3 {
                            acc[k] += wgt * v[k];
                        }
                    }
                    acc
                }
            };
            out.pixels[d * 3..d * 3 + 3].copy_from_slice(&px);
        }
    }
    out
}

/// OpenCV's `GaussianBlur(image, (5, 5), 0)`: the fixed binomial kernel [1 4 6 4 1] / 16 along
/// each axis, borders reflected without repeating the edge (BORDER_REFLECT_101). Labels untouched.
pub fn gaussian_blur5(ex: &Example) -> Example {
    const K: [f32; 5] = [0.0625, 0.25, 0.375, 0.25, 0.0625];
    let (w, h) = (ex.width, ex.height);
    let reflect = |i: isize, n: usize| -> usize {
        let n = n as isize;
        if n == 1 {
            return 0;
        }
        let mut i = i;
        while i < 0 || i >= n {
            i = if i < 0 { -i } else { 2 * (n - 1) - i };
        }
        i as usize
    };
    let mut tmp = vec![0.0; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                tmp[(y * w + x) * 3 + c] = (0..5)
                    .map(|k| K[k] * ex.pixels[(y * w + reflect(x as isize + k as isize - 2, w)) * 3 + c])
                    .sum();
            }
        }
    }
    let mut out = ex.clone();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                out.pixels[(y * w + x) * 3 + c] = (0..5)
                    .map(|k| K[k] * tmp[(reflect(y as isize + k as isize - 2, h) * w + x) * 3 + c])
                    .sum();
            }
        }
    }
    out
}

/// The training pipeline in the official order: random scale, rotation, blur, flip, crop, then
/// the optional photometric steps (gamma, brightness, contrast, temperature; labels untouched,
/// padding included as it is part of the network input). A step whose probability is 0 draws no random number, so disabling it leaves the others'
/// draws unchanged.
pub fn train_augment(ex: &Example, cfg: &AugmentConfig, rng: &mut impl Rng) -> Example {
    train_augment_with(ex, cfg, rng, ImageResample::Bilinear)
}

/// [`train_augment`] with a choice of image resampling (the alignment tests use nearest).
pub fn train_augment_with(ex: &Example, cfg: &AugmentConfig, rng: &mut impl Rng, resample: ImageResample) -> Example {
    let s = if cfg.scale_max > cfg.scale_min {
        rng.random_range(cfg.scale_min..cfg.scale_max)
    } else {
        cfg.scale_min
    };
    let mut out = scale_with(ex, s, resample);
    if cfg.rotate_prob > 0.0 && rng.random::<f32>() < cfg.rotate_prob {
        let angle = rng.random_range(-cfg.rotate_max_deg..=cfg.rotate_max_deg);
        out = rotate(&out, angle, resample);
    }
    // Blur mixes neighbouring pixels, which the nearest-resampled alignment tests must not see.
    if cfg.blur_prob > 0.0 && rng.random::<f32>() < cfg.blur_prob && resample == ImageResample::Bilinear {
        out = gaussian_blur5(&out);
    }
    if rng.random::<f32>() < cfg.flip_prob {
        out = hflip(&out);
    }
    let [ch, cw] = cfg.crop;
    let top = rng.random_range(0..=out.height.max(ch) - ch);
    let left = rng.random_range(0..=out.width.max(cw) - cw);
    let mut out = crop_padded(&out, ch, cw, top, left);
    cfg.photometric.apply(&mut out.pixels, rng);
    out
}

/// H x W x 3 on 0-255 to 3 x H x W normalised by the ImageNet mean and std.
pub fn normalize_chw(ex: &Example) -> Vec<f32> {
    normalize_hwc(&ex.pixels)
}

/// [`normalize_chw`] of interleaved H x W x 3 values on the 0-255 scale.
pub fn normalize_hwc(pixels: &[f32]) -> Vec<f32> {
    let n = pixels.len() / 3;
    let mut out = vec![0.0; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            out[c * n + i] = (pixels[i * 3 + c] - MEAN[c]) / STD[c];
        }
    }
    out
}

/// [`normalize_chw`] of an 8-bit image.
pub fn normalize_rgb(img: &image::RgbImage) -> Vec<f32> {
    normalize_hwc(&img.as_raw().iter().map(|&v| v as f32).collect::<Vec<_>>())
}
