//! Depthwise convolutions: a direct kernel over contiguous channels, one output row at a time
//! (also the depthwise step of the fused inverted residual).

use super::Conv;
use crate::tensor::Feat;
use rayon::prelude::*;

impl Conv {
    pub(super) fn forward_depthwise(&self, x: &Feat) -> Feat {
        let (oh, ow) = self.out_size(x.h, x.w);
        let c = self.cout;
        let mut out: Vec<f32> = Vec::with_capacity(x.n * oh * ow * c);
        out.spare_capacity_mut()[..x.n * oh * ow * c]
            .par_chunks_mut(ow * c)
            .enumerate()
            .for_each(|(row, dst)| {
                // SAFETY: f32 has no invalid bit patterns, and depthwise_row writes every
                // element of the row before anything reads it.
                let dst = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut f32, dst.len()) };
                let (b, oy) = (row / oh, row % oh);
                let taps = self.row_taps(oy, x.h, |iy| (b * x.h + iy) * x.w * c);
                depthwise_row(self, &x.data, x.w, &taps, dst);
            });
        // SAFETY: every row was written above.
        unsafe { out.set_len(x.n * oh * ow * c) };
        Feat::new(x.n, oh, ow, c, out)
    }

    /// The taps of output row `oy` whose input row lies inside the `h` rows of the input, each
    /// with the offset of that input row in the source buffer (`row_offset(iy)`).
    pub(crate) fn row_taps(&self, oy: usize, h: usize, row_offset: impl Fn(usize) -> usize) -> Vec<RowTap> {
        (0..self.k * self.k)
            .filter_map(|t| {
                let (iy, _) = self.source(oy, 0, t);
                (iy >= 0 && (iy as usize) < h).then(|| RowTap {
                    weights: t * self.cout,
                    row: row_offset(iy as usize),
                    dx: ((t % self.k) * self.dilation) as isize - self.pad as isize,
                })
            })
            .collect()
    }
}

/// One tap of a depthwise output row ([`Conv::row_taps`]): where its weights start, where its
/// input row starts in the source buffer, and its column offset (input column = output column
/// x stride + `dx`), so the per-pixel loop does no division.
pub(crate) struct RowTap {
    weights: usize,
    row: usize,
    dx: isize,
}

crate::simd::multiversion! {
    /// One output row of a depthwise convolution into `dst` (ow x c), from the input rows of
    /// width `w_in` that `taps` names in `src` ([`Conv::row_taps`]): per pixel and block of
    /// channels, the accumulators stay in registers over the taps.
    pub(crate) fn depthwise_row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
        let c = conv.cout;
        for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
            let mut c0 = 0;
            while c0 < c {
                let left = c - c0;
                c0 += if left >= 64 {
                    depthwise_block::<64>(conv, src, w_in, ox, taps, c0, px)
                } else if left >= 16 {
                    depthwise_block::<16>(conv, src, w_in, ox, taps, c0, px)
                } else {
                    depthwise_block::<1>(conv, src, w_in, ox, taps, c0, px)
                };
            }
        }
    }
}

/// Channels `c0..c0 + N` of one depthwise output pixel; returns N. Bias first, then the taps in
/// order (the same sums in every build).
#[inline(always)]
fn depthwise_block<const N: usize>(
    conv: &Conv,
    src: &[f32],
    w_in: usize,
    ox: usize,
    taps: &[RowTap],
    c0: usize,
    px: &mut [f32],
) -> usize {
    let c = conv.cout;
    let mut acc = [0.0f32; N];
    acc.copy_from_slice(&conv.bias[c0..c0 + N]);
    let x0 = (ox * conv.stride) as isize;
    for tap in taps {
        let ix = x0 + tap.dx;
        if ix < 0 || ix as usize >= w_in {
            continue;
        }
        let s = tap.row + ix as usize * c + c0;
        let src: &[f32; N] = src[s..s + N].try_into().expect("channel block");
        let w: &[f32; N] = conv.weight[tap.weights + c0..tap.weights + c0 + N]
            .try_into()
            .expect("channel block");
        for i in 0..N {
            acc[i] += src[i] * w[i];
        }
    }
    for (d, a) in px[c0..c0 + N].iter_mut().zip(acc) {
        *d = conv.act.apply(a);
    }
    N
}
