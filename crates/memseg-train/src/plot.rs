//! Line charts drawn directly into PNGs, with a tiny built-in digit font for the axis labels
//! (no system fonts needed).

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

/// 3 x 5 glyphs for the characters numbers need.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0, 0, 0, 0, 0b010],
        '-' => [0, 0, 0b111, 0, 0],
        _ => [0; 5],
    }
}

pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: i64, color: Rgb<u8>) {
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let px = x + (i as i64 * 4 + col) * scale + dx;
                            let py = y + row as i64 * scale + dy;
                            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                                img.put_pixel(px as u32, py as u32, color);
                            }
                        }
                    }
                }
            }
        }
    }
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: Rgb<u8>) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            let (px, py) = (x as i64 + dx, y as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, color);
            }
        }
    }
}

/// One curve: (x, y) points and its colour.
pub type Series = (Vec<(f64, f64)>, Rgb<u8>);

/// Several series over a shared x range, y axis labelled at min, middle and max.
pub fn line_chart(series: &[Series], width: u32, height: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|(s, _)| s.iter().copied())
        .filter(|p| p.1.is_finite())
        .collect();
    if pts.is_empty() {
        return img;
    }
    let (xmin, xmax) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (mut ymin, mut ymax) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if ymax - ymin < 1e-12 {
        ymin -= 0.5;
        ymax += 0.5;
    }
    let (left, right, top, bottom) = (60.0, 10.0, 10.0, 30.0);
    let (pw, ph) = (width as f64 - left - right, height as f64 - top - bottom);
    let map = |(x, y): (f64, f64)| {
        (
            left + (x - xmin) / (xmax - xmin).max(1e-12) * pw,
            top + (1.0 - (y - ymin) / (ymax - ymin)) * ph,
        )
    };
    let grey = Rgb([200, 200, 200]);
    let black = Rgb([0, 0, 0]);
    for k in 0..=4 {
        let y = top + ph * k as f64 / 4.0;
        line(&mut img, (left, y), (left + pw, y), grey);
        let v = ymax - (ymax - ymin) * k as f64 / 4.0;
        draw_text(&mut img, 4, y as i64 - 5, &format!("{v:.3}"), 2, black);
    }
    line(&mut img, (left, top), (left, top + ph), black);
    line(&mut img, (left, top + ph), (left + pw, top + ph), black);
    draw_text(
        &mut img,
        left as i64,
        (top + ph + 8.0) as i64,
        &format!("{xmin:.0}"),
        2,
        black,
    );
    let xl = format!("{xmax:.0}");
    draw_text(
        &mut img,
        (left + pw) as i64 - 8 * xl.len() as i64,
        (top + ph + 8.0) as i64,
        &xl,
        2,
        black,
    );
    for (s, color) in series {
        let mut prev: Option<(f64, f64)> = None;
        for &p in s.iter().filter(|p| p.1.is_finite()) {
            let q = map(p);
            if let Some(a) = prev {
                line(&mut img, a, q, *color);
            }
            prev = Some(q);
        }
    }
    img
}

fn jsonl_values(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).with_context(|| format!("{}: corrupt line", path.display())))
        .collect()
}

fn series(values: &[serde_json::Value], x: &str, y: &str) -> Vec<(f64, f64)> {
    values
        .iter()
        .map(|v| (v[x].as_f64().unwrap_or(0.0), v[y].as_f64().unwrap_or(f64::NAN)))
        .collect()
}

/// The curves of a run folder: `loss.png` (total blue, main CE orange, aux green, triplet red, per
/// iteration), `lr.png`, and `miou.png` (validation mIoU per iteration) once a validation ran.
pub fn training_curves(run_dir: &Path) -> Result<()> {
    let steps = jsonl_values(&run_dir.join(METRICS_FILE))?;
    let loss = line_chart(
        &[
            (series(&steps, "iteration", "loss"), Rgb([31, 119, 180])),
            (series(&steps, "iteration", "main"), Rgb([255, 127, 14])),
            (series(&steps, "iteration", "aux"), Rgb([44, 160, 44])),
            (series(&steps, "iteration", "triplet"), Rgb([214, 39, 40])),
        ],
        640,
        360,
    );
    memseg_data::io::write_png_rgb(&run_dir.join("loss.png"), &loss)?;
    let lr = line_chart(&[(series(&steps, "iteration", "lr"), Rgb([31, 119, 180]))], 640, 360);
    memseg_data::io::write_png_rgb(&run_dir.join("lr.png"), &lr)?;
    let val_path = run_dir.join(VALIDATION_FILE);
    if val_path.exists() {
        let val = jsonl_values(&val_path)?;
        let miou: Vec<(f64, f64)> = series(&val, "iteration", "miou")
            .into_iter()
            .map(|(x, y)| (x, 100.0 * y))
            .collect();
        memseg_data::io::write_png_rgb(
            &run_dir.join("miou.png"),
            &line_chart(&[(miou, Rgb([31, 119, 180]))], 640, 360),
        )?;
    }
    Ok(())
}

/// Per-iteration and per-validation logs of a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const VALIDATION_FILE: &str = "validation.jsonl";
