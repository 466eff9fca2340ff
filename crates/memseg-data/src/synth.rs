//! A procedural off-road dataset in the RUGD layout: sequences of frames of a trail through
//! grass and trees under a sky, with bushes, rocks, logs, water, fences and now and then a
//! vehicle or a building; every surface textured, and the illumination problems the paper is
//! about (per-sequence exposure, gamma and colour temperature, cast shadows, over- and
//! under-exposed frames). Held-out test sequences are lit more harshly than any training one.
//! Deterministic per seed.

use crate::io::{atomic_write, encode_png_rgb};
use crate::palette::Palette;
use anyhow::{Context, Result, bail};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Folder names of the RUGD distribution.
pub const FRAMES_DIR: &str = "RUGD_frames-with-annotations";
pub const LABELS_DIR: &str = "RUGD_annotations";
pub const COLORMAP_FILE: &str = "RUGD_annotation-colormap.txt";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SynthConfig {
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    pub train_sequences: usize,
    pub val_sequences: usize,
    pub test_sequences: usize,
    pub frames_per_sequence: usize,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            width: 160,
            height: 128,
            train_sequences: 8,
            val_sequences: 2,
            test_sequences: 3,
            frames_per_sequence: 16,
        }
    }
}

/// How one sequence is lit. Applied to linear RGB in [0, 1] before quantisation.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Lighting {
    /// Multiplier on intensity.
    pub exposure: f32,
    /// Output = input^gamma (>1 darkens midtones, <1 washes out).
    pub gamma: f32,
    /// Positive warms (more red, less blue), negative cools.
    pub temperature: f32,
    /// Probability that a frame carries cast shadows.
    pub shadow_prob: f32,
    /// Darkness of the shadows (multiplier inside a shadow).
    pub shadow_strength: f32,
    /// Probability that a frame is badly exposed (x0.45 or x1.9 on top of `exposure`).
    pub bad_exposure_prob: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SequenceInfo {
    pub name: String,
    pub split: String,
    pub lighting: Lighting,
    pub frames: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthSummary {
    pub config: SynthConfig,
    pub sequences: Vec<SequenceInfo>,
}

fn lighting_for(split: &str, index: usize, rng: &mut ChaCha8Rng) -> Lighting {
    match split {
        "test" => {
            // Held out: harsher than anything in training, cycling through failure modes.
            let base = match index % 3 {
                0 => Lighting {
                    exposure: 0.42,
                    gamma: 1.45,
                    temperature: 0.28,
                    shadow_prob: 0.5,
                    shadow_strength: 0.45,
                    bad_exposure_prob: 0.1,
                },
                1 => Lighting {
                    exposure: 1.75,
                    gamma: 0.65,
                    temperature: -0.25,
                    shadow_prob: 0.3,
                    shadow_strength: 0.6,
                    bad_exposure_prob: 0.1,
                },
                _ => Lighting {
                    exposure: 0.8,
                    gamma: 1.1,
                    temperature: 0.05,
                    shadow_prob: 1.0,
                    shadow_strength: 0.3,
                    bad_exposure_prob: 0.2,
                },
            };
            Lighting {
                exposure: base.exposure * rng.random_range(0.95..1.05),
                ..base
            }
        }
        _ => Lighting {
            exposure: rng.random_range(0.8..1.2),
            gamma: rng.random_range(0.9..1.12),
            temperature: rng.random_range(-0.08..0.08),
            shadow_prob: rng.random_range(0.1..0.4),
            shadow_strength: rng.random_range(0.55..0.7),
            bad_exposure_prob: 0.08,
        },
    }
}

/// Integer hash to [0, 1).
fn hash(x: i32, y: i32, seed: u32) -> f32 {
    let mut h =
        (x as u32).wrapping_mul(0x8da6_b343) ^ (y as u32).wrapping_mul(0xd816_3841) ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 16;
    (h & 0x00ff_ffff) as f32 / 16_777_216.0
}

/// Smooth value noise at frequency 1 per `scale` pixels, in [0, 1).
fn value_noise(x: f32, y: f32, scale: f32, seed: u32) -> f32 {
    let (fx, fy) = (x / scale, y / scale);
    let (ix, iy) = (fx.floor() as i32, fy.floor() as i32);
    let (tx, ty) = (fx - ix as f32, fy - iy as f32);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash(ix, iy, seed) + (hash(ix + 1, iy, seed) - hash(ix, iy, seed)) * sx;
    let b = hash(ix, iy + 1, seed) + (hash(ix + 1, iy + 1, seed) - hash(ix, iy + 1, seed)) * sx;
    a + (b - a) * sy
}

/// Three octaves of value noise, in [0, 1).
fn fractal(x: f32, y: f32, scale: f32, seed: u32) -> f32 {
    0.55 * value_noise(x, y, scale, seed)
        + 0.3 * value_noise(x, y, scale / 2.0, seed + 1)
        + 0.15 * value_noise(x, y, scale / 4.0, seed + 2)
}

/// A shape placed on the ground or the horizon.
#[derive(Clone, Debug)]
struct Blob {
    class: &'static str,
    cx: f32,
    cy: f32,
    rx: f32,
    ry: f32,
    angle: f32,
    /// Irregularity of the outline.
    rough: f32,
}

impl Blob {
    /// Whether (x, y) is inside the (noisy) outline; the second value is the normalised radius.
    fn contains(&self, x: f32, y: f32, seed: u32) -> Option<f32> {
        let (dx, dy) = (x - self.cx, y - self.cy);
        let (c, s) = (self.angle.cos(), self.angle.sin());
        let (u, v) = ((dx * c + dy * s) / self.rx, (-dx * s + dy * c) / self.ry);
        let r = (u * u + v * v).sqrt();
        let theta = v.atan2(u);
        let wobble = 1.0 + self.rough * (value_noise(theta * 3.0 + 10.0, self.cx, 1.0, seed) - 0.5);
        (r < wobble).then_some(r / wobble)
    }
}

/// Everything that defines one frame's geometry.
struct Scene {
    horizon: f32,
    tree_phase: f32,
    tree_height: f32,
    trail_center: f32,
    trail_curve: f32,
    trail_width: f32,
    trail_class: &'static str,
    water: Option<Blob>,
    blobs: Vec<Blob>,
    fence: Option<(f32, f32, f32)>,
    building: Option<(f32, f32, f32)>,
    vehicle_color: [f32; 3],
    clouds: f32,
}

fn scene_for(seq_seed: u64, frame: usize, frames: usize, w: f32, h: f32) -> Scene {
    // Layout comes from the sequence; the camera drifts forward over the frames.
    let mut rng = ChaCha8Rng::seed_from_u64(seq_seed);
    let t = frame as f32 / frames.max(1) as f32;
    let horizon =
        h * (rng.random_range(0.3..0.45) + 0.04 * (6.0 * t + rng.random_range(0.0..std::f32::consts::TAU)).sin());
    let tree_phase = rng.random_range(0.0..100.0) + 3.0 * t;
    let tree_height = h * rng.random_range(0.08..0.2);
    let trail_center = w * (rng.random_range(0.35..0.65) + 0.1 * (4.0 * t).sin());
    let trail_curve = rng.random_range(-0.35..0.35f32) * w;
    let trail_width = w * rng.random_range(0.25..0.55);
    let trail_class = if rng.random_bool(0.5) { "dirt" } else { "gravel" };
    let ground = |rng: &mut ChaCha8Rng, lo: f32| horizon + (h - horizon) * rng.random_range(lo..1.0f32);
    let water = rng.random_bool(0.4).then(|| {
        let cy = ground(&mut rng, 0.25) + t * 0.3 * (h - horizon);
        Blob {
            class: "water",
            cx: w * rng.random_range(0.0..1.0),
            cy,
            rx: w * rng.random_range(0.12..0.3),
            ry: h * rng.random_range(0.04..0.1),
            angle: 0.0,
            rough: 0.3,
        }
    });
    let mut blobs = Vec::new();
    let mut add =
        |rng: &mut ChaCha8Rng, class: &'static str, count: usize, size: (f32, f32), aspect: (f32, f32), rough: f32| {
            for _ in 0..count {
                let depth = rng.random_range(0.05..1.0f32);
                let cy = horizon + (h - horizon) * (depth + 0.25 * t).min(1.1);
                let scale = 0.3 + 0.9 * ((cy - horizon) / (h - horizon)).clamp(0.0, 1.2);
                let rx = w * rng.random_range(size.0..size.1) * scale;
                let ry = rx * rng.random_range(aspect.0..aspect.1);
                let angle = if class == "log" {
                    rng.random_range(-0.5..0.5)
                } else {
                    0.0
                };
                blobs.push(Blob {
                    class,
                    cx: w * rng.random_range(-0.05..1.05),
                    cy,
                    rx,
                    ry,
                    angle,
                    rough,
                });
            }
        };
    let n_bush = rng.random_range(1..5);
    add(&mut rng, "bush", n_bush, (0.06, 0.14), (0.5, 0.8), 0.6);
    let n_rock = rng.random_range(1..4);
    add(&mut rng, "rock", n_rock, (0.03, 0.08), (0.55, 0.8), 0.35);
    let n_log = rng.random_range(0..3);
    add(&mut rng, "log", n_log, (0.08, 0.16), (0.12, 0.2), 0.05);
    if rng.random_bool(0.2) {
        add(&mut rng, "vehicle", 1, (0.12, 0.18), (0.45, 0.6), 0.0);
    }
    let fence = rng.random_bool(0.3).then(|| {
        let x0 = w * rng.random_range(0.0..0.5);
        (
            x0,
            x0 + w * rng.random_range(0.25..0.5),
            horizon + (h - horizon) * rng.random_range(0.15..0.45),
        )
    });
    let building = rng.random_bool(0.25).then(|| {
        let x0 = w * rng.random_range(0.0..0.75);
        (
            x0,
            x0 + w * rng.random_range(0.12..0.25),
            h * rng.random_range(0.1..0.2),
        )
    });
    let palette = [[0.7, 0.1, 0.08], [0.1, 0.2, 0.6], [0.85, 0.85, 0.8], [0.2, 0.2, 0.22]];
    let vehicle_color = palette[rng.random_range(0..palette.len())];
    Scene {
        horizon,
        tree_phase,
        tree_height,
        trail_center,
        trail_curve,
        trail_width,
        trail_class,
        water,
        blobs,
        fence,
        building,
        vehicle_color,
        clouds: rng.random_range(0.0..0.8),
    }
}

/// The frame's own light, drawn from its seed: the exposure (now and then badly over- or
/// under-exposed) and the cast shadows on the ground below `horizon`.
fn frame_light(light: &Lighting, seq_seed: u64, frame: usize, (w, h): (f32, f32), horizon: f32) -> (f32, Vec<Blob>) {
    let mut frame_rng = ChaCha8Rng::seed_from_u64(seq_seed ^ ((frame as u64 + 1) << 32));
    let exposure = light.exposure
        * if frame_rng.random_bool(light.bad_exposure_prob as f64) {
            if frame_rng.random_bool(0.5) { 0.45 } else { 1.9 }
        } else {
            1.0
        };
    let shadows: Vec<Blob> = if frame_rng.random_bool(light.shadow_prob as f64) {
        (0..frame_rng.random_range(1..4))
            .map(|_| Blob {
                class: "shadow",
                cx: w * frame_rng.random_range(0.0..1.0),
                cy: horizon + (h - horizon) * frame_rng.random_range(0.1..1.0),
                rx: w * frame_rng.random_range(0.15..0.4),
                ry: h * frame_rng.random_range(0.08..0.2),
                angle: frame_rng.random_range(-0.6..0.6),
                rough: 0.8,
            })
            .collect()
    } else {
        Vec::new()
    };
    (exposure, shadows)
}

/// Renders one frame: (RGB image, train-id label map).
pub fn render_frame(
    palette: &Palette,
    seq_seed: u64,
    frame: usize,
    frames: usize,
    width: usize,
    height: usize,
    light: &Lighting,
) -> (RgbImage, Vec<u8>) {
    let (w, h) = (width as f32, height as f32);
    let sc = scene_for(seq_seed, frame, frames, w, h);
    let id = |name: &str| {
        palette
            .index_of(name)
            .unwrap_or_else(|| panic!("class {name} in the RUGD palette"))
    };
    let (sky, tree, grass, water, fence, building) = (
        id("sky"),
        id("tree"),
        id("grass"),
        id("water"),
        id("fence"),
        id("building"),
    );
    let trail = id(sc.trail_class);
    let seed = (seq_seed as u32).wrapping_add(frame as u32 * 7919);
    let tex_seed = seq_seed as u32;
    let (exposure, shadows) = frame_light(light, seq_seed, frame, (w, h), sc.horizon);

    let mut labels = vec![0u8; width * height];
    let mut img = RgbImage::new(width as u32, height as u32);
    for py in 0..height {
        for px in 0..width {
            let (x, y) = (px as f32 + 0.5, py as f32 + 0.5);
            let n1 = fractal(x, y, 9.0, tex_seed);
            let n2 = value_noise(x, y, 1.6, tex_seed + 11);
            let tree_top =
                sc.horizon - sc.tree_height * (0.4 + 1.2 * fractal(x + sc.tree_phase * 20.0, 0.0, 14.0, tex_seed + 5));
            let depth = ((y - sc.horizon) / (h - sc.horizon)).clamp(0.0, 1.0);
            let (mut class, mut rgb);
            if y < tree_top {
                class = sky;
                let g = y / sc.horizon.max(1.0);
                rgb = [0.35 + 0.4 * g, 0.5 + 0.35 * g, 0.85 + 0.1 * g];
                let cloud = (fractal(x * 0.6, y * 1.5, 18.0, tex_seed + 3) - 0.55 + sc.clouds * 0.2).max(0.0) * 2.5;
                rgb = rgb.map(|c| c + (0.97 - c) * cloud.min(1.0));
            } else if y < sc.horizon + 2.0 {
                class = tree;
                let bark = value_noise(x * 4.0, y * 0.3, 3.0, tex_seed + 7);
                let v = 0.5 + 0.8 * n1 + 0.3 * n2;
                rgb = [0.08 * v + 0.05 * bark, 0.24 * v, 0.07 * v];
            } else {
                // Ground: grass, then the trail in perspective.
                class = grass;
                let blade = value_noise(x * 3.0, y * 0.5, 2.0, tex_seed + 13);
                let v = 0.6 + 0.5 * n1 + 0.35 * blade;
                rgb = [0.22 * v, 0.42 * v, 0.12 * v];
                let center = sc.trail_center + sc.trail_curve * (1.0 - depth).powi(2);
                let half = 0.5 * sc.trail_width * (0.08 + 0.92 * depth) * (0.9 + 0.2 * n1);
                if (x - center).abs() < half {
                    class = trail;
                    rgb = if sc.trail_class == "gravel" {
                        let speck = hash(px as i32, py as i32, tex_seed + 17);
                        let v = 0.7 + 0.3 * n1 + 0.5 * (speck - 0.5);
                        [0.58 * v, 0.53 * v, 0.47 * v]
                    } else {
                        let v = 0.65 + 0.6 * n1 + 0.1 * n2;
                        [0.46 * v, 0.32 * v, 0.18 * v]
                    };
                }
                if let Some(wb) = &sc.water
                    && wb.contains(x, y, seed).is_some()
                {
                    class = water;
                    let ripple = value_noise(x * 0.3, y * 3.0, 2.0, tex_seed + 19);
                    rgb = [0.16 + 0.2 * ripple, 0.26 + 0.2 * ripple, 0.38 + 0.25 * ripple];
                }
            }
            if let Some((x0, x1, top)) = sc.building
                && x >= x0
                && x < x1
                && y >= sc.horizon - top
                && y < sc.horizon + 1.0
            {
                class = building;
                let roof = y < sc.horizon - top * 0.75;
                let window = ((x - x0) % 8.0) < 3.0 && ((y - sc.horizon + top) % 7.0) < 3.0 && !roof;
                rgb = if roof {
                    [0.45, 0.12, 0.1]
                } else if window {
                    [0.15, 0.18, 0.22]
                } else {
                    [0.62 + 0.1 * n1, 0.57 + 0.1 * n1, 0.5]
                };
            }
            for b in &sc.blobs {
                let Some(r) = b.contains(x, y, seed) else {
                    continue;
                };
                class = id(b.class);
                rgb = b.material((x, y), r, (n1, n2), tex_seed, sc.vehicle_color);
            }
            if let Some((x0, x1, base)) = sc.fence {
                let post_h = 0.18 * (h - sc.horizon) * (0.5 + depth);
                let top = base - post_h;
                let spacing = 9.0;
                let post = ((x - x0) % spacing) < 2.0;
                let rail = ((y - top) < 2.0) || ((y - top - post_h * 0.5).abs() < 1.0);
                if x >= x0 && x < x1 && y >= top && y < base && (post || rail) {
                    class = fence;
                    rgb = [0.62 * (0.8 + 0.3 * n2), 0.55 * (0.8 + 0.3 * n2), 0.42];
                }
            }
            // Light: cast shadows on the ground, then exposure, gamma, colour temperature.
            let mut gain = exposure;
            if class != sky && y > sc.horizon && shadows.iter().any(|s| s.contains(x, y, seed + 31).is_some()) {
                gain *= light.shadow_strength;
            }
            let temp = [1.0 + light.temperature, 1.0, 1.0 - light.temperature];
            let mut out = [0u8; 3];
            for c in 0..3 {
                let v = (rgb[c].max(0.0) * gain * temp[c]).clamp(0.0, 1.0).powf(light.gamma);
                out[c] = (v * 255.0 + 0.5) as u8;
            }
            img.put_pixel(px as u32, py as u32, image::Rgb(out));
            labels[py * width + px] = class;
        }
    }
    (img, labels)
}

impl Blob {
    /// The colour of this blob's material at (x, y), `r` its distance from the centre (0 to 1),
    /// `n` two texture noises of the pixel.
    fn material(
        &self,
        (x, y): (f32, f32),
        r: f32,
        (n1, n2): (f32, f32),
        tex_seed: u32,
        vehicle_color: [f32; 3],
    ) -> [f32; 3] {
        let b = self;
        match b.class {
            "bush" => {
                let v = 0.55 + 0.7 * fractal(x, y, 3.0, tex_seed + 23);
                [0.36 * v, 0.4 * v, 0.1 * v]
            }
            "rock" => {
                let shade = 1.1 - 0.6 * r - 0.3 * ((y - b.cy) / b.ry).clamp(-1.0, 1.0);
                let v = shade * (0.8 + 0.4 * n2);
                [0.5 * v, 0.5 * v, 0.53 * v]
            }
            "log" => {
                let along = (x - b.cx) * b.angle.cos() + (y - b.cy) * b.angle.sin();
                let grain = value_noise(along * 0.2, (y - b.cy) * 3.0, 1.5, tex_seed + 29);
                let v = 0.7 + 0.5 * grain - 0.3 * r;
                [0.36 * v, 0.22 * v, 0.11 * v]
            }
            _ => {
                let window = (y - b.cy) < -0.15 * b.ry && r < 0.8;
                let wheel = (y - b.cy) > 0.5 * b.ry;
                if window {
                    [0.1, 0.12, 0.15]
                } else if wheel {
                    [0.05, 0.05, 0.05]
                } else {
                    b.vehicle_tint(vehicle_color, n1)
                }
            }
        }
    }

    fn vehicle_tint(&self, base: [f32; 3], n: f32) -> [f32; 3] {
        base.map(|c| c * (0.85 + 0.3 * n))
    }
}

/// Writes the whole dataset under `root` and returns what was generated.
pub fn generate(root: &Path, cfg: &SynthConfig) -> Result<SynthSummary> {
    if cfg.width < 32 || cfg.height < 32 {
        bail!(
            "synthetic frames must be at least 32 x 32 (asked for {} x {})",
            cfg.width,
            cfg.height
        );
    }
    if cfg.train_sequences == 0 || cfg.test_sequences == 0 || cfg.frames_per_sequence == 0 {
        bail!("synthetic dataset needs at least one train and one test sequence of at least one frame");
    }
    let palette = Palette::rugd();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut sequences = Vec::new();
    for (split, n) in [
        ("train", cfg.train_sequences),
        ("val", cfg.val_sequences),
        ("test", cfg.test_sequences),
    ] {
        for i in 0..n {
            let lighting = lighting_for(split, i, &mut rng);
            let tag = match (split, i % 3) {
                ("test", 0) => "dusk",
                ("test", 1) => "glare",
                ("test", _) => "shade",
                _ => "day",
            };
            sequences.push(SequenceInfo {
                name: format!("{split}-{i:02}-{tag}"),
                split: split.to_string(),
                lighting,
                frames: cfg.frames_per_sequence,
            });
        }
    }
    let jobs: Vec<(usize, usize)> = (0..sequences.len())
        .flat_map(|s| (0..cfg.frames_per_sequence).map(move |f| (s, f)))
        .collect();
    let pb = indicatif::ProgressBar::new(jobs.len() as u64).with_message("rendering synthetic frames");
    jobs.par_iter().try_for_each(|&(s, f)| -> Result<()> {
        let seq = &sequences[s];
        let seq_seed = cfg.seed.wrapping_mul(1_000_003).wrapping_add(s as u64 * 7_777 + 1);
        let (img, ids) = render_frame(
            &palette,
            seq_seed,
            f,
            cfg.frames_per_sequence,
            cfg.width,
            cfg.height,
            &seq.lighting,
        );
        let stem = format!("{}_{:05}.png", seq.name, f);
        atomic_write(
            &root.join(FRAMES_DIR).join(&seq.name).join(&stem),
            &encode_png_rgb(&img)?,
        )?;
        let mut color = RgbImage::new(cfg.width as u32, cfg.height as u32);
        for (i, p) in color.pixels_mut().enumerate() {
            *p = image::Rgb(palette.color_of(ids[i]));
        }
        atomic_write(
            &root.join(LABELS_DIR).join(&seq.name).join(&stem),
            &encode_png_rgb(&color)?,
        )?;
        pb.inc(1);
        Ok(())
    })?;
    pb.finish_and_clear();
    for split in ["train", "val", "test"] {
        let mut list = String::new();
        for seq in sequences.iter().filter(|s| s.split == split) {
            for f in 0..seq.frames {
                let stem = format!("{}_{:05}.png", seq.name, f);
                list.push_str(&format!("{FRAMES_DIR}/{0}/{stem} {LABELS_DIR}/{0}/{stem}\n", seq.name));
            }
        }
        if !list.is_empty() {
            atomic_write(&root.join("list").join(format!("{split}.txt")), list.as_bytes())?;
        }
    }
    atomic_write(&root.join(COLORMAP_FILE), palette.to_rugd_colormap().as_bytes())?;
    let summary = SynthSummary {
        config: cfg.clone(),
        sequences,
    };
    let json = serde_json::to_string_pretty(&summary).context("summary to JSON")?;
    atomic_write(&root.join("synth.json"), json.as_bytes())?;
    Ok(summary)
}
