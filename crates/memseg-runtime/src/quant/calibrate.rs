//! Calibration: the range of every convolution's input over a set of images, recorded while
//! the f32 network runs them operator by operator.

use crate::conv::Conv;
use crate::exec::{Exec, Native};
use crate::inverted_residual::InvertedResidual;
use crate::memory_read::MemoryRead;
use crate::tensor::Feat;
use std::collections::HashMap;

/// The input range `(min, max)` of each convolution of a network, in the order of
/// [`crate::FastModel::convs_mut`]; `None` for those that stay f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    pub ranges: Vec<Option<(f32, f32)>>,
    /// How many images the ranges were taken over.
    pub images: usize,
}

/// [`Native`] that also records each convolution's input range, by the convolution's address
/// (valid while the model is borrowed).
#[derive(Default)]
pub(crate) struct Recorder {
    pub(crate) ranges: HashMap<usize, (f32, f32)>,
}

impl Recorder {
    fn record(&mut self, c: &Conv, x: &Feat) {
        let (lo, hi) = x.data.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
        let e = self
            .ranges
            .entry(c as *const Conv as usize)
            .or_insert((f32::INFINITY, f32::NEG_INFINITY));
        *e = (e.0.min(lo), e.1.max(hi));
    }
}

impl Exec for Recorder {
    type T = Feat;

    fn conv(&mut self, c: &Conv, x: &Feat) -> Feat {
        self.record(c, x);
        Native.conv(c, x)
    }

    fn add(&mut self, a: Feat, b: &Feat) -> Feat {
        Native.add(a, b)
    }

    fn relu(&mut self, x: Feat) -> Feat {
        Native.relu(x)
    }

    fn pad(&mut self, x: &Feat, p: usize) -> Feat {
        Native.pad(x, p)
    }

    fn max_pool_3x3_s2(&mut self, x: &Feat) -> Feat {
        Native.max_pool_3x3_s2(x)
    }

    fn adaptive_avg_pool(&mut self, x: &Feat, bins: usize) -> Feat {
        Native.adaptive_avg_pool(x, bins)
    }

    fn resize_like(&mut self, x: &Feat, like: &Feat, align_corners: bool) -> Feat {
        Native.resize_like(x, like, align_corners)
    }

    fn concat(&mut self, parts: &[Feat]) -> Feat {
        Native.concat(parts)
    }

    fn position_attention(&mut self, q: &Feat, k: &Feat, v: &Feat, x: &Feat, gamma: f32) -> Feat {
        Native.position_attention(q, k, v, x, gamma)
    }

    fn channel_attention(&mut self, x: &Feat, gamma: f32) -> Feat {
        Native.channel_attention(x, gamma)
    }

    fn memory_read(&mut self, m: &MemoryRead, f: Feat) -> Feat {
        Native.memory_read(m, f)
    }

    // Operator by operator, so that the block's convolutions pass through `conv`.
    fn inverted_residual(&mut self, b: &InvertedResidual, x: Feat) -> Feat {
        b.forward_ops(self, x)
    }
}
