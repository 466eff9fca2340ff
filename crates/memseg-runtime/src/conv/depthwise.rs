//! Depthwise convolutions: a direct kernel over contiguous channels, one output row at a time
//! (also the depthwise step of the fused inverted residual).

use super::Conv;
use crate::tensor::Feat;

impl Conv {
    pub(super) fn forward_depthwise(&self, x: &Feat) -> Feat {
        let (oh, ow) = self.out_size(x.h, x.w);
        let c = self.cout;
        self.map_by_rows((x.n, oh, ow), |b, oy, dst| {
            let taps = self.row_taps(oy, x.h, |iy| (b * x.h + iy) * x.w * c);
            depthwise_row(self, &x.data, x.w, &taps, dst);
        })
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

/// One output row of a depthwise convolution into `dst` (ow x c), from the input rows of width
/// `w_in` that `taps` names in `src` ([`Conv::row_taps`]): per block of channels and pixel (or
/// tile of pixels), the accumulators stay in registers over the taps.
pub(crate) fn depthwise_row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx512::takes_kernel(conv.cout) {
        avx512::depthwise_row(conv, src, w_in, taps, dst);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx2::takes_kernel(conv.cout) {
        avx2::depthwise_row(conv, src, w_in, taps, dst);
        return;
    }
    depthwise_row_portable(conv, src, w_in, taps, dst);
}

/// The sizes the explicit kernels read unchecked: `c` a multiple of 8, every tap's input row
/// and weights inside the slices.
#[cfg(target_arch = "x86_64")]
fn check_row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &[f32]) {
    let c = conv.cout;
    assert!(c.is_multiple_of(8) && dst.len().is_multiple_of(c), "depthwise row size");
    assert!(
        conv.weight.len() >= conv.k * conv.k * c && conv.bias.len() == c,
        "depthwise weights"
    );
    // Every tap's input row must hold w_in pixels: the kernels read src unchecked.
    assert!(
        taps.iter().all(|t| t.row + w_in * c <= src.len()),
        "depthwise input rows"
    );
    assert!(
        taps.iter().all(|t| t.weights + c <= conv.weight.len()),
        "depthwise tap weights"
    );
}

crate::simd::multiversion! {
    /// [`depthwise_row`] for any channel count and CPU: bias first, then the taps in order, with
    /// separate multiplies and adds (the same sums in every build).
    fn depthwise_row_portable(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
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
/// order.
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

/// The AVX2 + FMA kernel (for CPUs without AVX-512; those with it take [`avx512`]'s): the
/// portable loop, compiled for AVX2, multiplies and adds separately and reloads both operands
/// for every tap. Here each tap is one fused multiply-add per 8 channels with the input read
/// in the instruction; a row is taken in blocks of 16 channels, each over the whole row, its
/// inner pixels four at a time on the tap's weights loaded once ([`row_block`]; see
/// docs/runtime.md for the figures).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Conv, RowTap};
    use std::arch::x86_64::*;

    /// Whether the float path in use runs the kernel on `c` channels (whole 8-lane vectors).
    pub(super) fn takes_kernel(c: usize) -> bool {
        c.is_multiple_of(8) && memseg_nn::simd::FloatIsa::avx2()
    }

    pub(super) fn depthwise_row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
        super::check_row(conv, src, w_in, taps, dst);
        // SAFETY: the CPU has AVX2 and FMA (takes_kernel, checked by the caller), and the
        // sizes were checked above.
        unsafe { row(conv, src, w_in, taps, dst) }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
        let c = conv.cout;
        let ptrs = (src.as_ptr(), conv.weight.as_ptr());
        let mut c0 = 0;
        // SAFETY: channels c0..c0 + 8·V of each pixel, of each tap's input pixel (in bounds:
        // see `row_block`) and of the weights lie inside the slices (the sizes checked in
        // depthwise_row). 8 accumulators of the 16 registers: 4 pixels of 16 channels took
        // 0.74-0.92x the time of 2 of 32 (the AVX2 kernel timed on a Zen 5, docs/history).
        unsafe {
            while c - c0 >= 16 {
                super::row_block::<__m256, 2, 4>(conv, ptrs, w_in, taps, c0, dst);
                c0 += 16;
            }
            if c0 < c {
                super::row_block::<__m256, 1, 4>(conv, ptrs, w_in, taps, c0, dst);
            }
        }
        debug_assert!(c.is_multiple_of(8), "whole 8-channel vectors");
    }
}

/// The AVX-512 kernel: the AVX2 kernel's loop on 16-channel registers, a row in blocks of 64
/// channels with its inner pixels four at a time (an 8-channel rest on the AVX2 registers).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Conv, RowTap};
    use std::arch::x86_64::*;

    /// Whether the float path in use runs the kernel on `c` channels (whole 8-lane vectors).
    pub(super) fn takes_kernel(c: usize) -> bool {
        c.is_multiple_of(8) && memseg_nn::simd::FloatIsa::avx512()
    }

    pub(super) fn depthwise_row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
        super::check_row(conv, src, w_in, taps, dst);
        // SAFETY: the CPU has AVX-512F, AVX2 and FMA (takes_kernel, checked by the caller),
        // and the sizes were checked above.
        unsafe { row(conv, src, w_in, taps, dst) }
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn row(conv: &Conv, src: &[f32], w_in: usize, taps: &[RowTap], dst: &mut [f32]) {
        let c = conv.cout;
        let ptrs = (src.as_ptr(), conv.weight.as_ptr());
        let mut c0 = 0;
        // SAFETY: as in the AVX2 kernel: channels c0.. of each pixel, of each tap's input pixel
        // (in bounds: see `row_block`) and of the weights lie inside the slices (the sizes
        // checked in depthwise_row). 16 accumulators of the 32 registers.
        unsafe {
            while c - c0 >= 64 {
                super::row_block::<__m512, 4, 4>(conv, ptrs, w_in, taps, c0, dst);
                c0 += 64;
            }
            match (c - c0) / 16 {
                3 => super::row_block::<__m512, 3, 4>(conv, ptrs, w_in, taps, c0, dst),
                2 => super::row_block::<__m512, 2, 4>(conv, ptrs, w_in, taps, c0, dst),
                1 => super::row_block::<__m512, 1, 4>(conv, ptrs, w_in, taps, c0, dst),
                _ => {}
            }
            c0 += (c - c0) / 16 * 16;
            if c0 < c {
                super::row_block::<__m256, 1, 4>(conv, ptrs, w_in, taps, c0, dst);
            }
        }
    }
}

/// The output columns `lo..hi` of a row whose every tap reads inside the input row's `w_in`
/// pixels (the rest read the padding on one side).
#[cfg(target_arch = "x86_64")]
fn interior(stride: usize, w_in: usize, taps: &[RowTap], ow: usize) -> (usize, usize) {
    let (min_dx, max_dx) = taps
        .iter()
        .fold((0isize, 0isize), |(lo, hi), t| (lo.min(t.dx), hi.max(t.dx)));
    let lo = ((-min_dx) as usize).div_ceil(stride).min(ow);
    let room = w_in as isize - max_dx;
    let hi = if room <= 0 {
        0
    } else {
        ((room as usize - 1) / stride + 1).min(ow)
    };
    (lo, hi.max(lo))
}

/// Channels c0..c0 + LANES·V of a whole output row `dst`: the pixels whose taps all read
/// inside the input row in tiles of `PX` ([`pixel_tile`]), the edge pixels one by one
/// ([`vector_block`], which skips their taps in the padding). A block's weights (up to 9 taps
/// of V vectors) stay in L1 while it walks the row.
///
/// # Safety
/// As [`vector_block`], for every pixel of `dst`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn row_block<F: crate::simd::Vector, const V: usize, const PX: usize>(
    conv: &Conv,
    ptrs: (*const f32, *const f32),
    w_in: usize,
    taps: &[RowTap],
    c0: usize,
    dst: &mut [f32],
) {
    let (c, stride) = (conv.cout, conv.stride);
    let ow = dst.len() / c;
    let (lo, hi) = interior(stride, w_in, taps, ow);
    let mut ox = 0;
    // SAFETY: the caller's contract; the tiles' pixels lie in lo..hi.
    unsafe {
        while ox < ow {
            if ox >= lo && ox + PX <= hi {
                pixel_tile::<F, V, PX>(conv, ptrs, taps, (ox, c0), dst.as_mut_ptr());
                ox += PX;
            } else {
                let x0 = (ox * stride) as isize;
                vector_block::<F, V>(conv, ptrs, (x0, w_in), taps, c0, &mut dst[ox * c..(ox + 1) * c]);
                ox += 1;
            }
        }
    }
}

/// Channels c0..c0 + LANES·V of output pixels ox0..ox0 + PX, all of whose taps read inside
/// the input row: per tap its V weight vectors are loaded once for the PX pixels, and the
/// inputs are read in the FMAs, with no bounds check. The same operations in the same order
/// as [`vector_block`] per output value.
///
/// # Safety
/// The CPU has `F`'s instructions and FMA; every tap's input pixels `ox·stride + dx` lie
/// inside its input row; the channels lie inside the pixels and the weights; `dst` is the
/// row's output.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pixel_tile<F: crate::simd::Vector, const V: usize, const PX: usize>(
    conv: &Conv,
    (src, w): (*const f32, *const f32),
    taps: &[RowTap],
    (ox0, c0): (usize, usize),
    dst: *mut f32,
) {
    let (c, stride, lanes) = (conv.cout, conv.stride, F::LANES);
    // SAFETY: the caller's contract.
    unsafe {
        let mut acc = [[F::zero(); V]; PX];
        for v in 0..V {
            let b = F::load(conv.bias.as_ptr().add(c0 + lanes * v));
            for a in acc.iter_mut() {
                a[v] = b;
            }
        }
        for tap in taps {
            let mut wt = [F::zero(); V];
            for (v, wt) in wt.iter_mut().enumerate() {
                *wt = F::load(w.add(tap.weights + c0 + lanes * v));
            }
            let first = ((ox0 * stride) as isize + tap.dx) as usize;
            let row = src.add(tap.row + first * c + c0);
            for (p, acc) in acc.iter_mut().enumerate() {
                let s = row.add(p * stride * c);
                for (v, a) in acc.iter_mut().enumerate() {
                    *a = F::fmadd(F::load(s.add(lanes * v)), wt[v], *a);
                }
            }
        }
        for (p, acc) in acc.iter().enumerate() {
            for (v, &a) in acc.iter().enumerate() {
                a.store_act(dst.add((ox0 + p) * c + c0 + lanes * v), conv.act);
            }
        }
    }
}

/// Channels c0..c0 + LANES·V of one output pixel on vectors `F`: the bias, one FMA per in-bounds
/// tap and vector, the activation, one store. Inlined into each kernel, so that it is compiled
/// with that kernel's instruction set.
///
/// # Safety
/// The CPU has `F`'s instructions and FMA; the channels lie inside the pixel, each tap's input
/// pixel and the weights (input columns outside 0..w_in are skipped here).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn vector_block<F: crate::simd::Vector, const V: usize>(
    conv: &Conv,
    (src, w): (*const f32, *const f32),
    (x0, w_in): (isize, usize),
    taps: &[RowTap],
    c0: usize,
    px: &mut [f32],
) {
    let c = conv.cout;
    // SAFETY: the caller's contract.
    unsafe {
        let mut acc = [F::load(conv.bias.as_ptr().add(c0)); V];
        for (v, a) in acc.iter_mut().enumerate().skip(1) {
            *a = F::load(conv.bias.as_ptr().add(c0 + F::LANES * v));
        }
        for tap in taps {
            let ix = x0 + tap.dx;
            if ix < 0 || ix as usize >= w_in {
                continue;
            }
            let s = src.add(tap.row + ix as usize * c + c0);
            let wt = w.add(tap.weights + c0);
            for (v, a) in acc.iter_mut().enumerate() {
                *a = F::fmadd(F::load(s.add(F::LANES * v)), F::load(wt.add(F::LANES * v)), *a);
            }
        }
        for (v, &a) in acc.iter().enumerate() {
            a.store_act(px.as_mut_ptr().add(c0 + F::LANES * v), conv.act);
        }
    }
}

/// The explicit kernels the float path in use runs on `c` channels (the tests run each).
#[cfg(test)]
pub(crate) fn kernels(c: usize) -> Vec<&'static str> {
    #[cfg(target_arch = "x86_64")]
    {
        [("avx512", avx512::takes_kernel(c)), ("avx2", avx2::takes_kernel(c))]
            .into_iter()
            .filter(|(_, runs)| *runs)
            .map(|(name, _)| name)
            .collect()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = c;
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{act_f64, assert_within, lcg};
    use crate::conv::{Act, WinogradPolicy};

    /// The depthwise 3x3 convolution in float64, from the definition (weights `[c][3][3]`).
    fn definition(x: &Feat, w: &[f32], bias: &[f32], (stride, d, pad): (usize, usize, usize), act: Act) -> Vec<f64> {
        let c = x.c;
        let span = 2 * d + 1;
        let (oh, ow) = ((x.h + 2 * pad - span) / stride + 1, (x.w + 2 * pad - span) / stride + 1);
        let mut out = Vec::with_capacity(x.n * oh * ow * c);
        for b in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for ch in 0..c {
                        let mut s = bias[ch] as f64;
                        for t in 0..9 {
                            let iy = (oy * stride + (t / 3) * d) as isize - pad as isize;
                            let ix = (ox * stride + (t % 3) * d) as isize - pad as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < x.h && (ix as usize) < x.w {
                                let v = x.data[((b * x.h + iy as usize) * x.w + ix as usize) * c + ch];
                                s += v as f64 * w[ch * 9 + t] as f64;
                            }
                        }
                        out.push(act_f64(act, s));
                    }
                }
            }
        }
        out
    }

    /// Channel counts that take every block width of the AVX2 kernel (8 to 64 lanes and a
    /// 64 + 8·r split: 8, 24, 32, 56, 72, 136) and one that is not a whole number of vectors (12,
    /// the portable loop), with strides 1 and 2, dilations 1 and 2, padding 0 to 2 and each
    /// activation: within 1e-6 of the float64 definition per tensor, through the dispatch (the
    /// kernel where this CPU has it) and through the portable loop.
    #[test]
    fn depthwise_matches_the_definition() {
        println!("explicit depthwise kernels on this CPU: {:?}", kernels(32));
        let mut worst = (0.0f64, 0.0f64);
        for (c, (h, w), (stride, d, pad)) in [
            (8, (5, 7), (1, 1, 1)),
            (24, (6, 9), (2, 1, 1)),
            (32, (7, 6), (1, 2, 2)),
            (56, (4, 5), (1, 1, 0)),
            (72, (5, 8), (2, 2, 2)),
            (136, (3, 4), (1, 1, 1)),
            (160, (3, 5), (2, 1, 1)),
            (12, (5, 5), (1, 1, 1)),
            // Rows wide enough for tiles of pixels between the edges, on every channel block
            // of both kernels (64 + 16 + 8, 4 x 16, 2 x 16 + 8, 144 = 2 x 64 + 16, 24 = 3 x 8).
            (88, (3, 43), (1, 2, 2)),
            (64, (4, 23), (1, 1, 1)),
            (40, (3, 29), (2, 1, 1)),
            (144, (4, 19), (1, 1, 0)),
            (24, (3, 37), (1, 4, 4)),
            (48, (2, 45), (2, 2, 2)),
        ] {
            let weights: Vec<f32> = lcg(c * 9, c as u64).iter().map(|v| v * 2.0).collect();
            let bias = lcg(c, 3);
            let x = Feat::new(
                2,
                h,
                w,
                c,
                lcg(2 * h * w * c, (h * w) as u64).iter().map(|v| v * 8.0).collect(),
            );
            for act in [Act::None, Act::Relu, Act::Relu6] {
                let conv = Conv::new(
                    &weights,
                    Some(&bias),
                    (c, c, 3),
                    c,
                    stride,
                    d,
                    pad,
                    None,
                    act,
                    WinogradPolicy::Off,
                );
                let want = definition(&x, &weights, &bias, (stride, d, pad), act);
                let (oh, ow) = conv.out_size(h, w);
                let by_rows = |kernel: &dyn Fn(&[RowTap], &mut [f32])| {
                    let mut out = vec![f32::NAN; 2 * oh * ow * c];
                    for (row, dst) in out.chunks_exact_mut(ow * c).enumerate() {
                        let (b, oy) = (row / oh, row % oh);
                        kernel(&conv.row_taps(oy, h, |iy| (b * h + iy) * w * c), dst);
                    }
                    out
                };
                let mut paths = vec![
                    ("dispatch", conv.forward(&x).data),
                    (
                        "portable",
                        by_rows(&|taps, dst| depthwise_row_portable(&conv, &x.data, w, taps, dst)),
                    ),
                ];
                #[cfg(target_arch = "x86_64")]
                for kernel in kernels(c) {
                    let row = |taps: &[RowTap], dst: &mut [f32]| match kernel {
                        "avx512" => avx512::depthwise_row(&conv, &x.data, w, taps, dst),
                        _ => avx2::depthwise_row(&conv, &x.data, w, taps, dst),
                    };
                    paths.push((kernel, by_rows(&row)));
                }
                for (path, got) in paths {
                    let case = format!("{path} c{c} {h}x{w} s{stride} d{d} p{pad} {act:?}");
                    assert_within(&case, &got, &want, 1e-6, &mut worst);
                }
            }
        }
        println!("worst relative difference {:.2e}, max abs {:.2e}", worst.0, worst.1);
    }
}
