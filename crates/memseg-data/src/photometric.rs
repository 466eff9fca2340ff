//! Photometric changes: gamma, brightness, contrast and colour temperature. One implementation
//! serves the robustness evaluation (fixed shifts of 8-bit images) and the optional training
//! augmentation (random shifts of the float pipeline). Each works on RGB in [0, 1] and is the
//! identity at its neutral strength.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShiftKind {
    /// v -> v^s (s = 1 neutral; 2 maps 0.5 to 0.25).
    Gamma,
    /// v -> v * s (s = 1 neutral).
    Brightness,
    /// v -> 0.5 + (v - 0.5) * s (s = 1 neutral).
    Contrast,
    /// r -> r * (1 + s), b -> b * (1 - s) (s = 0 neutral; positive warms).
    Temperature,
}

impl ShiftKind {
    pub const ALL: [ShiftKind; 4] = [
        ShiftKind::Gamma,
        ShiftKind::Brightness,
        ShiftKind::Contrast,
        ShiftKind::Temperature,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ShiftKind::Gamma => "gamma",
            ShiftKind::Brightness => "brightness",
            ShiftKind::Contrast => "contrast",
            ShiftKind::Temperature => "temperature",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    pub fn neutral(self) -> f32 {
        match self {
            ShiftKind::Temperature => 0.0,
            _ => 1.0,
        }
    }

    /// Default strengths, from strong in one direction through neutral to strong in the other.
    pub fn default_strengths(self) -> Vec<f32> {
        match self {
            ShiftKind::Gamma => vec![0.4, 0.6, 1.0, 1.6, 2.5],
            ShiftKind::Brightness => vec![0.35, 0.6, 1.0, 1.5, 2.2],
            ShiftKind::Contrast => vec![0.3, 0.6, 1.0, 1.4, 2.0],
            ShiftKind::Temperature => vec![-0.3, -0.15, 0.0, 0.15, 0.3],
        }
    }

    /// The shift of one value of channel `c` (0 = R, 1 = G, 2 = B) in [0, 1].
    pub fn apply_value(self, v: f32, c: usize, s: f32) -> f32 {
        if s == self.neutral() {
            return v.clamp(0.0, 1.0);
        }
        let out = match self {
            ShiftKind::Gamma => v.max(0.0).powf(s),
            ShiftKind::Brightness => v * s,
            ShiftKind::Contrast => 0.5 + (v - 0.5) * s,
            ShiftKind::Temperature => match c {
                0 => v * (1.0 + s),
                2 => v * (1.0 - s),
                _ => v,
            },
        };
        out.clamp(0.0, 1.0)
    }

    /// The shift applied to an 8-bit image (rounded back to 8 bits).
    pub fn apply(self, img: &mut RgbImage, s: f32) {
        if s == self.neutral() {
            return;
        }
        for p in img.pixels_mut() {
            for c in 0..3 {
                let v = self.apply_value(p.0[c] as f32 / 255.0, c, s);
                p.0[c] = (v * 255.0).round() as u8;
            }
        }
    }

    /// The shift applied to interleaved H x W x 3 floats on the 0-255 scale (not rounded).
    pub fn apply_hwc(self, pixels: &mut [f32], s: f32) {
        if s == self.neutral() {
            return;
        }
        for (i, v) in pixels.iter_mut().enumerate() {
            *v = self.apply_value(*v / 255.0, i % 3, s) * 255.0;
        }
    }

    /// Whether `s` is a strength this shift accepts.
    pub fn valid_strength(self, s: f32) -> bool {
        s.is_finite()
            && match self {
                ShiftKind::Gamma => s > 0.0,
                ShiftKind::Brightness | ShiftKind::Contrast => s >= 0.0,
                ShiftKind::Temperature => (-1.0..=1.0).contains(&s),
            }
    }
}

/// One random photometric step: applied with probability `prob`, its strength drawn uniformly
/// from `range` (inclusive).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Jitter {
    pub prob: f32,
    pub range: [f32; 2],
}

/// The optional photometric training augmentation, off by default (the official recipe has
/// none). Steps run in the order gamma, brightness, contrast, temperature.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PhotometricConfig {
    pub gamma: Jitter,
    pub brightness: Jitter,
    pub contrast: Jitter,
    pub temperature: Jitter,
}

impl Default for PhotometricConfig {
    fn default() -> Self {
        let off = |lo, hi| Jitter {
            prob: 0.0,
            range: [lo, hi],
        };
        Self {
            gamma: off(0.6, 1.6),
            brightness: off(0.6, 1.5),
            contrast: off(0.6, 1.4),
            temperature: off(-0.15, 0.15),
        }
    }
}

impl PhotometricConfig {
    pub fn steps(&self) -> [(ShiftKind, &Jitter); 4] {
        [
            (ShiftKind::Gamma, &self.gamma),
            (ShiftKind::Brightness, &self.brightness),
            (ShiftKind::Contrast, &self.contrast),
            (ShiftKind::Temperature, &self.temperature),
        ]
    }

    /// Every probability in [0, 1], every range ordered and of strengths the shift accepts.
    /// Errors name the key relative to `prefix` (e.g. `train.photometric`).
    pub fn validate(&self, prefix: &str) -> Result<(), String> {
        for (kind, j) in self.steps() {
            let key = format!("{prefix}.{}", kind.name());
            if !(0.0..=1.0).contains(&j.prob) {
                return Err(format!("{key}.prob = {}: expected a probability in [0, 1]", j.prob));
            }
            let [lo, hi] = j.range;
            if !kind.valid_strength(lo) || !kind.valid_strength(hi) {
                let allowed = match kind {
                    ShiftKind::Gamma => "> 0",
                    ShiftKind::Brightness | ShiftKind::Contrast => ">= 0",
                    ShiftKind::Temperature => "in [-1, 1]",
                };
                return Err(format!("{key}.range = [{lo}, {hi}]: strengths must be {allowed}"));
            }
            if lo > hi {
                return Err(format!(
                    "{key}.range = [{lo}, {hi}]: the first value must not exceed the second"
                ));
            }
        }
        Ok(())
    }

    /// Applies each enabled step to H x W x 3 floats on the 0-255 scale. A step whose
    /// probability is 0 draws no random number.
    pub fn apply(&self, pixels: &mut [f32], rng: &mut impl Rng) {
        for (kind, j) in self.steps() {
            if j.prob <= 0.0 || rng.random::<f32>() >= j.prob {
                continue;
            }
            let [lo, hi] = j.range;
            let s = if hi > lo { rng.random_range(lo..=hi) } else { lo };
            kind.apply_hwc(pixels, s);
        }
    }
}
