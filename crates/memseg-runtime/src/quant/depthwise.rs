//! The int8 depthwise convolution: the u8 codes of a map padded with its zero point
//! ([`CodeMap`]) times s8 weights per channel. A product is an integer of magnitude at most
//! 255 x 127 and an output sums nine of them (3x3), far below 2²⁴: those sums are exact in
//! f32, so the vector kernels convert the codes to floats and multiply-add them with the
//! weights (held as floats), and get the integers a plain integer sum gets (the portable
//! path's). The padding holds the zero point, so every output reads all its taps and the zero
//! point's share of its sum is one offset per channel. The epilogue is the dense kernels':
//! `(sum - offset) · multiplier + bias`, the activation, then f32 or the next layer's codes.
//!
//! Between two int8 1x1 layers (MobileNetV2's blocks on the small maps) this keeps the
//! expanded maps as bytes: a quarter of the f32 traffic, and no quantisation pass before the
//! projection.

use super::{CodeMap, DEPTHWISE_WEIGHT_MAX, Int8Conv, Isa, OutRows, RowOut};
use crate::conv::{Act, Conv};

/// The quantised weights of a depthwise convolution.
#[derive(Clone, Debug)]
pub(crate) struct DepthwiseWeights {
    /// `[tap][c]`: integers in [-DEPTHWISE_WEIGHT_MAX, DEPTHWISE_WEIGHT_MAX], as floats.
    q: Vec<f32>,
    /// Per channel: the zero point's share of every sum, `zero_point · Σ_taps q` (an integer).
    offset: Vec<f32>,
}

impl DepthwiseWeights {
    /// From the weights `q[tap][c]` and the zero point's share of each (`tap_offsets`, the
    /// same layout).
    pub(crate) fn new(q: &[i8], tap_offsets: &[i32], c: usize) -> Self {
        assert_eq!(q.len(), tap_offsets.len(), "int8 depthwise offsets");
        let mut offset = vec![0i32; c];
        for row in tap_offsets.chunks_exact(c) {
            for (o, &t) in offset.iter_mut().zip(row) {
                *o += t;
            }
        }
        debug_assert!(q.iter().all(|&v| (v as i32).abs() <= DEPTHWISE_WEIGHT_MAX));
        Self {
            q: q.iter().map(|&v| v as f32).collect(),
            offset: offset.iter().map(|&o| o as f32).collect(),
        }
    }

    /// The weights in PyTorch's layout `[c][1][ky][kx]`.
    pub(crate) fn weights_oihw(&self, c: usize, taps: usize) -> Vec<i8> {
        let mut w = vec![0i8; c * taps];
        for ch in 0..c {
            for t in 0..taps {
                w[ch * taps + t] = self.q[t * c + ch] as i8;
            }
        }
        w
    }

    /// `conv`'s output rows on `input` into `rows` (every pixel and channel of them).
    pub(crate) fn forward(&self, conv: &Conv, int8: &Int8Conv, input: &CodeMap, rows: OutRows) {
        assert!(input.pad == conv.pad && input.c == conv.cout, "int8 depthwise input");
        let (hp, wp, c4) = (input.hp(), input.wp(), input.c4);
        let (oh, _) = conv.out_size(input.h, input.w);
        let taps = tap_offsets(conv, wp, c4);
        crate::pool::for_each(input.n * oh, |row| {
            let (b, oy) = (row / oh, row % oh);
            let src = &input.data[(b * hp + oy * conv.stride) * wp * c4..(b + 1) * hp * wp * c4];
            // SAFETY: row oy of image b lies inside the output, and this task alone writes it.
            unsafe { self.row(conv, int8, (src, wp, c4), &taps, rows.at(b, oy, 0)) };
        });
    }

    /// One output row of `conv` into `out`, from `src`: the padded input (rows of `wp` pixels
    /// of `c4` bytes, the padding holding the zero point) from the row's first tap row on;
    /// `taps` are [`tap_offsets`]`(conv, wp, c4)`.
    ///
    /// # Safety
    /// `out` holds the row's pixels of `conv.cout` channels, and nothing else accesses them.
    pub(crate) unsafe fn row(
        &self,
        conv: &Conv,
        int8: &Int8Conv,
        (src, wp, c4): (&[u8], usize, usize),
        taps: &[usize],
        out: RowOut,
    ) {
        let (k, stride, c) = (conv.k, conv.stride, conv.cout);
        assert_eq!(self.q.len(), k * k * c, "int8 depthwise weights");
        assert!(c4 >= c && taps.len() == k * k, "int8 depthwise row layout");
        let span = conv.dilation * (k - 1) + 1;
        let job = Row {
            src,
            taps,
            pixel_step: stride * c4,
            ow: (wp - span) / stride + 1,
            c,
            weights: &self.q,
            offset: &self.offset,
            multiplier: &int8.multiplier,
            bias: &conv.bias,
            act: conv.act,
        };
        // SAFETY: the caller's contract; `run_row` checks the reads.
        unsafe { run_row(&job, out) };
    }
}

/// The byte offsets of `conv`'s taps from an output pixel's first input byte, on a padded input
/// of `wp` pixels a row and `c4` bytes a pixel.
pub(crate) fn tap_offsets(conv: &Conv, wp: usize, c4: usize) -> Vec<usize> {
    let (k, d) = (conv.k, conv.dilation);
    (0..k * k).map(|t| ((t / k) * d * wp + (t % k) * d) * c4).collect()
}

/// One output row: pixel `x` reads tap `t` at `src[x · pixel_step + taps[t]..]`.
struct Row<'a> {
    src: &'a [u8],
    taps: &'a [usize],
    pixel_step: usize,
    ow: usize,
    c: usize,
    weights: &'a [f32],
    offset: &'a [f32],
    multiplier: &'a [f32],
    bias: &'a [f32],
    act: Act,
}

/// Pixels per tile of the vector kernels: each tap's weight vectors serve four pixels.
#[cfg(target_arch = "x86_64")]
const PX: usize = 4;

/// Runs `job` into `out` on the path the int8 kernels run ([`Isa::in_use`]), or the widest
/// narrower one that takes its channel count.
///
/// # Safety
/// `out` holds the row's `ow` pixels of `c` channels, and nothing else accesses them.
unsafe fn run_row(job: &Row, out: RowOut) {
    // SAFETY: the caller's contract; the path in use is one the CPU has.
    unsafe { run_row_on(Isa::in_use(), job, out) }
}

/// [`run_row`] on the path `isa` (the tests take every path the CPU has).
///
/// # Safety
/// As for [`run_row`], and the CPU has `isa`.
unsafe fn run_row_on(isa: Isa, job: &Row, out: RowOut) {
    let reach = job.taps.iter().max().map_or(0, |t| t + job.c);
    assert!(
        job.ow == 0 || (job.ow - 1) * job.pixel_step + reach <= job.src.len(),
        "int8 depthwise row input bounds"
    );
    assert!(
        job.weights.len() == job.taps.len() * job.c
            && [job.offset.len(), job.multiplier.len(), job.bias.len()] == [job.c; 3],
        "int8 depthwise row operands"
    );
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let wide = matches!(isa, Isa::Avx512Bw | Isa::Avx512Vnni);
        let narrow = wide || matches!(isa, Isa::Avx2 | Isa::AvxVnni);
        if wide && job.c.is_multiple_of(16) && has!("fma") {
            // SAFETY: the path `isa`, which the CPU has, has AVX-512F, and FMA was checked;
            // the reads were checked above, the writes are the caller's contract.
            return unsafe { x86::row_avx512(job, out) };
        }
        if narrow && job.c.is_multiple_of(8) && has!("fma") {
            // SAFETY: as above, with AVX2.
            return unsafe { x86::row_avx2(job, out) };
        }
    }
    // SAFETY: the caller's contract.
    unsafe { row_portable(job, out) }
}

/// The definition in integer arithmetic, any CPU and channel count.
///
/// # Safety
/// As for [`run_row`].
unsafe fn row_portable(job: &Row, out: RowOut) {
    let mut values = vec![0.0f32; job.c];
    for ox in 0..job.ow {
        let px = &job.src[ox * job.pixel_step..];
        for (ch, v) in values.iter_mut().enumerate() {
            let sum: i32 = job
                .taps
                .iter()
                .enumerate()
                .map(|(t, &at)| px[at + ch] as i32 * job.weights[t * job.c + ch] as i32)
                .sum();
            *v = job
                .act
                .apply((sum - job.offset[ch] as i32) as f32 * job.multiplier[ch] + job.bias[ch]);
        }
        // SAFETY: pixel ox of the row, all its channels: the caller's contract.
        unsafe { out.write(ox, 0, &values) };
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::super::kernel::{OutAs, act_of, epilogue_kinds};
    use super::{PX, Row, RowOut};
    use crate::simd::Vector;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU has AVX-512F and FMA, `c` is a multiple of 16, and [`super::run_row`]'s checks
    /// and contract hold.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn row_avx512(job: &Row, out: RowOut) {
        macro_rules! row_as {
            ($act:literal, $codes:literal) => {
                // SAFETY: the caller's contract.
                unsafe { row::<__m512, 4, $act, $codes>(job, OutAs::new(out)) }
            };
        }
        epilogue_kinds!(job.act, out, row_as)
    }

    /// # Safety
    /// The CPU has AVX2 and FMA, `c` is a multiple of 8, and [`super::run_row`]'s checks and
    /// contract hold.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_avx2(job: &Row, out: RowOut) {
        macro_rules! row_as {
            ($act:literal, $codes:literal) => {
                // SAFETY: the caller's contract.
                unsafe { row::<__m256, 2, $act, $codes>(job, OutAs::new(out)) }
            };
        }
        epilogue_kinds!(job.act, out, row_as)
    }

    /// The row in blocks of up to `MAX_V` registers of channels (4 of the 32 512-bit registers'
    /// worth, 2 of the 16 256-bit ones), the rest in smaller blocks.
    ///
    /// # Safety
    /// The CPU has `F`'s instructions and FMA, `c` is a multiple of `F::LANES`, and
    /// [`super::run_row`]'s checks and contract hold.
    #[inline(always)]
    unsafe fn row<F: Vector, const MAX_V: usize, const ACT: u8, const CODES: bool>(job: &Row, out: OutAs<CODES>) {
        let mut c0 = 0;
        // SAFETY: the caller's contract; blocks of whole vectors inside c.
        unsafe {
            while c0 < job.c {
                // Tested from the widest down, so that the blocks wider than MAX_V are not
                // compiled in.
                let vectors = ((job.c - c0) / F::LANES).min(MAX_V);
                c0 += if vectors >= 4 {
                    block::<F, 4, ACT, CODES>(job, c0, out)
                } else if vectors == 3 {
                    block::<F, 3, ACT, CODES>(job, c0, out)
                } else if vectors == 2 {
                    block::<F, 2, ACT, CODES>(job, c0, out)
                } else {
                    block::<F, 1, ACT, CODES>(job, c0, out)
                };
            }
        }
    }

    /// Channels `c0..c0 + V·LANES` of the whole row, in tiles of [`PX`] pixels and then one by
    /// one; returns how many channels. The activation (`ACT`, [`act_of`]) and the kind of
    /// destination are fixed at compile time: with a branch on them per vector the tile's
    /// accumulators went through the stack.
    ///
    /// # Safety
    /// As for the row functions, with the channels inside `c`.
    #[inline(always)]
    unsafe fn block<F: Vector, const V: usize, const ACT: u8, const CODES: bool>(
        job: &Row,
        c0: usize,
        out: OutAs<CODES>,
    ) -> usize {
        let mut ox = 0;
        // SAFETY: the caller's contract, for pixels inside the row.
        unsafe {
            while ox + PX <= job.ow {
                tile::<F, V, PX, ACT, CODES>(job, (ox, c0), out);
                ox += PX;
            }
            while ox < job.ow {
                tile::<F, V, 1, ACT, CODES>(job, (ox, c0), out);
                ox += 1;
            }
        }
        V * F::LANES
    }

    /// Channels `c0..c0 + V·LANES` of pixels `ox0..ox0 + P`: each tap's weight vectors loaded
    /// once for the P pixels, the codes converted to floats in the multiply-adds (exact sums:
    /// see the module's comment), then the epilogue on the registers.
    ///
    /// # Safety
    /// As for [`block`], with the pixels inside the row.
    #[inline(always)]
    unsafe fn tile<F: Vector, const V: usize, const P: usize, const ACT: u8, const CODES: bool>(
        job: &Row,
        (ox0, c0): (usize, usize),
        out: OutAs<CODES>,
    ) {
        let (c, lanes) = (job.c, F::LANES);
        // SAFETY: every read lies inside the row's input (checked by run_row) and the
        // operands (c channels each); the writes are the caller's.
        unsafe {
            let src = job.src.as_ptr().add(ox0 * job.pixel_step + c0);
            let mut acc = [[F::zero(); V]; P];
            for (t, &at) in job.taps.iter().enumerate() {
                let mut wt = [F::zero(); V];
                for (v, wt) in wt.iter_mut().enumerate() {
                    *wt = F::load(job.weights.as_ptr().add(t * c + c0 + lanes * v));
                }
                for (p, acc) in acc.iter_mut().enumerate() {
                    let s = src.add(p * job.pixel_step + at);
                    for (v, a) in acc.iter_mut().enumerate() {
                        *a = F::fmadd(F::load_codes(s.add(lanes * v)), wt[v], *a);
                    }
                }
            }
            for v in 0..V {
                let ch = c0 + lanes * v;
                let offset = F::load(job.offset.as_ptr().add(ch));
                let multiplier = F::load(job.multiplier.as_ptr().add(ch));
                let bias = F::load(job.bias.as_ptr().add(ch));
                for (p, acc) in acc.iter().enumerate() {
                    // (sum - offset) is exact; then the multiply and the add rounded apart, as
                    // the scalar epilogue does.
                    let y = F::add(F::mul(F::sub(acc[v], offset), multiplier), bias).activate(act_of(ACT));
                    out.store_vector(ox0 + p, ch, y);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::log_cpu;
    use super::super::{ActQuant, CodeMap, Emit};
    use crate::conv::tests::lcg;
    use crate::conv::{Act, Conv, WinogradPolicy};
    use crate::tensor::Feat;

    fn depthwise(c: usize, (k, stride, d, pad): (usize, usize, usize, usize), act: Act, seed: u64) -> Conv {
        let (w, bias) = (lcg(c * k * k, seed), lcg(c, seed + 1));
        Conv::new(
            &w,
            Some(&bias),
            (c, c, k),
            c,
            stride,
            d,
            pad,
            None,
            act,
            WinogradPolicy::Off,
        )
    }

    /// On every path this CPU runs (not only the one in use), a 3x3 row gives the integer
    /// definition's values bit for bit ([`super::row_portable`]), f32 and codes: codes and
    /// weights at both ends of their ranges, strides 1 and 2, dilations 1 to 20, part tiles
    /// of pixels, channel counts of 1 to 20 vectors of 16 and of 8.
    #[test]
    fn int8_depthwise_rows_are_the_integer_definition() {
        use super::super::kernel::RowOut;
        use super::super::kernel::tests::bytes;
        log_cpu();
        let paths = super::super::Isa::available();
        for &(c, stride, d, ow) in &[
            (64usize, 1usize, 1usize, 43usize),
            (80, 1, 2, 90),
            (48, 2, 1, 37),
            (16, 1, 4, 5),
            (32, 2, 2, 30),
            (8, 1, 1, 11),
            (16, 1, 19, 5),
            (24, 1, 20, 3),
            (320, 1, 1, 2),
        ] {
            let c4 = c.next_multiple_of(4);
            let wp = (ow - 1) * stride + 2 * d + 1;
            let rows = 2 * d + 1;
            let src: Vec<u8> = bytes(rows * wp * c4, c as u64)
                .into_iter()
                .enumerate()
                .map(|(i, b)| [255, 0].get(i % 7).copied().unwrap_or(b))
                .collect();
            let q: Vec<i8> = bytes(9 * c, 7 + c as u64)
                .into_iter()
                .enumerate()
                .map(|(i, b)| [127, -127].get(i % 5).copied().unwrap_or((b as i32 % 255 - 127) as i8))
                .collect();
            let tap_offsets: Vec<i32> = q.iter().map(|&w| 3 * w as i32).collect();
            let weights = super::DepthwiseWeights::new(&q, &tap_offsets, c);
            let taps: Vec<usize> = (0..9).map(|t| ((t / 3) * d * wp + (t % 3) * d) * c4).collect();
            let multiplier: Vec<f32> = (0..c).map(|i| 1e-4 * (1.0 + i as f32 / 7.0)).collect();
            let bias: Vec<f32> = (0..c).map(|i| (i as f32 - 20.0) / 9.0).collect();
            for act in [Act::Relu6, Act::None] {
                let job = super::Row {
                    src: &src,
                    taps: &taps,
                    pixel_step: stride * c4,
                    ow,
                    c,
                    weights: &weights.q,
                    offset: &weights.offset,
                    multiplier: &multiplier,
                    bias: &bias,
                    act,
                };
                let mut want = vec![0.0f32; ow * c];
                let out = |v: &mut Vec<f32>| RowOut::F32 {
                    ptr: v.as_mut_ptr(),
                    pixel: c,
                };
                // SAFETY: the destination holds the row's ow pixels of c channels.
                unsafe { super::row_portable(&job, out(&mut want)) };
                let codes_of = |v: &mut Vec<u8>| RowOut::Codes {
                    ptr: v.as_mut_ptr(),
                    pixel: c,
                    quant: ActQuant::from_range(-1.0, 6.0),
                };
                let mut want_codes = vec![0u8; ow * c];
                // SAFETY: as above.
                unsafe { super::row_portable(&job, codes_of(&mut want_codes)) };
                for &isa in &paths {
                    let case = format!("{c} ch s{stride} d{d} {ow} px {act:?} on {isa:?}");
                    let mut got = vec![f32::NAN; ow * c];
                    // SAFETY: as above, on a path the CPU has.
                    unsafe { super::run_row_on(isa, &job, out(&mut got)) };
                    let differ = got
                        .iter()
                        .zip(&want)
                        .filter(|(a, b)| a.to_bits() != b.to_bits())
                        .count();
                    assert_eq!(differ, 0, "{case}: values differ from the integer definition");
                    let mut got_codes = vec![7u8; ow * c];
                    // SAFETY: as above, on a path the CPU has.
                    unsafe { super::run_row_on(isa, &job, codes_of(&mut got_codes)) };
                    assert_eq!(got_codes, want_codes, "{case}: codes");
                }
            }
        }
    }

    /// The int8 depthwise convolution equals the f32 one on the dequantised input and weights in
    /// f64 (the QDQ graph's meaning) up to the epilogue's rounding, and stays within
    /// quantisation error of the f32 convolution; asked for codes, it writes the bytes its f32
    /// output quantises to. Channel counts that take the 512-bit, the 256-bit and the portable
    /// paths (multiples of 64 and 16, of 8 only, neither), strides, dilations, paddings, part
    /// tiles of pixels, a batch of 2, codes at both ends of the range.
    #[test]
    fn int8_depthwise_is_the_dequantised_convolution() {
        log_cpu();
        for &(c, k, stride, d, pad, act, (h, w)) in &[
            (64, 3, 1, 1, 1, Act::Relu6, (9, 11)),
            (96, 3, 2, 1, 1, Act::Relu6, (10, 13)),
            (48, 3, 1, 2, 2, Act::None, (7, 9)),
            (24, 3, 1, 4, 4, Act::Relu, (6, 5)),
            (40, 3, 2, 2, 0, Act::Relu6, (12, 11)),
            (13, 3, 1, 1, 1, Act::Relu6, (5, 7)),
            (16, 5, 1, 1, 2, Act::None, (8, 6)),
            (8, 3, 1, 1, 1, Act::Relu, (3, 2)),
        ] {
            let n = 2;
            let case = format!("{c} ch k{k} s{stride} d{d} pad{pad} {h}x{w}");
            let conv = depthwise(c, (k, stride, d, pad), act, 17 + c as u64);
            let lo = -0.5f32;
            let x = Feat::new(
                n,
                h,
                w,
                c,
                lcg(n * h * w * c, 3 + c as u64)
                    .iter()
                    .map(|v| (v * 1.2 + 0.5) * (1.5 - lo) + lo)
                    .collect(),
            );
            let aq = ActQuant::from_range(lo, 1.5);
            let mut q = conv.clone();
            q.quantize(aq, false);
            let int8 = q.int8.as_deref().unwrap();
            let got = q.forward(&x);
            let taps = k * k;
            let wq = int8.weights_oihw(c, 1, taps);
            let (oh, ow) = conv.out_size(h, w);
            let mut want = Vec::with_capacity(got.data.len());
            for b in 0..n {
                for oy in 0..oh {
                    for ox in 0..ow {
                        for ch in 0..c {
                            let mut s = 0.0f64;
                            for t in 0..taps {
                                let (iy, ix) = conv.source(oy, ox, t);
                                if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                                    continue;
                                }
                                let v = x.data[((b * h + iy as usize) * w + ix as usize) * c + ch];
                                let xq = (aq.quantize(v) as f64 - aq.zero_point as f64) * aq.scale as f64;
                                s += xq * wq[ch * taps + t] as f64 * int8.weight_scale[ch] as f64;
                            }
                            want.push(act.apply((s + conv.bias[ch] as f64) as f32) as f64);
                        }
                    }
                }
            }
            let a = memseg_nn::compare::agreement(&got.data, &want);
            assert!(a.relative < 1e-6, "{case}: {a:?}");
            // Against f32 on the input clamped to the range (past it, the codes saturate).
            let mut clamped = x.clone();
            clamped.data.iter_mut().for_each(|v| *v = v.clamp(lo, 1.5));
            let exact: Vec<f64> = conv.forward(&clamped).data.iter().map(|&v| v as f64).collect();
            let e = memseg_nn::compare::agreement(&got.data, &exact);
            assert!(e.relative < 0.02, "{case}: int8 against f32 {e:?}");
            // Codes for a next layer with its own range and padding.
            let next = ActQuant::from_range(0.0, 1.0);
            let codes = int8
                .run(&q, &CodeMap::quantize(&x, aq, pad), Emit::Codes { quant: next, pad: 1 })
                .into_codes();
            assert_eq!(codes, CodeMap::quantize(&got, next, 1), "{case}: codes");
        }
    }
}
