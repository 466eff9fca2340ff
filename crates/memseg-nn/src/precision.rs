//! Mixed precision: the convolutions of a forward pass in bf16 or f16 while everything else,
//! and every parameter, stays f32.
//!
//! Inside [`autocast`], [`crate::conv::conv2d`] casts its input, weight and bias to the compute
//! type, convolves there, and casts the result back to f32. The casts are operations of the
//! autodiff graph, so the backward pass runs the convolution's gradients in the compute type
//! and hands f32 gradients to the f32 parameters (the "master weights"). Batch norm, the
//! memory read and write, attention, resizing and the losses see f32 tensors only, as PyTorch's
//! autocast keeps normalisation, softmax and losses in f32.

use burn::tensor::FloatDType;
use serde::{Deserialize, Serialize};
use std::cell::Cell;
use std::fmt;

/// The type a training step's convolutions compute in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in f32.
    #[default]
    F32,
    /// Convolutions in bfloat16 (f32's range, 8 bits of mantissa): no loss scaling needed.
    Bf16,
    /// Convolutions in IEEE half (range ±65504, 11 bits of mantissa): gradients need a loss scale.
    F16,
}

impl Precision {
    pub const NAMES: [&'static str; 3] = ["f32", "bf16", "f16"];

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Self::F32),
            "bf16" => Some(Self::Bf16),
            "f16" => Some(Self::F16),
            _ => None,
        }
    }

    /// The compute type of the convolutions, `None` for f32.
    pub fn compute_dtype(self) -> Option<FloatDType> {
        match self {
            Self::F32 => None,
            Self::Bf16 => Some(FloatDType::BF16),
            Self::F16 => Some(FloatDType::F16),
        }
    }

    /// Whether gradients of this precision need a loss scale to stay out of the subnormals.
    pub fn needs_loss_scale(self) -> bool {
        self == Self::F16
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::F16 => "f16",
        })
    }
}

thread_local! {
    /// The compute type of this thread's forward pass (data-parallel ranks are threads or
    /// processes, each with its own).
    static COMPUTE: Cell<Option<FloatDType>> = const { Cell::new(None) };
}

/// Runs `f` with the convolutions it builds computing in `precision` (f32: unchanged). The
/// previous setting comes back afterwards, also when `f` panics.
pub fn autocast<R>(precision: Precision, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<FloatDType>);
    impl Drop for Restore {
        fn drop(&mut self) {
            COMPUTE.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(COMPUTE.with(|c| c.replace(precision.compute_dtype())));
    f()
}

/// The compute type set by the innermost [`autocast`] on this thread, `None` outside one (or
/// inside an f32 one).
pub fn compute_dtype() -> Option<FloatDType> {
    COMPUTE.with(Cell::get)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn autocast_sets_and_restores_the_compute_type() {
        assert_eq!(compute_dtype(), None);
        autocast(Precision::Bf16, || {
            assert_eq!(compute_dtype(), Some(FloatDType::BF16));
            autocast(Precision::F32, || assert_eq!(compute_dtype(), None));
            assert_eq!(compute_dtype(), Some(FloatDType::BF16));
        });
        assert_eq!(compute_dtype(), None);
        let caught = std::panic::catch_unwind(|| autocast(Precision::F16, || panic!("inside")));
        assert!(caught.is_err());
        assert_eq!(compute_dtype(), None, "restored after a panic");
    }

    #[test]
    fn names_round_trip() {
        for name in Precision::NAMES {
            assert_eq!(Precision::parse(name).unwrap().to_string(), name);
        }
        assert_eq!(Precision::parse("fp16"), None);
        assert!(Precision::F16.needs_loss_scale() && !Precision::Bf16.needs_loss_scale());
    }
}
