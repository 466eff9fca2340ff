//! Convolutions with BatchNorm folded in and the activation applied in the same pass as the
//! bias: general ones as im2col (in bounded row tiles) + GEMM against weights packed once, 1x1
//! stride-1 ones as a GEMM straight on the NHWC input, depthwise ones by a direct kernel over
//! contiguous channels, stride-1 3x3 ones as Winograd ([`crate::winograd`]). Dilated ones
//! multiply only the taps in bounds, rectangle by rectangle of the output.
//!
//! One file per way of running them: [`im2col`] (row chunks, tiles), [`rectangles`] (dilated
//! ones), [`depthwise`], [`thin_input`] (the 3-channel stems, direct), [`gemm`] (the `gemm`
//! crate's calls and the bias/activation epilogue) and [`fused_gemm`] (the row-chunk GEMMs with
//! the epilogue fused, on weights packed in panels where this CPU has the kernel).

mod depthwise;
mod fused_gemm;
mod gemm;
mod im2col;
mod rectangles;
mod thin_input;

pub(crate) use depthwise::depthwise_row;
pub(crate) use fused_gemm::{GemmWeights, PanelView, Panels, gemm_bias_act, gemm_panels_strided, packs_panels};
pub use gemm::gemm_rows;
pub(crate) use gemm::{epilogue_rows, gemm_strided};

use crate::quant::{ActQuant, Int8Conv};
use crate::tensor::Feat;
use crate::winograd::{Tile, Winograd};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Relu6,
}

impl Act {
    #[inline]
    pub(crate) fn apply(self, v: f32) -> f32 {
        match self {
            Act::None => v,
            Act::Relu => v.max(0.0),
            Act::Relu6 => v.clamp(0.0, 6.0),
        }
    }

    /// [`Act::apply`] on 8 lanes, for the AVX2 kernels (inlined into their AVX2 bodies).
    ///
    /// # Safety
    /// The CPU has AVX.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) unsafe fn apply_avx2(self, v: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        // SAFETY: the caller's contract.
        unsafe {
            match self {
                Act::None => v,
                Act::Relu => _mm256_max_ps(v, _mm256_setzero_ps()),
                Act::Relu6 => _mm256_min_ps(_mm256_max_ps(v, _mm256_setzero_ps()), _mm256_set1_ps(6.0)),
            }
        }
    }

    /// [`Act::apply`] on 16 floats, with the same operations as [`Act::apply_avx2`].
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) unsafe fn apply_avx512(self, v: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
        use std::arch::x86_64::*;
        // SAFETY: the caller's contract.
        unsafe {
            match self {
                Act::None => v,
                Act::Relu => _mm512_max_ps(v, _mm512_setzero_ps()),
                Act::Relu6 => _mm512_min_ps(_mm512_max_ps(v, _mm512_setzero_ps()), _mm512_set1_ps(6.0)),
            }
        }
    }
}

/// A frozen convolution.
#[derive(Clone, Debug)]
pub struct Conv {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub dilation: usize,
    pub pad: usize,
    pub depthwise: bool,
    /// General: `[tap][cin][cout]` (K x cout, tap = ky*k + kx). Depthwise: `[tap][c]`. Empty
    /// where `winograd`, `panels` or `int8` holds the weights instead ([`Conv::dense_weight`]
    /// gives them in this layout whichever holds them).
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub act: Act,
    /// Stride-1 3x3 convolutions: the weights in the Winograd domain as well.
    pub winograd: Option<Winograd>,
    /// The int8 form, once quantised ([`Conv::quantize`]): it then replaces the f32 weights.
    pub int8: Option<Box<Int8Conv>>,
    /// The weights packed for this CPU's fused GEMM kernel, for the convolutions that run as
    /// one GEMM on rows ([`Conv::runs_row_chunks`]) where the kernel applies: they then
    /// replace `weight`.
    pub(crate) panels: Option<Panels>,
}

/// Which stride-1 3x3 convolutions run as Winograd F(m x m, 3 x 3) (the others use im2col).
/// A convolution compiled as Winograd keeps only its transformed weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WinogradPolicy {
    /// F(4x4) up to 320 x 256 channels (MobileNetV2's head; 11.8 MB of transformed weights)
    /// and F(2x2) above: the speed of F(4x4) where its 4x weight memory is small, 1.78x where it
    /// would be large (ResNet's 512-channel layers).
    Auto,
    /// F(4x4) for every eligible convolution: the fastest, and the most memory.
    F4,
    /// F(2x2) for every eligible convolution.
    F2,
    /// None: im2col everywhere, weights as trained (what the ONNX exporter needs).
    Off,
}

impl std::str::FromStr for WinogradPolicy {
    type Err = String;

    /// `auto`, `f4`, `f2` or `off` (the values of the CLI's `MEMSEG_WINOGRAD`).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "f4" => Ok(Self::F4),
            "f2" => Ok(Self::F2),
            "off" => Ok(Self::Off),
            other => Err(format!("{other:?}: expected auto, f4, f2 or off")),
        }
    }
}

impl WinogradPolicy {
    fn tile(self, cin: usize, cout: usize) -> Option<Tile> {
        match self {
            Self::Auto if cin * cout > 320 * 256 => Some(Tile::F2),
            Self::Auto | Self::F4 => Some(Tile::F4),
            Self::F2 => Some(Tile::F2),
            Self::Off => None,
        }
    }
}

/// Convolutions thinner than this stay on im2col: their transforms would cost more than the
/// multiplies they save.
const WINOGRAD_MIN_CHANNELS: usize = 32;
/// Dilations above this leave sub-grids too short for whole tiles on typical maps (the ASPP's
/// 12 and 18 on a 43x32 map), where dropping padded taps from the GEMM saves more.
pub(crate) const WINOGRAD_MAX_DILATION: usize = 6;

/// The Winograd tile `policy` gives a convolution of kernel `k`, stride, dilation, kind and
/// channels `(cin, cout)`: stride-1 3x3 dense ones, wide enough, not dilated past
/// [`WINOGRAD_MAX_DILATION`].
fn winograd_tile(
    policy: WinogradPolicy,
    (k, stride, dilation, depthwise): (usize, usize, usize, bool),
    (cin, cout): (usize, usize),
) -> Option<Tile> {
    policy.tile(cin, cout).filter(|_| {
        k == 3
            && stride == 1
            && !depthwise
            && dilation <= WINOGRAD_MAX_DILATION
            && cin.min(cout) >= WINOGRAD_MIN_CHANNELS
    })
}

impl Conv {
    /// Packs PyTorch/Burn-layout weights `[cout, cin/groups, k, k]` with an optional per-channel
    /// affine (the folded BatchNorm: `w * scale`, `bias * scale + shift`); `winograd` decides
    /// whether a stride-1 3x3 convolution runs as Winograd.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        w_oihw: &[f32],
        bias: Option<&[f32]>,
        (cout, cin, k): (usize, usize, usize),
        groups: usize,
        stride: usize,
        dilation: usize,
        pad: usize,
        affine: Option<(&[f32], &[f32])>,
        act: Act,
        winograd: WinogradPolicy,
    ) -> Self {
        let depthwise = groups > 1;
        assert!(
            groups == 1 || (groups == cin && groups == cout),
            "only plain and depthwise convolutions"
        );
        let ones = vec![1.0; cout];
        let zeros = vec![0.0; cout];
        let (scale, shift) = affine.unwrap_or((&ones, &zeros));
        let per_out = if depthwise { 1 } else { cin };
        let taps = k * k;
        let tile = winograd_tile(winograd, (k, stride, dilation, depthwise), (cin, cout));
        // Written straight in the panel layout where the fused kernel will read them: packing
        // a copy would leave the plain buffer behind as a hole in the heap.
        let packed = !depthwise
            && tile.is_none()
            && Self::row_chunk_path(k, cin, stride, pad)
            && !Self::thin_input_shape(k, cin, cout, dilation, depthwise)
            && fused_gemm::packs_panels(cout);
        let mut weight = vec![0.0; taps * per_out * cout];
        for co in 0..cout {
            for ci in 0..per_out {
                for t in 0..taps {
                    let v = w_oihw[(co * per_out + ci) * taps + t] * scale[co];
                    let dst = if depthwise {
                        t * cout + co
                    } else if packed {
                        Panels::index(taps * cin, cout, t * cin + ci, co)
                    } else {
                        (t * cin + ci) * cout + co
                    };
                    weight[dst] = v;
                }
            }
        }
        let bias = (0..cout)
            .map(|co| bias.map_or(0.0, |b| b[co]) * scale[co] + shift[co])
            .collect();
        let winograd = tile.map(|t| Winograd::new(&weight, cin, cout, t));
        // The transformed or packed weights replace the plain ones: keeping both would cost
        // their memory twice for nothing.
        let (weight, panels) = if winograd.is_some() {
            (Vec::new(), None)
        } else if packed {
            (Vec::new(), Some(Panels::from_packed(weight, taps * cin, cout)))
        } else {
            (weight, None)
        };
        Self {
            cin,
            cout,
            k,
            stride,
            dilation,
            pad,
            depthwise,
            weight,
            bias,
            act,
            winograd,
            int8: None,
            panels,
        }
    }

    /// The Winograd tile this convolution's f32 form takes under `policy` (whatever form it is
    /// compiled in now).
    pub(crate) fn f32_winograd_tile(&self, policy: WinogradPolicy) -> Option<Tile> {
        winograd_tile(
            policy,
            (self.k, self.stride, self.dilation, self.depthwise),
            (self.cin, self.cout),
        )
    }

    /// Switches an f32 convolution compiled without Winograd to Winograd `tile` (which
    /// [`Self::f32_winograd_tile`] allows): the transformed weights replace the plain ones.
    pub(crate) fn switch_to_winograd(&mut self, tile: Tile) {
        assert!(
            self.winograd.is_none() && self.int8.is_none() && self.k == 3 && self.stride == 1 && !self.depthwise,
            "only a plain stride-1 3x3 f32 convolution switches to Winograd"
        );
        let weight = self.dense_weight().into_owned();
        self.winograd = Some(Winograd::new(&weight, self.cin, self.cout, tile));
        (self.weight, self.panels) = (Vec::new(), None);
    }

    /// The f32 weights in `weight`'s layout, unpacked from the panels where they are held there
    /// (for the ONNX export and the int8 quantiser). Empty for Winograd and int8 convolutions.
    pub fn dense_weight(&self) -> std::borrow::Cow<'_, [f32]> {
        match &self.panels {
            Some(p) => std::borrow::Cow::Owned(p.unpack()),
            None => std::borrow::Cow::Borrowed(&self.weight),
        }
    }

    /// The GEMM operand of the row-chunk path.
    pub(crate) fn gemm_weights(&self) -> GemmWeights<'_> {
        match &self.panels {
            Some(p) => GemmWeights::Panels(p),
            None => GemmWeights::RowMajor(&self.weight),
        }
    }

    /// Whether a dense convolution runs as one GEMM per chunk of output rows
    /// ([`Conv::forward_row_chunks`]): a short reduction, or 1x1 stride 1 (straight on the input).
    pub(crate) fn runs_row_chunks(&self) -> bool {
        Self::row_chunk_path(self.k, self.cin, self.stride, self.pad)
    }

    fn row_chunk_path(k: usize, cin: usize, stride: usize, pad: usize) -> bool {
        k * k * cin <= im2col::SMALL_K || Self::pointwise_shape(k, stride, pad)
    }

    /// Switches a convolution to int8 for inputs of `input`'s quantisation (its f32 weights
    /// are dropped); with `winograd`, a stride-1 3x3 one that int8 Winograd takes runs that
    /// way. Dense convolutions must be [`crate::quant::quantizable`]; depthwise ones take
    /// the int8 depthwise kernel (they pay between int8 layers: see
    /// [`crate::FastModel::calibrate`]). Panics on an f32 Winograd convolution: quantised
    /// models are compiled with [`WinogradPolicy::Off`].
    pub fn quantize(&mut self, input: ActQuant, winograd: bool) {
        assert!(
            (self.depthwise || crate::quant::int8_capable(self)) && self.winograd.is_none(),
            "only depthwise and dense non-Winograd convolutions are quantised"
        );
        let taps = self.k * self.k;
        let q = if self.depthwise {
            Int8Conv::new_depthwise(&self.weight, taps, self.cout, input)
        } else {
            // Not past the f32 rule's dilation either: there most taps fall in the padding,
            // which the direct kernel skips and the transforms do not.
            let winograd = winograd
                && self.k == 3
                && self.stride == 1
                && self.dilation <= WINOGRAD_MAX_DILATION
                && crate::quant::Int8Winograd::takes(self.cin);
            Int8Conv::new(&self.dense_weight(), taps, self.cin, self.cout, input, winograd)
        };
        self.int8 = Some(Box::new(q));
        self.weight = Vec::new();
        self.panels = None;
    }

    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        let span = self.dilation * (self.k - 1) + 1;
        (
            (h + 2 * self.pad - span) / self.stride + 1,
            (w + 2 * self.pad - span) / self.stride + 1,
        )
    }

    pub fn forward(&self, x: &Feat) -> Feat {
        crate::profile::timed(
            || {
                let kind = if self.depthwise { "depthwise" } else { "conv" };
                let form = match (&self.int8, &self.winograd) {
                    (Some(q), _) if q.is_winograd() => " int8 winograd".to_string(),
                    (Some(_), _) => " int8".to_string(),
                    (None, Some(w)) => format!(" winograd {:?}", w.tile),
                    (None, None) => String::new(),
                };
                let channels = if self.depthwise {
                    format!("{}", self.cout)
                } else {
                    format!("{}->{}", self.cin, self.cout)
                };
                let (k, s, d) = (self.k, self.stride, self.dilation);
                format!("{kind} {k}x{k} s{s} d{d}{form} {channels} at {}x{}", x.h, x.w)
            },
            || self.forward_untimed(x),
        )
    }

    fn forward_untimed(&self, x: &Feat) -> Feat {
        assert_eq!(x.c, self.cin, "conv input channels");
        if let Some(q) = &self.int8 {
            q.forward(self, x)
        } else if let Some(w) = &self.winograd {
            w.forward(x, self.dilation, self.pad, &self.bias, self.act)
        } else if self.depthwise {
            self.forward_depthwise(x)
        } else if Self::thin_input_shape(self.k, self.cin, self.cout, self.dilation, self.depthwise) {
            self.forward_thin_input(x)
        } else if self.runs_row_chunks() {
            self.forward_row_chunks(x)
        } else {
            if self.dilation > 1 {
                self.forward_rectangles(x)
            } else {
                self.forward_im2col(x)
            }
        }
    }

    fn epilogue(&self, rows: &mut [f32]) {
        let (bias, act, c) = (&self.bias, self.act, self.cout);
        crate::pool::chunks_mut(rows, c * 64, |_, chunk| epilogue_rows(chunk, bias, act));
    }

    /// An output map of `n` x `oh` x `ow` x `cout` whose rows are written in parallel:
    /// `row(b, oy, dst)` writes every value of image `b`'s output row `oy` into `dst`. The map
    /// is never zero-filled.
    pub(crate) fn map_by_rows(
        &self,
        (n, oh, ow): (usize, usize, usize),
        row: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) -> Feat {
        let c = self.cout;
        let mut out: Vec<f32> = Vec::with_capacity(n * oh * ow * c);
        crate::pool::chunks_mut(&mut out.spare_capacity_mut()[..n * oh * ow * c], ow * c, |i, dst| {
            // SAFETY: f32 has no invalid bit patterns, and `row` writes every element of
            // the row before anything reads it.
            let dst = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut f32, dst.len()) };
            row(i / oh, i % oh, dst);
        });
        // SAFETY: every row was written above.
        unsafe { out.set_len(n * oh * ow * c) };
        Feat::new(n, oh, ow, c, out)
    }

    /// A 1x1 stride-1 convolution without padding: a GEMM straight on the NHWC input.
    pub(crate) fn pointwise(&self) -> bool {
        Self::pointwise_shape(self.k, self.stride, self.pad)
    }

    fn pointwise_shape(k: usize, stride: usize, pad: usize) -> bool {
        k == 1 && stride == 1 && pad == 0
    }

    /// Input position of tap `t` for output pixel (oy, ox), before bounds checks.
    #[inline]
    pub(crate) fn source(&self, oy: usize, ox: usize, t: usize) -> (isize, isize) {
        let (ky, kx) = (t / self.k, t % self.k);
        (
            (oy * self.stride + ky * self.dilation) as isize - self.pad as isize,
            (ox * self.stride + kx * self.dilation) as isize - self.pad as isize,
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use memseg_nn::simd::FloatIsa;

    /// The variable that tells [`a_chosen_float_path_steers_the_kernels`] which path to choose.
    const CHOSEN_FLOAT_PATH: &str = "MEMSEG_TEST_FLOAT_PATH";

    /// Every float path narrower than this CPU's widest (`MEMSEG_F32_ISA`) is what the explicit
    /// kernels, the panel GEMMs and the int8 kernels' default then take, each checked in a fresh
    /// process of this binary (the path is fixed at the first kernel).
    #[test]
    fn every_narrower_float_path_steers_the_kernels() {
        for isa in FloatIsa::ALL
            .into_iter()
            .filter(|i| i.supported() && *i < FloatIsa::widest())
        {
            memseg_test_support::rerun_with_env(
                &[
                    "--exact",
                    "conv::tests::a_chosen_float_path_steers_the_kernels",
                    "--ignored",
                ],
                &[(CHOSEN_FLOAT_PATH, isa.name())],
            );
        }
    }

    #[test]
    #[ignore = "run by every_narrower_float_path_steers_the_kernels in a fresh process"]
    fn a_chosen_float_path_steers_the_kernels() {
        let isa: FloatIsa = std::env::var(CHOSEN_FLOAT_PATH)
            .expect(CHOSEN_FLOAT_PATH)
            .parse()
            .unwrap();
        isa.choose().unwrap();
        assert_eq!(FloatIsa::in_use(), isa);
        let wider = FloatIsa::ALL.into_iter().find(|i| *i > isa).unwrap();
        assert!(wider.choose().unwrap_err().contains("already run"));
        let (panels, depthwise, int8_cap) = match isa {
            FloatIsa::Avx512 => unreachable!("only narrower paths are chosen"),
            FloatIsa::Avx2 => (
                Some(fused_gemm::PanelIsa::Avx2),
                vec!["avx2"],
                crate::quant::Isa::AvxVnni,
            ),
            FloatIsa::Baseline => (None, vec![], crate::quant::Isa::Portable),
        };
        assert_eq!(fused_gemm::PanelIsa::best(), panels);
        assert_eq!(depthwise::kernels(16), depthwise);
        assert_eq!(thin_input::has_kernel(), isa == FloatIsa::Avx2);
        assert!(
            crate::quant::Isa::in_use() <= int8_cap,
            "{}",
            crate::quant::Isa::in_use()
        );
        // A network compiled on the chosen path still runs.
        let (conv, _, _) = conv3x3((16, 16), (1, 1), Act::Relu, (1, 2));
        let x = Feat::new(1, 5, 6, 16, lcg(5 * 6 * 16, 3));
        assert!(conv.forward(&x).data.iter().all(|v| v.is_finite()));
    }

    /// A dense stride-1 3x3 convolution (no Winograd) with lcg weights and bias from the
    /// seeds `(weight, bias)`, and those weights (`[cout, cin, 3, 3]`) and bias.
    pub(crate) fn conv3x3(
        (cin, cout): (usize, usize),
        (d, pad): (usize, usize),
        act: Act,
        (weight, bias): (u64, u64),
    ) -> (Conv, Vec<f32>, Vec<f32>) {
        let (w_oihw, bias) = (lcg(cout * cin * 9, weight), lcg(cout, bias));
        let conv = Conv::new(
            &w_oihw,
            Some(&bias),
            (cout, cin, 3),
            1,
            1,
            d,
            pad,
            None,
            act,
            WinogradPolicy::Off,
        );
        (conv, w_oihw, bias)
    }

    pub(crate) fn lcg(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    /// Asserts `got` within `tol` of `want` per tensor (relative), naming the case, and keeps
    /// the worst relative and absolute differences seen for the test's summary line.
    pub(crate) fn assert_within(case: &str, got: &[f32], want: &[f64], tol: f64, worst: &mut (f64, f64)) {
        let a = memseg_nn::compare::agreement(got, want);
        assert!(
            a.relative <= tol,
            "{case}: relative {:.2e}, max abs {:.2e}",
            a.relative,
            a.max_abs
        );
        *worst = (worst.0.max(a.relative), worst.1.max(a.max_abs));
    }

    /// The activation in float64.
    pub(crate) fn act_f64(act: Act, s: f64) -> f64 {
        match act {
            Act::None => s,
            Act::Relu => s.max(0.0),
            Act::Relu6 => s.clamp(0.0, 6.0),
        }
    }

    /// The convolution in float64, straight from the definition (OIHW weights, NHWC maps, zero
    /// padding): `k` x `k` taps, stride and dilation.
    pub(crate) fn direct_f64(
        x: &Feat,
        (w, bias): (&[f32], &[f32]),
        (cout, k): (usize, usize),
        (stride, d, pad): (usize, usize, usize),
        act: Act,
    ) -> Vec<f64> {
        let span = d * (k - 1) + 1;
        let (oh, ow) = ((x.h + 2 * pad - span) / stride + 1, (x.w + 2 * pad - span) / stride + 1);
        let mut out = Vec::with_capacity(x.n * oh * ow * cout);
        for b in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for co in 0..cout {
                        let mut s = bias[co] as f64;
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (
                                    (oy * stride + ky * d) as isize - pad as isize,
                                    (ox * stride + kx * d) as isize - pad as isize,
                                );
                                if iy < 0 || ix < 0 || iy as usize >= x.h || ix as usize >= x.w {
                                    continue;
                                }
                                let px = ((b * x.h + iy as usize) * x.w + ix as usize) * x.c;
                                for ci in 0..x.c {
                                    s += x.data[px + ci] as f64 * w[((co * x.c + ci) * k + ky) * k + kx] as f64;
                                }
                            }
                        }
                        out.push(act_f64(act, s));
                    }
                }
            }
        }
        out
    }

    /// Dilated convolutions with a large reduction take the rectangle path; against the
    /// definition, with dilations that leave some rectangles a single live tap row or column
    /// and, at 12 on a 9x13 map, only the centre tap.
    #[test]
    fn rectangles_match_the_definition() {
        for &(cin, cout, h, w, d, pad, act) in &[
            (130, 24, 11, 9, 2, 2, Act::Relu),
            (120, 40, 9, 13, 5, 5, Act::None),
            (128, 16, 9, 13, 12, 12, Act::Relu6),
            (116, 8, 14, 6, 3, 1, Act::None),
        ] {
            let (conv, w_oihw, bias) = conv3x3((cin, cout), (d, pad), act, (5 + d as u64, 9));
            assert!(conv.winograd.is_none() && 9 * cin > im2col::SMALL_K);
            let x = Feat {
                n: 2,
                h,
                w,
                c: cin,
                data: lcg(2 * h * w * cin, 13),
            };
            let got = conv.forward(&x);
            let c = memseg_nn::compare::agreement(
                &got.data,
                &direct_f64(&x, (&w_oihw, &bias), (cout, 3), (1, d, pad), act),
            );
            assert!(c.relative < 1e-6, "cin {cin} {h}x{w} d{d} pad {pad}: {c:?}");
        }
    }

    #[test]
    fn axis_ranges_group_outputs_by_live_taps() {
        let conv = Conv::new(
            &[0.0; 9 * 4],
            None,
            (2, 2, 3),
            1,
            1,
            12,
            12,
            None,
            Act::None,
            WinogradPolicy::Off,
        );
        // 43 rows at dilation 12: the top tap reads inside from row 12, the bottom one up to 30.
        assert_eq!(
            conv.axis_ranges(43, 43),
            vec![(0, 12, 0b110), (12, 31, 0b111), (31, 43, 0b011)]
        );
        // 9 columns: only the centre tap ever reads inside.
        assert_eq!(conv.axis_ranges(9, 9), vec![(0, 9, 0b010)]);
    }
}
