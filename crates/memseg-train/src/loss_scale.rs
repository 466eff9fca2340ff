//! The dynamic loss scale of f16 training (as PyTorch's `GradScaler`): the loss is multiplied
//! by the scale before the backward pass so that small f16 gradients do not flush to zero, and
//! the gradients are divided by it again before the update. A step whose gradients overflow is
//! skipped and the scale halved; after [`GROWTH_INTERVAL`] clean steps in a row it doubles.

use anyhow::{Result, bail};
use memseg_nn::precision::Precision;
use serde::{Deserialize, Serialize};

/// The first scale (PyTorch's default).
pub const INITIAL: f64 = 65536.0;
/// Clean steps in a row before the scale doubles (PyTorch's default).
pub const GROWTH_INTERVAL: u32 = 2000;
/// The largest scale: 2^24, beyond which f32 losses lose their low bits for nothing.
pub const MAX: f64 = 16_777_216.0;

/// Where the scale stands; part of a training state, so that a resumed run scales as a
/// straight one.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossScale {
    /// Whether the scale moves (f16); otherwise it stays 1 and overflows stop the run.
    pub dynamic: bool,
    pub scale: f64,
    /// Clean steps since the scale last changed.
    pub good_steps: u32,
}

/// What [`LossScale::after_step`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Change {
    Kept,
    Grew,
    Halved,
}

impl LossScale {
    /// No scaling: f32 and bf16 (whose range is f32's).
    pub const NONE: Self = Self {
        dynamic: false,
        scale: 1.0,
        good_steps: 0,
    };

    pub fn for_precision(precision: Precision) -> Self {
        if precision.needs_loss_scale() {
            Self {
                dynamic: true,
                scale: INITIAL,
                good_steps: 0,
            }
        } else {
            Self::NONE
        }
    }

    /// Moves the scale after a step whose gradients were finite (`clean`) or not. Fails when an
    /// overflow would take the scale below 1: the gradients overflow without any scaling, and
    /// halving further cannot help.
    pub fn after_step(&mut self, clean: bool) -> Result<Change> {
        if !self.dynamic {
            return Ok(Change::Kept);
        }
        if clean {
            self.good_steps += 1;
            if self.good_steps >= GROWTH_INTERVAL {
                self.good_steps = 0;
                if self.scale < MAX {
                    self.scale = (self.scale * 2.0).min(MAX);
                    return Ok(Change::Grew);
                }
            }
            return Ok(Change::Kept);
        }
        self.good_steps = 0;
        if self.scale / 2.0 < 1.0 {
            bail!(
                "f16 gradients overflow even at loss scale {}: the run diverged or f16 cannot hold its values; train.precision = \"bf16\" or \"f32\" avoids f16's range",
                self.scale
            );
        }
        self.scale /= 2.0;
        Ok(Change::Halved)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scale_halves_on_overflow_and_doubles_after_the_growth_interval() {
        let mut s = LossScale::for_precision(Precision::F16);
        assert_eq!((s.scale, s.dynamic), (INITIAL, true));
        for _ in 0..GROWTH_INTERVAL - 1 {
            assert_eq!(s.after_step(true).unwrap(), Change::Kept);
        }
        assert_eq!(s.after_step(true).unwrap(), Change::Grew);
        assert_eq!((s.scale, s.good_steps), (2.0 * INITIAL, 0));
        s.after_step(true).unwrap();
        assert_eq!(s.after_step(false).unwrap(), Change::Halved);
        assert_eq!((s.scale, s.good_steps), (INITIAL, 0), "an overflow restarts the count");
        s.scale = MAX;
        s.good_steps = GROWTH_INTERVAL - 1;
        assert_eq!(s.after_step(true).unwrap(), Change::Kept, "capped at 2^24");
        assert_eq!(s.scale, MAX);
    }

    #[test]
    fn an_overflow_at_scale_one_stops_and_fixed_scales_never_move() {
        let mut s = LossScale {
            scale: 1.0,
            ..LossScale::for_precision(Precision::F16)
        };
        let e = s.after_step(false).unwrap_err().to_string();
        assert!(e.contains("overflow even at loss scale 1"), "{e}");
        for p in [Precision::F32, Precision::Bf16] {
            let mut s = LossScale::for_precision(p);
            assert_eq!(s.after_step(false).unwrap(), Change::Kept);
            assert_eq!(s, LossScale::NONE);
        }
    }
}
