//! Direct convolutions on inputs of a few channels: the networks' first layers (3x3/2 or 7x7/2
//! on the 3-channel image). As im2col + GEMM their reduction is 27 to 147 values, so copying
//! each pixel's taps into a column row and packing per chunk cost about as much as the
//! multiplies. Here each input value is broadcast straight from the image into fused
//! multiply-adds with a register of output-channel weights, a tile of output pixels sharing
//! each weight register, and the bias and activation applied before the one store.

use super::Conv;
use crate::tensor::Feat;

/// Input channels up to which a convolution runs here.
pub(super) const MAX_CIN: usize = 4;

impl Conv {
    /// Whether this convolution takes the direct kernel on this CPU: a dense, undilated one of
    /// at most [`MAX_CIN`] input channels and whole 8-lane vectors of output channels, with a
    /// kernel wider than 1x1, on AVX2 + FMA or AVX-512.
    pub(super) fn thin_input_shape(k: usize, cin: usize, cout: usize, dilation: usize, depthwise: bool) -> bool {
        !depthwise && k > 1 && cin <= MAX_CIN && dilation == 1 && cout.is_multiple_of(8) && has_kernel()
    }

    /// Whether [`Conv::forward`] runs this convolution on the direct kernel, so that its rows
    /// can be computed one by one ([`Conv::thin_input_row`]).
    pub(crate) fn runs_thin_input(&self) -> bool {
        self.int8.is_none()
            && self.winograd.is_none()
            && Self::thin_input_shape(self.k, self.cin, self.cout, self.dilation, self.depthwise)
    }

    /// Output row `oy` of image `b` on `x` into `dst` (ow x cout): the values
    /// [`Conv::forward`] gives there, where [`Conv::runs_thin_input`].
    pub(crate) fn thin_input_row(&self, x: &Feat, (b, oy): (usize, usize), dst: &mut [f32]) {
        thin_row(self, x, (b, oy), dst)
    }

    /// The convolution by the direct kernel: one task per output row.
    pub(super) fn forward_thin_input(&self, x: &Feat) -> Feat {
        assert_eq!(
            self.weight.len(),
            self.k * self.k * self.cin * self.cout,
            "thin-input weights"
        );
        let (oh, ow) = self.out_size(x.h, x.w);
        self.map_by_rows((x.n, oh, ow), |b, oy, dst| thin_row(self, x, (b, oy), dst))
    }
}

pub(super) fn has_kernel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        memseg_nn::simd::FloatIsa::avx2()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The kernel rows of output row `oy` that fall inside the image, each with the offset of its
/// input row in `x` (image `b`).
fn row_sources(conv: &Conv, x: &Feat, (b, oy): (usize, usize)) -> Vec<(usize, usize)> {
    (0..conv.k)
        .filter_map(|ky| {
            let iy = (oy * conv.stride + ky) as isize - conv.pad as isize;
            (iy >= 0 && (iy as usize) < x.h).then(|| (ky, (b * x.h + iy as usize) * x.w * x.c))
        })
        .collect()
}

/// Output row `oy` of image `b` into `dst` (ow x cout), on the float path in use.
fn thin_row(conv: &Conv, x: &Feat, (b, oy): (usize, usize), dst: &mut [f32]) {
    let rows = row_sources(conv, x, (b, oy));
    #[cfg(target_arch = "x86_64")]
    {
        use memseg_nn::simd::FloatIsa;
        if FloatIsa::avx512() {
            // SAFETY: the float path in use, which the CPU has, is AVX-512 (with AVX2 and FMA).
            return unsafe { x86::row_avx512(conv, x, &rows, dst) };
        }
        if FloatIsa::avx2() {
            // SAFETY: the float path in use, which the CPU has, has AVX2 and FMA.
            return unsafe { x86::row_avx2(conv, x, &rows, dst) };
        }
    }
    unreachable!(
        "the thin-input kernel runs only where the CPU has it ({rows:?}, {})",
        dst.len()
    )
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Conv;
    use crate::simd::Vector;
    use crate::tensor::Feat;
    use std::arch::x86_64::{__m256, __m512};

    /// Channels in blocks of 64 (4 registers) over tiles of 4 pixels, the rest in blocks of
    /// 16 or 32 over tiles of 8 pixels, an 8-channel rest on AVX2 registers: at most 16
    /// accumulators.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn row_avx512(conv: &Conv, x: &Feat, rows: &[(usize, usize)], dst: &mut [f32]) {
        let c = conv.cout;
        let mut c0 = 0;
        // SAFETY: the CPU has the instructions; the blocks lie inside the channels.
        unsafe {
            while c - c0 >= 64 {
                row_block::<__m512, 4, 4>(conv, x, rows, c0, dst);
                c0 += 64;
            }
            match (c - c0) / 16 {
                3 => row_block::<__m512, 3, 5>(conv, x, rows, c0, dst),
                2 => row_block::<__m512, 2, 8>(conv, x, rows, c0, dst),
                1 => row_block::<__m512, 1, 8>(conv, x, rows, c0, dst),
                _ => {}
            }
            c0 += (c - c0) / 16 * 16;
            if c0 < c {
                row_block::<__m256, 1, 8>(conv, x, rows, c0, dst);
            }
        }
    }

    /// Channels in blocks of 32 (4 registers) over pairs of pixels, the rest in blocks of 8 to
    /// 24 over tiles of 4 or 3: at most 12 accumulators of the 16 registers.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_avx2(conv: &Conv, x: &Feat, rows: &[(usize, usize)], dst: &mut [f32]) {
        let c = conv.cout;
        let mut c0 = 0;
        // SAFETY: the CPU has the instructions; the blocks lie inside the channels.
        unsafe {
            while c - c0 >= 32 {
                row_block::<__m256, 4, 2>(conv, x, rows, c0, dst);
                c0 += 32;
            }
            match (c - c0) / 8 {
                3 => row_block::<__m256, 3, 3>(conv, x, rows, c0, dst),
                2 => row_block::<__m256, 2, 4>(conv, x, rows, c0, dst),
                1 => row_block::<__m256, 1, 4>(conv, x, rows, c0, dst),
                _ => {}
            }
        }
    }

    /// Channels c0..c0 + LANES·V of the output row `dst`: the pixels whose k columns all lie
    /// inside the image in tiles of `PX`, the edge pixels one at a time with their columns
    /// checked.
    ///
    /// # Safety
    /// The CPU has `F`'s instructions and FMA; the channels lie inside cout; `rows` are in
    /// bounds of `x`.
    #[inline(always)]
    unsafe fn row_block<F: Vector, const V: usize, const PX: usize>(
        conv: &Conv,
        x: &Feat,
        rows: &[(usize, usize)],
        c0: usize,
        dst: &mut [f32],
    ) {
        let (k, stride, pad, c) = (conv.k, conv.stride, conv.pad, conv.cout);
        let ow = dst.len() / c;
        // Output columns lo..hi read only columns inside the image.
        let lo = pad.div_ceil(stride).min(ow);
        let hi = if x.w + pad >= k {
            ((x.w + pad - k) / stride + 1).min(ow)
        } else {
            0
        }
        .max(lo);
        let mut ox = 0;
        // SAFETY: the caller's contract; tiles only in lo..hi.
        unsafe {
            while ox < ow {
                if ox >= lo && ox + PX <= hi {
                    tile::<F, V, PX>(conv, x, rows, (ox, c0), dst.as_mut_ptr());
                    ox += PX;
                } else {
                    tile_checked::<F, V>(conv, x, rows, (ox, c0), dst.as_mut_ptr());
                    ox += 1;
                }
            }
        }
    }

    /// Output pixels ox0..ox0 + PX, channels c0..c0 + LANES·V: the bias, then per kernel row
    /// inside the image its k·cin input values (contiguous in NHWC) each broadcast into V
    /// fused multiply-adds per pixel, the weights loaded once for the tile; the activation,
    /// one store.
    ///
    /// # Safety
    /// As [`row_block`], and every pixel's k columns lie inside the image.
    #[inline(always)]
    unsafe fn tile<F: Vector, const V: usize, const PX: usize>(
        conv: &Conv,
        x: &Feat,
        rows: &[(usize, usize)],
        (ox0, c0): (usize, usize),
        dst: *mut f32,
    ) {
        let (k, stride, cin, c, lanes) = (conv.k, conv.stride, conv.cin, conv.cout, F::LANES);
        let run = k * cin;
        // SAFETY: the caller's contract.
        unsafe {
            let mut acc = [[F::zero(); V]; PX];
            for v in 0..V {
                let b = F::load(conv.bias.as_ptr().add(c0 + lanes * v));
                for a in acc.iter_mut() {
                    a[v] = b;
                }
            }
            let first = ox0 * stride - conv.pad;
            for &(ky, row) in rows {
                let src = x.data.as_ptr().add(row + first * cin);
                let weights = conv.weight.as_ptr().add(ky * run * c + c0);
                for j in 0..run {
                    let mut wt = [F::zero(); V];
                    for (v, wt) in wt.iter_mut().enumerate() {
                        *wt = F::load(weights.add(j * c + lanes * v));
                    }
                    for (p, acc) in acc.iter_mut().enumerate() {
                        let a = F::splat(*src.add(p * stride * cin + j));
                        for (v, acc) in acc.iter_mut().enumerate() {
                            *acc = F::fmadd(a, wt[v], *acc);
                        }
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

    /// One output pixel `ox` at an edge: [`tile`]'s sums with the columns outside the image
    /// (the zero padding) left out.
    ///
    /// # Safety
    /// As [`row_block`].
    #[inline(always)]
    unsafe fn tile_checked<F: Vector, const V: usize>(
        conv: &Conv,
        x: &Feat,
        rows: &[(usize, usize)],
        (ox, c0): (usize, usize),
        dst: *mut f32,
    ) {
        let (k, stride, cin, c, lanes) = (conv.k, conv.stride, conv.cin, conv.cout, F::LANES);
        // SAFETY: the caller's contract; only columns inside the image are read.
        unsafe {
            let mut acc = [F::zero(); V];
            for (v, a) in acc.iter_mut().enumerate() {
                *a = F::load(conv.bias.as_ptr().add(c0 + lanes * v));
            }
            for &(ky, row) in rows {
                for kx in 0..k {
                    let ix = (ox * stride + kx) as isize - conv.pad as isize;
                    if ix < 0 || ix as usize >= x.w {
                        continue;
                    }
                    for ci in 0..cin {
                        let a = F::splat(x.data[row + ix as usize * cin + ci]);
                        let weights = conv.weight.as_ptr().add(((ky * k + kx) * cin + ci) * c + c0);
                        for (v, acc) in acc.iter_mut().enumerate() {
                            *acc = F::fmadd(a, F::load(weights.add(lanes * v)), *acc);
                        }
                    }
                }
            }
            for (v, &a) in acc.iter().enumerate() {
                a.store_act(dst.add(ox * c + c0 + lanes * v), conv.act);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{assert_within, direct_f64, lcg};
    use crate::conv::{Act, WinogradPolicy};

    /// The direct kernel against the definition in float64: the stems' shapes (3x3/2 on 32
    /// channels, 7x7/2 on 64), odd sizes whose edges take the checked pixels on both sides, no
    /// padding, stride 1, channel counts that leave every rest block (8, 24, 40, 48, 80), one
    /// and four input channels, several images.
    #[test]
    fn thin_input_convolution_matches_the_definition() {
        let mut worst = (0.0f64, 0.0f64);
        for &(cin, cout, k, stride, pad, n, h, w) in &[
            (3, 32, 3, 2, 1, 1, 23, 37),
            (3, 64, 7, 2, 3, 2, 19, 29),
            (3, 24, 3, 1, 1, 1, 9, 17),
            (1, 40, 3, 2, 0, 1, 11, 31),
            (4, 48, 5, 1, 2, 1, 7, 26),
            (3, 80, 3, 2, 1, 3, 6, 45),
            (2, 8, 3, 1, 1, 1, 5, 3),
        ] {
            assert!(Conv::thin_input_shape(k, cin, cout, 1, false) || !has_kernel());
            let weights: Vec<f32> = lcg(cout * cin * k * k, (cout + k) as u64);
            let bias = lcg(cout, 5);
            let x = Feat::new(
                n,
                h,
                w,
                cin,
                lcg(n * h * w * cin, (h * w) as u64).iter().map(|v| 4.0 * v).collect(),
            );
            for act in [Act::None, Act::Relu6] {
                let conv = Conv::new(
                    &weights,
                    Some(&bias),
                    (cout, cin, k),
                    1,
                    stride,
                    1,
                    pad,
                    None,
                    act,
                    WinogradPolicy::Off,
                );
                let want = direct_f64(&x, (&weights, &bias), (cout, k), (stride, 1, pad), act);
                let got = conv.forward(&x);
                let case = format!("{cin}->{cout} {k}x{k}/{stride} p{pad} {n}x{h}x{w} {act:?}");
                assert_within(&case, &got.data, &want, 1e-6, &mut worst);
            }
        }
        println!("worst relative difference {:.2e}, max abs {:.2e}", worst.0, worst.1);
    }
}
