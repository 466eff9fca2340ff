//! Post-training int8 quantisation of the dense convolutions: weights symmetric per output
//! channel, each convolution's input asymmetric u8 per tensor from a calibrated range, s32
//! sums, and the output dequantised in the epilogue with the bias and the activation (the
//! operators between convolutions stay f32). This is what an ONNX QDQ graph of
//! QuantizeLinear → DequantizeLinear → Conv means, computed with integer products.

mod calibrate;
mod depthwise;
mod isa;
pub(crate) mod kernel;
mod lanes;
mod winograd;

pub use calibrate::Calibration;
pub(crate) use calibrate::Recorder;
pub use isa::Isa;

use crate::conv::Conv;
use crate::tensor::Feat;
use depthwise::DepthwiseWeights;
pub(crate) use depthwise::tap_offsets as depthwise_tap_offsets;
pub(crate) use kernel::RowOut;
use kernel::{NR, PackedWeights, RowJob, Tap, Taps};
pub(crate) use winograd::Int8Winograd;
use winograd::{Epilogue, QuantizedMap};

/// Largest weight magnitude after quantisation: 7 bits, so that the AVX2 kernel's saturating
/// s16 pair sums are exact (see [`kernel`]).
pub const WEIGHT_MAX: i32 = 63;
/// Largest depthwise weight magnitude after quantisation: the depthwise kernel's sums are exact
/// in f32 at 8 bits ([`depthwise`]).
pub const DEPTHWISE_WEIGHT_MAX: i32 = 127;

/// An activation's u8 quantisation: `q = clamp(round_half_even(x · (1 / scale)) + zero_point, 0,
/// 255)`, `x ≈ (q - zero_point) * scale` (ONNX QuantizeLinear / DequantizeLinear, whose
/// `x / scale` is taken as a multiply by the reciprocal, rounded once: a vector division per 16
/// codes made MobileNetV2's int8 forward about 5% slower. The two differ by one code only where
/// `x / scale` lies within an ulp of a half-integer.) `inv_scale` is derived from `scale` once,
/// in [`ActQuant::new`]; set both through it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActQuant {
    pub scale: f32,
    pub zero_point: u8,
    inv_scale: f32,
}

impl ActQuant {
    /// The quantisation of the range `[min, max]`, widened to hold 0 so that zero (the padding)
    /// is represented exactly.
    pub fn from_range(min: f32, max: f32) -> Self {
        let (lo, hi) = (min.min(0.0), max.max(0.0));
        let scale = if hi > lo && (hi - lo).is_finite() {
            (hi - lo) / 255.0
        } else {
            1.0
        };
        let zero_point = (-lo / scale).round_ties_even().clamp(0.0, 255.0) as u8;
        Self::new(scale, zero_point)
    }

    pub const fn new(scale: f32, zero_point: u8) -> Self {
        Self {
            scale,
            zero_point,
            inv_scale: 1.0 / scale,
        }
    }

    /// 1 / scale, what the codes are computed with.
    #[inline(always)]
    pub fn inv_scale(self) -> f32 {
        self.inv_scale
    }

    #[inline(always)]
    pub fn quantize(self, x: f32) -> u8 {
        ((x * self.inv_scale).round_ties_even() + self.zero_point as f32).clamp(0.0, 255.0) as u8
    }
}

/// `src`'s pixels of `c` channels quantised into `dst`'s pixels of `c4 >= c` (the rest of
/// each `dst` pixel is left as it is). Where `c` is a multiple of four the pixels are contiguous
/// on both sides and the whole run takes the vector path; otherwise (the 3-channel stems) the
/// run is quantised contiguously first and then spread into the wider pixels.
pub(crate) fn quantize_pixels(dst: &mut [u8], src: &[f32], c: usize, q: ActQuant) {
    let c4 = c.next_multiple_of(4);
    if c == c4 {
        let n = src.len().min(dst.len());
        quantize_run(&mut dst[..n], &src[..n], q);
        return;
    }
    let mut packed = vec![0u8; src.len()];
    quantize_run(&mut packed, src, q);
    for (px, s) in dst.chunks_exact_mut(c4).zip(packed.chunks_exact(c)) {
        px[..c].copy_from_slice(s);
    }
}

/// An activation map as the u8 codes of one quantisation, the form the int8 kernels read and
/// that an int8 layer can write for the next: NHWC, `c4` bytes a pixel (`c` rounded up to a
/// multiple of four), with `pad` pixels of zero point (the value 0) around each image.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CodeMap {
    pub(crate) data: Vec<u8>,
    pub(crate) n: usize,
    /// The map's own size, without the padding.
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) c: usize,
    pub(crate) c4: usize,
    pub(crate) pad: usize,
    pub(crate) quant: ActQuant,
}

impl CodeMap {
    /// The map's shape, with no bytes yet.
    fn shape((n, h, w, c): (usize, usize, usize, usize), pad: usize, quant: ActQuant) -> Self {
        Self {
            data: Vec::new(),
            n,
            h,
            w,
            c,
            c4: c.next_multiple_of(4),
            pad,
            quant,
        }
    }

    /// `x` quantised. Each padded row is filled and quantised by one task while it is in
    /// cache (the map is not filled with the zero point first).
    pub(crate) fn quantize(x: &Feat, quant: ActQuant, pad: usize) -> Self {
        let mut m = Self::shape((x.n, x.h, x.w, x.c), pad, quant);
        let (len, hp, wp, c4) = (m.len(), m.hp(), m.wp(), m.c4);
        m.data = Vec::with_capacity(len);
        let zero = std::mem::MaybeUninit::new(quant.zero_point);
        crate::pool::chunks_mut(&mut m.data.spare_capacity_mut()[..len], wp * c4, |row, dst| {
            dst.fill(zero);
            // SAFETY: every byte of the row was just written.
            let dst = unsafe { &mut *(dst as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
            let (b, y) = (row / hp, row % hp);
            if y < pad || y >= pad + x.h {
                return;
            }
            let src = &x.data[(b * x.h + y - pad) * x.w * x.c..][..x.w * x.c];
            quantize_pixels(&mut dst[pad * c4..], src, x.c, quant);
        });
        // SAFETY: every row of the len bytes was filled above.
        unsafe { m.data.set_len(len) };
        m
    }

    /// Rows with the padding.
    pub(crate) fn hp(&self) -> usize {
        self.h + 2 * self.pad
    }

    /// Pixels a row with the padding.
    pub(crate) fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }

    /// The bytes of the map with the padding.
    fn len(&self) -> usize {
        self.n * self.hp() * self.wp() * self.c4
    }

    /// The values the codes stand for, without the padding (for tests).
    #[cfg(test)]
    pub(crate) fn dequantize(&self) -> Feat {
        let q = self.quant;
        let (hp, wp) = (self.hp(), self.wp());
        let mut out = Vec::with_capacity(self.n * self.h * self.w * self.c);
        for b in 0..self.n {
            for y in 0..self.h {
                for x in 0..self.w {
                    let px = ((b * hp + y + self.pad) * wp + x + self.pad) * self.c4;
                    out.extend(
                        self.data[px..px + self.c]
                            .iter()
                            .map(|&v| (v as f32 - q.zero_point as f32) * q.scale),
                    );
                }
            }
        }
        Feat::new(self.n, self.h, self.w, self.c, out)
    }
}

/// An int8 convolution's output codes while its kernels write them: the padding (the rows and
/// columns around each image, and the channels from `c` up to `c4`) holds the zero point, and
/// the kernels write every other byte through [`Self::rows`] before [`Self::finish`]. Filling
/// the whole map with the zero point first (one thread, before the kernels) took 2% of
/// MobileNetV2's int8 forward.
pub(crate) struct CodesUnderway {
    /// `map.data` has the map's length as capacity, and no length until finished.
    map: CodeMap,
}

impl CodesUnderway {
    pub(crate) fn new(dims: (usize, usize, usize, usize), pad: usize, quant: ActQuant) -> Self {
        let mut map = CodeMap::shape(dims, pad, quant);
        let (len, hp, wp, c4, (h, w, c)) = (map.len(), map.hp(), map.wp(), map.c4, (map.h, map.w, map.c));
        map.data = Vec::with_capacity(len);
        let zero = std::mem::MaybeUninit::new(quant.zero_point);
        let spare = &mut map.data.spare_capacity_mut()[..len];
        for (y, row) in spare.chunks_exact_mut(wp * c4).enumerate() {
            if y % hp < pad || y % hp >= pad + h {
                row.fill(zero);
                continue;
            }
            row[..pad * c4].fill(zero);
            row[(pad + w) * c4..].fill(zero);
            if c4 > c {
                for px in row[pad * c4..(pad + w) * c4].chunks_exact_mut(c4) {
                    px[c..].fill(zero);
                }
            }
        }
        Self { map }
    }

    /// Where the map's own rows go: pixel `(b, y, x)` at `b·image + y·row + x` pixels from
    /// the first one inside the padding.
    pub(crate) fn rows(&mut self) -> OutRows {
        let m = &mut self.map;
        let (hp, wp, c4, pad) = (m.hp(), m.wp(), m.c4, m.pad);
        let first = (pad * wp + pad) * c4;
        // SAFETY: the first pixel inside the padding lies in the allocation (or is its end,
        // for an empty map, which nothing writes).
        let ptr = unsafe { m.data.as_mut_ptr().add(first.min(m.data.capacity())) };
        OutRows {
            first: RowOut::Codes {
                ptr,
                pixel: c4,
                quant: m.quant,
            },
            row: wp,
            image: hp * wp,
        }
    }

    /// The map, once written.
    ///
    /// # Safety
    /// The kernels wrote channels `0..c` of every pixel inside the padding through
    /// [`Self::rows`].
    pub(crate) unsafe fn finish(mut self) -> CodeMap {
        let len = self.map.len();
        // SAFETY: the padding was filled in `new`, the rest by the kernels (the caller's
        // contract), within the capacity `new` reserved.
        unsafe { self.map.data.set_len(len) };
        self.map
    }
}

/// The output rows of a convolution: row `(b, y)` starts `b·image + y·row` pixels after
/// `first`.
#[derive(Clone, Copy)]
pub(crate) struct OutRows {
    pub(crate) first: RowOut,
    pub(crate) row: usize,
    pub(crate) image: usize,
}

impl OutRows {
    /// Pixel `x` of row `y` of image `b`.
    ///
    /// # Safety
    /// The pixel lies inside the output.
    pub(crate) unsafe fn at(self, b: usize, y: usize, x: usize) -> RowOut {
        // SAFETY: the caller's contract.
        unsafe { self.first.skip(b * self.image + y * self.row + x) }
    }
}

/// What an int8 convolution writes: f32 values, or the u8 codes (in `quant`, with `pad` pixels of
/// padding) that the next int8 layer reads.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Emit {
    F32,
    Codes { quant: ActQuant, pad: usize },
}

/// An int8 convolution's output, as [`Emit`] asked.
pub(crate) enum Produced {
    F32(Feat),
    Codes(CodeMap),
}

impl Produced {
    /// The f32 output ([`Emit::F32`]).
    pub(crate) fn into_f32(self) -> Feat {
        match self {
            Produced::F32(y) => y,
            Produced::Codes(_) => panic!("an int8 convolution asked for f32 wrote codes"),
        }
    }

    /// The codes ([`Emit::Codes`]).
    pub(crate) fn into_codes(self) -> CodeMap {
        match self {
            Produced::Codes(c) => c,
            Produced::F32(_) => panic!("an int8 convolution asked for codes wrote f32"),
        }
    }
}

/// `dst[i] = q.quantize(src[i])`, sixteen at a time on AVX-512 and eight on AVX2 (the same
/// division, rounding half to even, and clamp, so the same bytes as [`ActQuant::quantize`], NaN
/// giving 0 included).
pub(crate) fn quantize_run(dst: &mut [u8], src: &[f32], q: ActQuant) {
    assert_eq!(dst.len(), src.len(), "quantize_run lengths");
    #[cfg(target_arch = "x86_64")]
    let done = if memseg_nn::simd::FloatIsa::avx512() {
        // SAFETY: the float path in use, which the CPU has, is AVX-512 (with AVX2).
        unsafe {
            let done = quantize_run_avx512(dst, src, q);
            done + quantize_run_avx2(&mut dst[done..], &src[done..], q)
        }
    } else if memseg_nn::simd::FloatIsa::avx2() {
        // SAFETY: the float path in use, which the CPU has, has AVX2.
        unsafe { quantize_run_avx2(dst, src, q) }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    for (d, &v) in dst[done..].iter_mut().zip(&src[done..]) {
        *d = q.quantize(v);
    }
}

/// The whole vectors of [`quantize_run`] on `V` ([`crate::simd::Vector::store_codes`]);
/// returns how many values it wrote.
///
/// # Safety
/// The CPU has `V`'s instructions.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn quantize_run_vector<V: crate::simd::Vector>(dst: &mut [u8], src: &[f32], q: ActQuant) -> usize {
    // SAFETY: the caller's contract.
    unsafe { scaled_codes_vector::<V>(dst, src, q.inv_scale, q.zero_point) }
}

/// `dst[i] = clamp(round_half_even(src[i] · factor) + zero_point, 0, 255)` for the values of
/// `src` in whole vectors, four at a time where four remain (packed together,
/// [`crate::simd::Vector::store_rounded_codes_4`]); returns how many it wrote. The input
/// quantisation (`factor` = 1 / scale) and the memory read's query codes (127 / ‖x‖) share it.
///
/// # Safety
/// The CPU has `V`'s instructions.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn scaled_codes_vector<V: crate::simd::Vector>(
    dst: &mut [u8],
    src: &[f32],
    factor: f32,
    zero_point: u8,
) -> usize {
    let n = src.len().min(dst.len());
    let (four, whole) = (n / (4 * V::LANES) * 4 * V::LANES, n / V::LANES * V::LANES);
    // SAFETY: the caller's contract; every access lies inside the first `whole` values of both.
    // (No closures: they would not inherit the caller's target features.)
    unsafe {
        let (f, zero_point) = (V::splat(factor), V::splat(zero_point as f32));
        let (d, s) = (dst.as_mut_ptr(), src.as_ptr());
        for i in (0..four).step_by(4 * V::LANES) {
            let mut v = [V::zero(); 4];
            for (k, v) in v.iter_mut().enumerate() {
                *v = V::mul(V::load(s.add(i + k * V::LANES)), f);
            }
            V::store_rounded_codes_4(v, d.add(i), zero_point);
        }
        for i in (four..whole).step_by(V::LANES) {
            V::mul(V::load(s.add(i)), f).store_rounded_codes(d.add(i), zero_point);
        }
    }
    whole
}

/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantize_run_avx2(dst: &mut [u8], src: &[f32], q: ActQuant) -> usize {
    // SAFETY: the CPU has AVX2.
    unsafe { quantize_run_vector::<std::arch::x86_64::__m256>(dst, src, q) }
}

/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn quantize_run_avx512(dst: &mut [u8], src: &[f32], q: ActQuant) -> usize {
    // SAFETY: the CPU has AVX-512F.
    unsafe { quantize_run_vector::<std::arch::x86_64::__m512>(dst, src, q) }
}

/// Which taps each output of a direct int8 convolution keeps ([`Int8Conv::kept_taps`]).
struct KeptTaps {
    /// Runs of output columns `x0..x1` whose outputs keep the same kernel columns.
    segments: Vec<(usize, usize)>,
    /// Per output row: its set of kernel rows, an index into `subsets`.
    row_kind: Vec<usize>,
    /// Per set of kernel rows, per segment: the taps kept and their zero-point shares.
    subsets: Vec<Vec<(Vec<Tap>, Vec<i32>)>>,
}

/// The quantised weights, in the form the convolution's kernel reads.
#[derive(Clone, Debug)]
enum Int8Weights {
    /// For the direct kernel ([`kernel`]).
    Direct(PackedWeights),
    /// Stride-1 3x3 convolutions wide enough ([`Int8Winograd::takes`]): in the Winograd domain.
    Winograd(Int8Winograd),
    /// Depthwise convolutions ([`depthwise`]).
    Depthwise(DepthwiseWeights),
}

/// The int8 form of one dense convolution (its geometry, bias and activation stay on [`Conv`]).
#[derive(Clone, Debug)]
pub struct Int8Conv {
    pub input: ActQuant,
    /// Per output channel: weight ≈ q * weight_scale.
    pub weight_scale: Vec<f32>,
    weights: Int8Weights,
    /// Per output channel: `input.scale * weight_scale`.
    multiplier: Vec<f32>,
    /// Per kernel position and output channel (`[tap][cout]`): `zero_point * Σ q` over the
    /// inputs, the zero point's share of the s32 sum at that tap.
    tap_offsets: Vec<i32>,
}

/// Weights `[tap][cin][cout]` quantised symmetrically per output channel into
/// [-`weight_max`, `weight_max`] for inputs in `input`: the codes `[cout][tap][cin]`, each
/// output's scale, and the zero point's share of each output's sum per tap (`[tap][cout]`).
fn quantize_weights(
    weight: &[f32],
    (taps, cin, cout): (usize, usize, usize),
    input: ActQuant,
    weight_max: i32,
) -> (Vec<i8>, Vec<f32>, Vec<i32>) {
    assert_eq!(weight.len(), taps * cin * cout, "int8 conv weight size");
    assert!((1..=127).contains(&weight_max), "int8 weight range");
    let mut q = vec![0i8; cout * taps * cin];
    let mut weight_scale = vec![0.0f32; cout];
    let mut tap_offsets = vec![0i32; taps * cout];
    for co in 0..cout {
        let at = |t: usize, ci: usize| weight[(t * cin + ci) * cout + co];
        let max = (0..taps * cin)
            .map(|i| at(i / cin, i % cin).abs())
            .fold(0.0f32, f32::max);
        let s = if max > 0.0 { max / weight_max as f32 } else { 1.0 };
        weight_scale[co] = s;
        for t in 0..taps {
            let mut sum = 0i32;
            for ci in 0..cin {
                let v = (at(t, ci) / s)
                    .round_ties_even()
                    .clamp(-weight_max as f32, weight_max as f32) as i8;
                q[(co * taps + t) * cin + ci] = v;
                sum += v as i32;
            }
            tap_offsets[t * cout + co] = sum * input.zero_point as i32;
        }
    }
    (q, weight_scale, tap_offsets)
}

impl Int8Conv {
    /// Quantises `weight` (`[tap][cin][cout]`, the folded f32 weights of [`Conv`]) for inputs in
    /// `input`'s quantisation; `winograd`: a stride-1 3x3 convolution that runs as int8
    /// Winograd (see [`Int8Winograd::takes`]).
    pub(crate) fn new(weight: &[f32], taps: usize, cin: usize, cout: usize, input: ActQuant, winograd: bool) -> Self {
        Self::with_weight_max(weight, (taps, cin, cout), input, winograd, WEIGHT_MAX)
    }

    /// [`Int8Conv::new`] with weights in [-`weight_max`, `weight_max`]: above [`WEIGHT_MAX`]
    /// only where the input codes stay below 128, so that the AVX2 kernel's pair sums
    /// (2 x 127 x 127 = 32258) still fit an s16.
    pub(crate) fn with_weight_max(
        weight: &[f32],
        (taps, cin, cout): (usize, usize, usize),
        input: ActQuant,
        winograd: bool,
        weight_max: i32,
    ) -> Self {
        let (q, weight_scale, tap_offsets) = quantize_weights(weight, (taps, cin, cout), input, weight_max);
        Self {
            input,
            multiplier: weight_scale.iter().map(|s| s * input.scale).collect(),
            weights: if winograd {
                assert!(
                    taps == 9 && Int8Winograd::takes(cin),
                    "int8 Winograd needs a 3x3 convolution"
                );
                Int8Weights::Winograd(Int8Winograd::new(&q, cin, cout))
            } else {
                Int8Weights::Direct(PackedWeights::new(&q, cout, taps, cin))
            },
            weight_scale,
            tap_offsets,
        }
    }

    /// Quantises the weights of a depthwise convolution (`[tap][c]`, the folded f32 weights of
    /// [`Conv`]) for inputs in `input`'s quantisation: per channel, symmetric, in
    /// [-[`DEPTHWISE_WEIGHT_MAX`], [`DEPTHWISE_WEIGHT_MAX`]].
    pub(crate) fn new_depthwise(weight: &[f32], taps: usize, c: usize, input: ActQuant) -> Self {
        // `[tap][c]` is the dense layout `[tap][cin][cout]` with one input per output.
        let (q, weight_scale, tap_offsets) = quantize_weights(weight, (taps, 1, c), input, DEPTHWISE_WEIGHT_MAX);
        // `q` is `[c][tap]`; the depthwise kernel reads `[tap][c]`.
        let q: Vec<i8> = (0..taps * c).map(|i| q[(i % c) * taps + i / c]).collect();
        Self {
            input,
            multiplier: weight_scale.iter().map(|s| s * input.scale).collect(),
            weights: Int8Weights::Depthwise(DepthwiseWeights::new(&q, &tap_offsets, c)),
            weight_scale,
            tap_offsets,
        }
    }

    /// A 1x1 layer's operands on the direct kernel: the packed weights, the zero point's share
    /// of each output's sum, and each output's multiplier.
    pub(crate) fn pointwise_parts(&self) -> (&PackedWeights, &[i32], &[f32]) {
        let Int8Weights::Direct(packed) = &self.weights else {
            panic!("a pointwise int8 layer on the direct kernel");
        };
        (packed, &self.tap_offsets, &self.multiplier)
    }

    /// The 1x1 layer `conv` (stride 1, no padding) on the pixels of `codes` (`c4` bytes each, in
    /// this layer's input quantisation) into `out`, pixel for pixel: the direct kernel's values.
    ///
    /// # Safety
    /// `out` holds that many pixels of `conv.cout` channels, and nothing else accesses them.
    pub(crate) unsafe fn pointwise_pixels(&self, conv: &Conv, codes: &[u8], c4: usize, out: RowOut) {
        assert!(
            conv.k == 1 && conv.stride == 1 && conv.pad == 0 && !conv.depthwise,
            "int8 pointwise pixels need a 1x1 layer"
        );
        let (packed, offset, multiplier) = self.pointwise_parts();
        assert!(
            c4 >= packed.groups * 4 && codes.len().is_multiple_of(c4),
            "int8 pointwise pixels"
        );
        if codes.is_empty() {
            return;
        }
        let job = RowJob {
            a: codes,
            pixel_step: c4,
            ow: codes.len() / c4,
            taps: &[Tap { input: 0, weights: 0 }],
            groups: packed.groups,
            weights: packed,
            blocks: 0..conv.cout.div_ceil(NR),
            cout: conv.cout,
            offset,
            multiplier,
            bias: &conv.bias,
            act: conv.act,
        };
        // SAFETY: the caller's contract; `run_row` checks the reads.
        unsafe { kernel::run_row(&job, out) };
    }

    /// One output row of the depthwise layer `conv` into `out`, from `src`: its padded input
    /// (rows of `wp` pixels of `c4` bytes, the padding holding the zero point) from the row's
    /// first tap row on; `taps` from [`depthwise_tap_offsets`]`(conv, wp, c4)`.
    ///
    /// # Safety
    /// `out` holds the row's pixels of `conv.cout` channels, and nothing else accesses them.
    pub(crate) unsafe fn depthwise_row(&self, conv: &Conv, src: (&[u8], usize, usize), taps: &[usize], out: RowOut) {
        let Int8Weights::Depthwise(d) = &self.weights else {
            panic!("a depthwise row of a layer that is not depthwise");
        };
        // SAFETY: the caller's contract.
        unsafe { d.row(conv, self, src, taps, out) };
    }

    /// Whether the convolution runs as int8 Winograd.
    pub fn is_winograd(&self) -> bool {
        matches!(self.weights, Int8Weights::Winograd(_))
    }

    /// The quantised weights in PyTorch's layout `[cout][cin][ky][kx]` (for the QDQ export; `cin`
    /// is 1 for a depthwise convolution).
    pub fn weights_oihw(&self, cout: usize, cin: usize, taps: usize) -> Vec<i8> {
        let p = match &self.weights {
            Int8Weights::Direct(p) => p,
            Int8Weights::Winograd(w) => return w.weights_oihw(),
            Int8Weights::Depthwise(d) => {
                assert_eq!(cin, 1, "a depthwise convolution's weights have one input each");
                return d.weights_oihw(cout, taps);
            }
        };
        let mut w = vec![0i8; cout * cin * taps];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..taps {
                    let at = (co / NR) * p.block_len + ((t * p.groups + ci / 4) * NR + co % NR) * 4 + ci % 4;
                    w[(co * cin + ci) * taps + t] = p.data[at];
                }
            }
        }
        w
    }

    /// The taps each output of the direct kernel keeps: those that read the `h` x `w` input
    /// rather than only its padding (on the ASPP's dilated convolutions of a 1/16 map, up to
    /// half of them are not), with the zero point's share of the sum taken over the taps kept,
    /// so that the sums are those over every tap exactly.
    fn kept_taps(&self, conv: &Conv, taps: &Taps, (h, w): (usize, usize), (oh, ow): (usize, usize)) -> KeptTaps {
        let (k, d, pad, stride, cout) = (conv.k, conv.dilation, conv.pad, conv.stride, conv.cout);
        // Bit t: kernel row (or column) t of output o reads the input of length `len`.
        let mask = |o: usize, len: usize| {
            (0..k)
                .filter(|&t| (pad..pad + len).contains(&(o * stride + t * d)))
                .fold(0u64, |m, t| m | 1 << t)
        };
        let every = (1u64 << k) - 1;
        // Runs of output columns with one set of kernel columns inside (merged taps: all).
        let mut segments: Vec<(usize, usize)> = Vec::new();
        let mut cols: Vec<u64> = Vec::new();
        for ox in 0..ow {
            let m = if taps.merged() { every } else { mask(ox, w) };
            match (segments.last_mut(), cols.last()) {
                (Some((_, end)), Some(&last)) if last == m => *end = ox + 1,
                _ => {
                    segments.push((ox, ox + 1));
                    cols.push(m);
                }
            }
        }
        // The distinct sets of kernel rows over the output rows, and each row's.
        let mut row_sets: Vec<u64> = Vec::new();
        let row_kind = (0..oh)
            .map(|oy| {
                let m = mask(oy, h);
                row_sets.iter().position(|&r| r == m).unwrap_or_else(|| {
                    row_sets.push(m);
                    row_sets.len() - 1
                })
            })
            .collect();
        let subsets = row_sets
            .iter()
            .map(|&rows| {
                cols.iter()
                    .map(|&cols| {
                        let (kept, positions) = taps.subset(rows, cols);
                        let mut offset = vec![0i32; cout];
                        for p in positions {
                            for (o, &t) in offset.iter_mut().zip(&self.tap_offsets[p * cout..(p + 1) * cout]) {
                                *o += t;
                            }
                        }
                        (kept, offset)
                    })
                    .collect()
            })
            .collect();
        KeptTaps {
            segments,
            row_kind,
            subsets,
        }
    }

    /// `conv`'s output on `x`, computed with this quantisation.
    pub(crate) fn forward(&self, conv: &Conv, x: &Feat) -> Feat {
        assert_eq!(x.c, conv.cin, "int8 conv input channels");
        self.run(conv, &CodeMap::quantize(x, self.input, conv.pad), Emit::F32)
            .into_f32()
    }

    /// `conv`'s output on `input` (quantised in this convolution's input quantisation, padded
    /// by the convolution's padding), written as `emit` asks.
    pub(crate) fn run(&self, conv: &Conv, input: &CodeMap, emit: Emit) -> Produced {
        assert!(
            input.c == conv.cin && input.pad == conv.pad && input.quant == self.input,
            "int8 conv input: {} channels padded by {} in {:?}, the convolution takes {} padded by {} in {:?}",
            input.c,
            input.pad,
            input.quant,
            conv.cin,
            conv.pad,
            self.input
        );
        let (oh, ow) = conv.out_size(input.h, input.w);
        let dims = (input.n, oh, ow, conv.cout);
        let len = input.n * oh * ow * conv.cout;
        let mut values: Vec<f32> = Vec::new();
        let mut codes = None;
        let rows = match emit {
            Emit::F32 => {
                values.reserve_exact(len);
                OutRows {
                    first: RowOut::F32 {
                        ptr: values.as_mut_ptr(),
                        pixel: conv.cout,
                    },
                    row: ow,
                    image: oh * ow,
                }
            }
            Emit::Codes { quant, pad } => codes.insert(CodesUnderway::new(dims, pad, quant)).rows(),
        };
        match &self.weights {
            Int8Weights::Direct(p) => self.direct(conv, p, input, rows),
            Int8Weights::Depthwise(d) => d.forward(conv, self, input, rows),
            Int8Weights::Winograd(w) => {
                assert!(
                    conv.k == 3 && conv.stride == 1,
                    "int8 Winograd on a stride-1 3x3 convolution"
                );
                let map = QuantizedMap {
                    data: &input.data,
                    n: input.n,
                    h: input.hp(),
                    w: input.wp(),
                    c4: input.c4,
                    zero_point: self.input.zero_point,
                };
                let e = Epilogue {
                    multiplier: &self.multiplier,
                    bias: &conv.bias,
                    act: conv.act,
                };
                let y = w.forward(&map, conv.dilation, (oh, ow), &e);
                return match emit {
                    Emit::F32 => Produced::F32(y),
                    Emit::Codes { quant, pad } => Produced::Codes(CodeMap::quantize(&y, quant, pad)),
                };
            }
        }
        match codes {
            // SAFETY: the kernels wrote every channel of every output pixel.
            Some(c) => Produced::Codes(unsafe { c.finish() }),
            None => {
                // SAFETY: the kernels wrote every one of the len floats.
                unsafe { values.set_len(len) };
                Produced::F32(Feat::new(input.n, oh, ow, conv.cout, values))
            }
        }
    }

    /// The direct kernel's rows into `rows`.
    fn direct(&self, conv: &Conv, packed: &PackedWeights, input: &CodeMap, rows: OutRows) {
        let (hp, wp, c4, n) = (input.hp(), input.wp(), input.c4, input.n);
        let buf = &input.data;
        let (oh, ow) = conv.out_size(input.h, input.w);
        let (k, d, stride, cout) = (conv.k, conv.dilation, conv.stride, conv.cout);
        let taps = Taps::new(k, d, wp, c4);
        let kept = self.kept_taps(conv, &taps, (input.h, input.w), (oh, ow));
        let blocks = cout.div_ceil(NR);
        // One task per output row and group of channel blocks: enough tasks for every core on
        // the small maps, each block's weights reused across the row.
        let block_group = if n * oh >= 4 * rayon::current_num_threads() {
            blocks
        } else if Isa::in_use().pairs_blocks() {
            // Whole pairs, so that only the last block of the row can be alone.
            blocks.div_ceil(4).next_multiple_of(2)
        } else {
            blocks.div_ceil(4).max(1)
        };
        let groups = blocks.div_ceil(block_group);
        crate::pool::for_each(n * oh * groups, |task| {
            let (row, gi) = (task / groups, task % groups);
            let (b, oy) = (row / oh, row % oh);
            let a = &buf[(b * hp + oy * stride) * wp * c4..];
            for (&(x0, x1), (taps_kept, offset)) in kept.segments.iter().zip(&kept.subsets[kept.row_kind[oy]]) {
                let job = RowJob {
                    a: &a[x0 * stride * c4..],
                    pixel_step: stride * c4,
                    ow: x1 - x0,
                    taps: taps_kept,
                    groups: taps.groups,
                    weights: packed,
                    blocks: gi * block_group..((gi + 1) * block_group).min(blocks),
                    cout,
                    offset,
                    multiplier: &self.multiplier,
                    bias: &conv.bias,
                    act: conv.act,
                };
                // SAFETY: the segment's x1 - x0 pixels lie inside the output row, and this
                // task writes only its own channel blocks of them (tasks of one row differ in
                // their blocks, segments in their pixels).
                unsafe { kernel::run_row(&job, rows.at(b, oy, x0)) };
            }
        });
    }
}

/// Reductions (input channels x taps) below this stay f32: the u8 quantisation of the input
/// and the dequantising epilogue cost more than the int8 products save. On MobileNetV2 at
/// 688x512 (2-core AMD EPYC, AVX2) the thin layers ran at 9-23 GMAC/s in int8, against 55-70 in
/// f32.
pub const MIN_REDUCTION: usize = 64;

/// Whether a convolution takes an int8 form: the dense ones with a reduction of at least
/// [`MIN_REDUCTION`].
pub(crate) fn quantizable(c: &Conv) -> bool {
    !c.depthwise && c.cin * c.k * c.k >= MIN_REDUCTION
}

/// The fewest input channels of a MobileNetV2 expand layer that runs in int8 below
/// [`MIN_REDUCTION`]: its block then runs in bands on codes
/// ([`crate::inverted_residual::InvertedResidual::forward_int8_fused`]), where the int8
/// depthwise and project layers gain more than the thin expand layer loses.
pub const MIN_FUSED_EXPAND: usize = 16;

/// The most channels (cin x cout) of a stride-1 3x3 layer that the int8 engine keeps in f32
/// Winograd F(4x4) on a path where int8 does not beat it ([`Isa::int8_beats_winograd_f4`]).
/// Measured on a 2-core AMD EPYC (Zen 5) on AVX2, ResNet18-DeepLabv3: int8 took 1.32x f32
/// F(4x4)'s time on its 64-channel layers, 1.19x on its 128-channel ones and the same on its
/// 256-channel ones, whose F(4x4) weights (4x the f32 ones, 16x the int8 ones) are not worth
/// keeping for no gain.
pub const MAX_KEPT_F4_CHANNELS: usize = 128 * 128;

/// Whether a dense convolution can run in int8: the [`quantizable`] ones, and 1x1 layers of
/// at least [`MIN_FUSED_EXPAND`] inputs (the thin blocks' expand layers).
pub(crate) fn int8_capable(c: &Conv) -> bool {
    quantizable(c) || (!c.depthwise && c.k == 1 && c.cin >= MIN_FUSED_EXPAND)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::conv::tests::{conv3x3, lcg};
    use crate::conv::{Act, WinogradPolicy};

    memseg_test_support::every_simd_path!();

    pub(crate) fn log_cpu() {
        eprintln!("cpu: {}", memseg_test_support::assert_expected_cpu());
    }

    #[test]
    fn activation_quantisation_is_onnx_quantize_linear() {
        let q = ActQuant::from_range(-1.0, 3.0);
        assert_eq!(q.scale, 4.0 / 255.0);
        assert_eq!(q.zero_point, 64);
        assert_eq!(q.quantize(0.0), 64);
        assert_eq!(q.quantize(-5.0), 0);
        assert_eq!(q.quantize(5.0), 255);
        // Half-way cases round to even (a scale of 1/16, exact with its reciprocal, so that
        // the products are exact halves); x / scale is taken as x · (1 / scale).
        let p = ActQuant::from_range(-8.0, 7.9375);
        assert_eq!((p.scale, p.inv_scale(), p.zero_point), (0.0625, 16.0, 128));
        assert_eq!(p.quantize(0.5 * p.scale), 128);
        assert_eq!(p.quantize(1.5 * p.scale), 130);
        assert_eq!(p.quantize(-2.5 * p.scale), 126);
        assert_eq!(q.inv_scale(), 1.0 / q.scale);
        assert_eq!(
            q.quantize(1.6),
            ((1.6 * (1.0 / q.scale)).round_ties_even() + 64.0) as u8
        );
        // A range that excludes 0 is widened to hold it; an empty one gets scale 1.
        assert_eq!(ActQuant::from_range(2.0, 4.0).zero_point, 0);
        assert_eq!(ActQuant::from_range(0.0, 0.0), ActQuant::new(1.0, 0));
    }

    /// The vector quantisation gives the scalar definition's bytes: ties, the clamps, NaN and
    /// the infinities, in the runs of four vectors and in single ones, and lengths that leave a
    /// scalar tail.
    #[test]
    fn vector_quantisation_equals_the_definition() {
        log_cpu();
        let q = ActQuant::from_range(-1.0, 3.0);
        let mut src: Vec<f32> = lcg(203, 9).iter().map(|v| v * 10.0).collect();
        for k in -4..=4 {
            src.push((k as f32 + 0.5) * q.scale);
        }
        src.extend([
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e30,
            -1e30,
            0.0,
            -0.0,
            3.0,
            -1.0,
        ]);
        // Also with the special values first, inside the runs of four vectors packed together.
        let mut first = src[203..].to_vec();
        first.extend(&src[..203]);
        for src in [&src, &first] {
            for len in [0, 5, 8, 16, 17, 33, 64, 65, src.len()] {
                let mut got = vec![7u8; len];
                quantize_run(&mut got, &src[..len], q);
                let want: Vec<u8> = src[..len].iter().map(|&v| q.quantize(v)).collect();
                assert_eq!(got, want, "{len} values");
            }
        }
        // Pixels of 3 channels into pixels of 4: the fourth byte is left alone.
        let mut got = vec![7u8; src.len() / 3 * 4];
        let whole = src.len() / 3 * 3;
        quantize_pixels(&mut got, &src[..whole], 3, q);
        for (px, s) in got.chunks_exact(4).zip(src.chunks_exact(3)) {
            let want: Vec<u8> = s.iter().map(|&v| q.quantize(v)).collect();
            assert_eq!((&px[..3], px[3]), (&want[..], 7));
        }
    }

    /// The int8 convolution equals the f32 convolution on the dequantised input and weights,
    /// computed in f64 (the QDQ graph's meaning), up to the epilogue's f32 rounding; and stays
    /// within quantisation error of the f32 convolution itself. Strides, dilations, paddings,
    /// channel counts that are no multiple of 4 or 16, and both paddings of the input range.
    #[test]
    fn int8_conv_is_the_dequantised_convolution() {
        log_cpu();
        for &(cin, cout, k, stride, d, pad, act, lo) in &[
            (3, 16, 3, 2, 1, 1, Act::Relu, -1.0f32),
            (24, 40, 1, 1, 1, 0, Act::None, 0.0),
            (13, 21, 3, 1, 2, 2, Act::Relu6, -0.5),
            (32, 17, 3, 1, 1, 1, Act::None, -0.25),
            (8, 33, 1, 2, 1, 0, Act::Relu, 0.0),
            // Dilations that put some taps of the border outputs, or all but the centre of
            // every output, in the padding (the taps left out), strided and not; a 7x7 stem.
            (16, 24, 3, 1, 4, 4, Act::None, -1.0),
            (12, 16, 3, 2, 3, 3, Act::Relu, -0.5),
            (8, 16, 3, 1, 12, 12, Act::None, -0.75),
            (3, 16, 7, 2, 1, 3, Act::Relu, -1.0),
        ] {
            let (n, h, w) = (2, 9, 11);
            let w_oihw = lcg(cout * cin * k * k, 7 + cin as u64);
            let bias = lcg(cout, 3);
            let conv = Conv::new(
                &w_oihw,
                Some(&bias),
                (cout, cin, k),
                1,
                stride,
                d,
                pad,
                None,
                act,
                WinogradPolicy::Off,
            );
            let x = Feat::new(
                n,
                h,
                w,
                cin,
                lcg(n * h * w * cin, 5)
                    .iter()
                    .map(|v| (v + 0.5) * (0.5 - lo) + lo)
                    .collect(),
            );
            let aq = ActQuant::from_range(lo, 0.5);
            let q = Int8Conv::new(&conv.dense_weight(), k * k, cin, cout, aq, false);
            let got = q.forward(&conv, &x);
            // The reference: dequantised values, f64 sums.
            let taps = k * k;
            let wq = q.weights_oihw(cout, cin, taps);
            let (oh, ow) = conv.out_size(h, w);
            let mut want = Vec::with_capacity(got.data.len());
            for b in 0..n {
                for oy in 0..oh {
                    for ox in 0..ow {
                        for co in 0..cout {
                            let mut s = 0.0f64;
                            for t in 0..taps {
                                let (iy, ix) = conv.source(oy, ox, t);
                                if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                                    continue;
                                }
                                let px = ((b * h + iy as usize) * w + ix as usize) * cin;
                                for ci in 0..cin {
                                    let xq =
                                        (aq.quantize(x.data[px + ci]) as f64 - aq.zero_point as f64) * aq.scale as f64;
                                    let wv = wq[(co * cin + ci) * taps + t] as f64 * q.weight_scale[co] as f64;
                                    s += xq * wv;
                                }
                            }
                            want.push(act.apply((s + conv.bias[co] as f64) as f32) as f64);
                        }
                    }
                }
            }
            let c = memseg_nn::compare::agreement(&got.data, &want);
            assert!(c.relative < 1e-6, "{cin}->{cout} k{k} s{stride} d{d}: {c:?}");
            let exact = conv.forward(&x);
            let exact: Vec<f64> = exact.data.iter().map(|&v| v as f64).collect();
            let e = memseg_nn::compare::agreement(&got.data, &exact);
            assert!(e.relative < 0.03, "{cin}->{cout} k{k}: int8 against f32 {e:?}");
            // Asked for a next layer's codes, the bytes its f32 output quantises to.
            let next = ActQuant::from_range(-0.25, 2.0);
            let codes = q
                .run(
                    &conv,
                    &CodeMap::quantize(&x, aq, pad),
                    Emit::Codes { quant: next, pad: 2 },
                )
                .into_codes();
            assert_eq!(codes, CodeMap::quantize(&got, next, 2), "{cin}->{cout} k{k}: codes");
            assert_eq!(codes.dequantize().data.len(), got.data.len());
        }
    }

    /// How many of the values differ in their bits.
    pub(crate) fn bits_differing(a: &[f32], b: &[f32]) -> usize {
        a.iter().zip(b).filter(|(a, b)| a.to_bits() != b.to_bits()).count()
    }

    /// `conv` quantised for inputs in `aq` twice: on the direct kernel and as int8 Winograd.
    fn int8_both_ways(conv: &Conv, aq: ActQuant) -> (Int8Conv, Int8Conv) {
        let (k, cin, cout) = (conv.k, conv.cin, conv.cout);
        let direct = Int8Conv::new(&conv.dense_weight(), k * k, cin, cout, aq, false);
        let winograd = Int8Conv::new(&conv.dense_weight(), k * k, cin, cout, aq, true);
        assert!(winograd.is_winograd() && !direct.is_winograd());
        (direct, winograd)
    }

    /// int8 Winograd gives the direct int8 convolution's floats bit for bit (its sums are the
    /// direct sums exactly), and the same weights back for the QDQ export: channel counts that
    /// are no multiple of 4 or 16, dilations and paddings of the registry's networks, odd and
    /// even map sizes (partial tiles), a batch of 2, both zero points' extremes, and layers on
    /// both sides of the narrow/wide split.
    #[test]
    fn int8_winograd_equals_the_direct_int8_convolution() {
        log_cpu();
        for &(cin, cout, d, pad, act, lo, (h, w)) in &[
            (32, 16, 1, 1, Act::Relu, -1.0f32, (9, 11)),
            (37, 21, 1, 1, Act::None, 0.0, (8, 7)),
            (64, 64, 2, 2, Act::Relu, -0.25, (10, 13)),
            (48, 40, 6, 6, Act::Relu6, -0.5, (15, 14)),
            (33, 19, 12, 12, Act::None, -0.5, (13, 17)),
            (40, 24, 1, 0, Act::Relu, -0.5, (9, 8)),
            (272, 264, 1, 1, Act::Relu, -0.5, (7, 9)),
            (260, 300, 2, 2, Act::None, 0.0, (6, 5)),
        ] {
            let n = 2;
            let case = format!("{cin}->{cout} d{d} pad{pad} {h}x{w}");
            let (conv, ..) = conv3x3((cin, cout), (d, pad), act, (11 + cin as u64, 4));
            let x = Feat::new(
                n,
                h,
                w,
                cin,
                // Past both ends of the range too: the clamped codes 0 and 255.
                lcg(n * h * w * cin, 6 + cout as u64)
                    .iter()
                    .map(|v| (v * 1.2 + 0.5) * (0.5 - lo) + lo)
                    .collect(),
            );
            let (direct, winograd) = int8_both_ways(&conv, ActQuant::from_range(lo, 0.5));
            let (want, got) = (direct.forward(&conv, &x), winograd.forward(&conv, &x));
            assert_eq!((got.n, got.h, got.w, got.c), (want.n, want.h, want.w, want.c), "{case}");
            let differing = bits_differing(&got.data, &want.data);
            assert_eq!(differing, 0, "{case}: {differing} of {} outputs differ", got.data.len());
            assert_eq!(
                winograd.weights_oihw(cout, cin, 9),
                direct.weights_oihw(cout, cin, 9),
                "{case}"
            );
        }
    }

    /// At the widest input int8 Winograd takes, inputs at the codes' ends chosen to line up
    /// with the weights' signs: the sums on the way pass i32's range, the result still equals
    /// the direct kernel's.
    #[test]
    fn int8_winograd_is_exact_at_its_widest_input() {
        log_cpu();
        let (cin, cout) = (winograd::MAX_CIN, 16);
        assert!(Int8Winograd::takes(cin) && !Int8Winograd::takes(cin + 1));
        // Weights ±1 in a pattern: each channel's scale makes them ±63.
        let sign = |co: usize, ci: usize, t: usize| {
            if (co * 7 + ci * 3 + t * 5).is_multiple_of(3) {
                -1.0
            } else {
                1.0
            }
        };
        let mut w_oihw = vec![0.0f32; cout * cin * 9];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..9 {
                    w_oihw[(co * cin + ci) * 9 + t] = sign(co, ci, t);
                }
            }
        }
        let conv = Conv::new(
            &w_oihw,
            None,
            (cout, cin, 3),
            1,
            1,
            1,
            1,
            None,
            Act::None,
            WinogradPolicy::Off,
        );
        for (lo, hi) in [(0.0f32, 1.0f32), (-1.0, 0.0)] {
            // A 4x4 map, each pixel's codes at 0 or 255 by the sign of the weight that output
            // (1, 1) of channel 0 gives it: all that sum's terms have one sign.
            let (h, w) = (4, 4);
            let mut x = vec![0.0f32; h * w * cin];
            for y in 0..h {
                for xx in 0..w {
                    for ci in 0..cin {
                        let t = y.min(2) * 3 + xx.min(2);
                        x[(y * w + xx) * cin + ci] = if sign(0, ci, t) > 0.0 { hi } else { lo };
                    }
                }
            }
            let x = Feat::new(1, h, w, cin, x);
            let (direct, winograd) = int8_both_ways(&conv, ActQuant::from_range(lo, hi));
            let (want, got) = (direct.forward(&conv, &x), winograd.forward(&conv, &x));
            let differing = bits_differing(&got.data, &want.data);
            assert_eq!(differing, 0, "range {lo}..{hi}: {differing} outputs differ");
            let peak = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(
                peak > 0.3 * 9.0 * cin as f32,
                "range {lo}..{hi}: the sums stay small ({peak})"
            );
        }
    }
}
