//! The operator set the network's forward pass is written in, once: [`Native`] executes it on
//! NHWC maps, the ONNX exporter records it as a graph. One definition of the network keeps the
//! exported file and the runtime from drifting apart.

use crate::conv::Conv;
use crate::inverted_residual::InvertedResidual;
use crate::memory_read::MemoryRead;
use crate::ops;
use crate::tensor::Feat;

pub(crate) trait Exec {
    type T: Clone;
    fn conv(&mut self, c: &Conv, x: &Self::T) -> Self::T;
    /// `a + b`, elementwise.
    fn add(&mut self, a: Self::T, b: &Self::T) -> Self::T;
    fn relu(&mut self, x: Self::T) -> Self::T;
    /// `p` zeros on each side of the spatial dimensions.
    fn pad(&mut self, x: &Self::T, p: usize) -> Self::T;
    /// 3x3 max pooling, stride 2, padding 1.
    fn max_pool_3x3_s2(&mut self, x: &Self::T) -> Self::T;
    /// PyTorch's adaptive average pooling to `bins x bins`.
    fn adaptive_avg_pool(&mut self, x: &Self::T, bins: usize) -> Self::T;
    /// Bilinear resize of `x` to the spatial size of `like`.
    fn resize_like(&mut self, x: &Self::T, like: &Self::T, align_corners: bool) -> Self::T;
    /// Concatenation along the channels.
    fn concat(&mut self, parts: &[Self::T]) -> Self::T;
    fn position_attention(&mut self, q: &Self::T, k: &Self::T, v: &Self::T, x: &Self::T, gamma: f32) -> Self::T;
    fn channel_attention(&mut self, x: &Self::T, gamma: f32) -> Self::T;
    fn memory_read(&mut self, m: &MemoryRead, f: Self::T) -> Self::T;
    /// MobileNetV2's block: its operators one by one unless the executor fuses them (the runtime
    /// does where the expanded map is large).
    fn inverted_residual(&mut self, b: &InvertedResidual, x: Self::T) -> Self::T
    where
        Self: Sized,
    {
        b.forward_ops(self, x)
    }
    /// MobileNetV2's stem and first block: the stem, then the block, unless the executor
    /// fuses them (the runtime does where the stem runs row by row).
    fn stem_and_block(&mut self, stem: &Conv, b: &InvertedResidual, x: &Self::T) -> Self::T
    where
        Self: Sized,
    {
        let y = self.conv(stem, x);
        self.inverted_residual(b, y)
    }
}

/// Runs the operators on NHWC maps.
pub(crate) struct Native;

impl Exec for Native {
    type T = Feat;

    fn conv(&mut self, c: &Conv, x: &Feat) -> Feat {
        c.forward(x)
    }

    fn add(&mut self, mut a: Feat, b: &Feat) -> Feat {
        a.add_assign(b);
        a
    }

    fn relu(&mut self, mut x: Feat) -> Feat {
        x.relu();
        x
    }

    fn pad(&mut self, x: &Feat, p: usize) -> Feat {
        x.padded(p)
    }

    fn max_pool_3x3_s2(&mut self, x: &Feat) -> Feat {
        crate::profile::timed(|| "max pool".into(), || ops::max_pool_3x3_s2(x))
    }

    fn adaptive_avg_pool(&mut self, x: &Feat, bins: usize) -> Feat {
        ops::adaptive_avg_pool(x, bins)
    }

    fn resize_like(&mut self, x: &Feat, like: &Feat, align_corners: bool) -> Feat {
        ops::resize_bilinear(x, like.h, like.w, align_corners)
    }

    fn concat(&mut self, parts: &[Feat]) -> Feat {
        let refs: Vec<&Feat> = parts.iter().collect();
        Feat::concat(&refs)
    }

    fn position_attention(&mut self, q: &Feat, k: &Feat, v: &Feat, x: &Feat, gamma: f32) -> Feat {
        ops::position_attention(q, k, v, x, gamma)
    }

    fn channel_attention(&mut self, x: &Feat, gamma: f32) -> Feat {
        ops::channel_attention(x, gamma)
    }

    fn memory_read(&mut self, m: &MemoryRead, f: Feat) -> Feat {
        crate::profile::timed(|| "memory read".into(), || m.forward(f))
    }

    fn stem_and_block(&mut self, stem: &Conv, b: &InvertedResidual, x: &Feat) -> Feat {
        if b.fuses_after_stem(stem) {
            crate::profile::timed(|| b.stem_profile_label(stem, x), || b.forward_fused_after_stem(stem, x))
        } else {
            let y = self.conv(stem, x);
            self.inverted_residual(b, y)
        }
    }

    fn inverted_residual(&mut self, b: &InvertedResidual, x: Feat) -> Feat {
        if b.fuses_int8_on(&x) {
            crate::profile::timed(
                || format!("{} int8 fused", b.profile_label(&x)),
                || b.forward_int8_fused(&x),
            )
        } else if b.runs_int8() {
            crate::profile::timed(|| format!("{} int8", b.profile_label(&x)), || b.forward_int8(&x))
        } else if b.fuses_on(&x) {
            crate::profile::timed(|| b.profile_label(&x), || b.forward_fused(&x))
        } else if b.fusable() && b.expand.is_some() {
            crate::profile::timed(|| format!("{} split", b.profile_label(&x)), || b.forward_split(&x))
        } else {
            b.forward_ops(self, x)
        }
    }
}
