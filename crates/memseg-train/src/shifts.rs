//! Controlled illumination shifts for the robustness evaluation (the paper's claim is that the
//! memory helps under changing light). Each works on RGB in [0, 1] and is the identity at its
//! neutral strength.

use image::RgbImage;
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
}
