//! MobileNetV2's inverted residual block (1x1 expand → depthwise → 1x1 project, plus the skip)
//! fused into one pass. The expanded map is six times wider than the block's input and only the
//! depthwise convolution reads it; run as three operators, it and the depthwise output are
//! written to memory whole and read back (at 688x512 the first expanded map is 34 MB). Fused,
//! each thread takes a band of output rows and slides down it: the expanded input rows it
//! needs are computed into a window that stays in cache (the rows shared with the previous
//! step are kept, not recomputed), the depthwise convolution runs on the window, and its rows
//! are projected straight into the output with the bias and the skip. The first block, which
//! has no expand layer, runs its depthwise convolution on its input rows the same way, or,
//! after a stem on the direct kernel, on the stem's output rows computed into the window
//! ([`InvertedResidual::forward_fused_after_stem`]: that map is never written whole). Blocks
//! on maps small enough to stay in cache run the expand layer whole and only the depthwise and
//! project layers fused ([`InvertedResidual::forward_split`]).

use crate::conv::{Conv, depthwise_row, gemm_bias_act};
use crate::exec::Exec;
use crate::quant::{CodeMap, Emit, RowOut};
use crate::tensor::{Feat, SendPtr};

pub(crate) struct InvertedResidual {
    pub(crate) expand: Option<Conv>,
    pub(crate) depthwise: Conv,
    pub(crate) project: Conv,
    pub(crate) residual: bool,
    /// Zeros added around the block's input before the expand layer (the official MobileNetV2's
    /// `fixed_padding`; its depthwise convolution is then unpadded), 0 for torchvision's.
    pub(crate) input_padding: usize,
}

/// Floats of expanded rows a thread keeps in its window: about 512 KB, a core's L2 share.
const WINDOW_FLOATS: usize = 1 << 17;
/// Blocks whose depthwise input (the expanded map, over the whole batch) is smaller than this
/// run unfused, unless their expand layer has a short reduction ([`SHORT_EXPAND`]) on packed
/// weights ([`crate::conv::Panels`]): their maps stay in the last-level cache anyway, and
/// the operators' larger GEMMs, with no rows recomputed between bands, are faster. On
/// MobileNetV2 at 688x512 (2-core AMD EPYC) fusing only above 6 MB took 63.6 ms against 66.0 ms
/// fusing every block, and 64.0 and 67.5 ms at 12 and 20 MB. On packed weights the 1/8-map
/// blocks (32 -> 192 channels, 4.2 MB) run faster fused: per band nothing is packed, and their
/// expanded map no longer goes through memory (0.91x the forward's time, median of 24
/// interleaved pairs of runs on that CPU). Fusing the 1/16 map's too took 1.01-1.02x.
const FUSE_MIN_FLOATS: usize = 6_000_000 / 4;
/// The longest expand reduction that fuses below [`FUSE_MIN_FLOATS`].
const SHORT_EXPAND: usize = 48;
/// Fewest pixels per projection GEMM: thinner ones spend more time packing the weights than
/// multiplying.
const MIN_GEMM_ROWS: usize = 128;

/// Bytes of u8 codes a thread keeps in the int8 fused block's window.
const WINDOW_CODES: usize = 1 << 17;
/// Where the fused bands' depthwise input rows come from.
#[derive(Clone, Copy)]
enum DwInput<'a> {
    /// The (padded) block input itself (a block without an expand layer).
    Map(&'a Feat),
    /// The expand layer on the (padded) block input's rows.
    Expand(&'a Conv, &'a Feat),
    /// The stem convolution on the network's input image: its output rows, computed as the
    /// bands need them.
    Stem(&'a Conv, &'a Feat),
}

impl DwInput<'_> {
    /// The depthwise input's batch, height and width.
    fn size(&self) -> (usize, usize, usize) {
        match *self {
            DwInput::Map(x) | DwInput::Expand(_, x) => (x.n, x.h, x.w),
            DwInput::Stem(stem, image) => {
                let (h, w) = stem.out_size(image.h, image.w);
                (image.n, h, w)
            }
        }
    }

    /// Rows `first..` of image `b`'s depthwise input into `dst` (whole rows of the hidden
    /// channels) for the window; a [`DwInput::Map`] is read in place and has none to make.
    fn fill(&self, b: usize, first: usize, dst: &mut [f32]) {
        match *self {
            DwInput::Map(_) => unreachable!("a block input is read in place"),
            DwInput::Expand(expand, x) => {
                let pixels = dst.len() / expand.cout;
                let at = (b * x.h + first) * x.w * x.c;
                let epilogue = (&expand.bias[..], expand.act);
                gemm_bias_act(
                    (&x.data[at..at + pixels * x.c], pixels, x.c),
                    expand.gemm_weights(),
                    epilogue,
                    dst.as_mut_ptr(),
                );
            }
            DwInput::Stem(stem, image) => {
                let (_, w) = stem.out_size(image.h, image.w);
                for (r, row) in dst.chunks_exact_mut(w * stem.cout).enumerate() {
                    stem.thin_input_row(image, (b, first + r), row);
                }
            }
        }
    }
}

/// Rows of a map that one band's steps slide down: a step's rows are `lo..hi`, and the rows it
/// shares with the previous step are moved to the start, not made again.
struct Window<T> {
    data: Vec<T>,
    /// Elements a row.
    row: usize,
    /// The rows held, from the first.
    rows: (usize, usize),
}

impl<T: Copy> Window<T> {
    /// Room for `capacity` rows of `row` elements, each `value`.
    fn new(capacity: usize, row: usize, value: T) -> Self {
        Self {
            data: vec![value; capacity * row],
            row,
            rows: (0, 0),
        }
    }

    /// Rows `lo..hi` (`lo` at least the previous step's), those not held yet made by
    /// `make(first, rows)` after those kept.
    fn slide(&mut self, (lo, hi): (usize, usize), make: impl FnOnce(usize, &mut [T])) -> &[T] {
        let ((have0, have1), row) = (self.rows, self.row);
        let keep0 = lo.max(have0).min(have1);
        if keep0 < have1 && keep0 > have0 {
            self.data.copy_within((keep0 - have0) * row..(have1 - have0) * row, 0);
        }
        let first_new = lo.max(have1);
        let (at, new) = (first_new - lo, hi.saturating_sub(first_new));
        if new > 0 {
            make(first_new, &mut self.data[at * row..(at + new) * row]);
        }
        self.rows = (lo, hi);
        &self.data[..(hi - lo) * row]
    }
}

impl InvertedResidual {
    /// The block as separate operators (what the ONNX exporter records, and the reference of
    /// the fused pass).
    pub(crate) fn forward_ops<E: Exec>(&self, e: &mut E, x: E::T) -> E::T {
        let padded = (self.input_padding > 0).then(|| e.pad(&x, self.input_padding));
        let input = padded.as_ref().unwrap_or(&x);
        let y = match &self.expand {
            Some(expand) => {
                let h = e.conv(expand, input);
                e.conv(&self.depthwise, &h)
            }
            None => e.conv(&self.depthwise, input),
        };
        let y = e.conv(&self.project, &y);
        if self.residual { e.add(y, &x) } else { y }
    }

    /// Whether [`InvertedResidual::forward_fused`] applies: 1x1 layers that are plain GEMMs on
    /// NHWC rows (the first block has no expand layer: its depthwise convolution reads the
    /// block's input).
    pub(crate) fn fusable(&self) -> bool {
        self.expand
            .as_ref()
            .is_none_or(|e| e.pointwise() && !e.depthwise && e.winograd.is_none() && e.int8.is_none())
            && self.depthwise.depthwise
            && self.project.pointwise()
            && !self.project.depthwise
            && self.project.winograd.is_none()
            && self.project.int8.is_none()
    }

    /// Whether fusing pays on `x` ([`FUSE_MIN_FLOATS`]).
    pub(crate) fn fuses_on(&self, x: &Feat) -> bool {
        self.fusable()
            && (self.large_expanded_map(x)
                || self
                    .expand
                    .as_ref()
                    .is_some_and(|e| e.cin <= SHORT_EXPAND && e.panels.is_some()))
    }

    /// Whether the depthwise input on `x` (the expanded map, over the batch) holds at least
    /// [`FUSE_MIN_FLOATS`] values: too much to stay in the last-level cache.
    fn large_expanded_map(&self, x: &Feat) -> bool {
        x.pixels() * self.depthwise.cin >= FUSE_MIN_FLOATS
    }

    /// The fused block (see the module's comment); the same operations as
    /// [`InvertedResidual::forward_ops`] in the same order per output value.
    pub(crate) fn forward_fused(&self, x: &Feat) -> Feat {
        assert!(self.fusable(), "fused inverted residual needs 1x1 layers");
        let cin = self.expand.as_ref().map_or(self.depthwise.cin, |e| e.cin);
        assert_eq!(x.c, cin, "inverted residual input channels");
        // The official variant's padded input is what the expand layer reads; the skip reads
        // the block's own input.
        let padded = (self.input_padding > 0).then(|| x.padded(self.input_padding));
        let src = padded.as_ref().unwrap_or(x);
        let rows = match &self.expand {
            Some(expand) => DwInput::Expand(expand, src),
            None => DwInput::Map(src),
        };
        self.fused_bands(rows, Some(x))
    }

    /// Whether the block can run fused on the output of `stem` without that map being
    /// written ([`InvertedResidual::forward_fused_after_stem`]): MobileNetV2's first block (no
    /// expand layer, skip or padding) after a stem on the direct kernel.
    pub(crate) fn fuses_after_stem(&self, stem: &Conv) -> bool {
        self.fusable()
            && self.expand.is_none()
            && !self.residual
            && self.input_padding == 0
            && stem.runs_thin_input()
            && stem.cout == self.depthwise.cin
    }

    /// `stem` on `image`, then the block, fused: each band computes the stem's output rows its
    /// depthwise convolution needs into its window, so that map (MobileNetV2's largest, 32
    /// channels at half the input's size) never goes through memory. The same values as the
    /// stem's forward followed by [`InvertedResidual::forward_fused`].
    pub(crate) fn forward_fused_after_stem(&self, stem: &Conv, image: &Feat) -> Feat {
        assert!(self.fuses_after_stem(stem), "the block does not fuse after this stem");
        self.fused_bands(DwInput::Stem(stem, image), None)
    }

    /// The bands of [`InvertedResidual::forward_fused`] on the depthwise input `rows`, with the
    /// skip from `skip` where the block has one.
    fn fused_bands(&self, rows: DwInput, skip: Option<&Feat>) -> Feat {
        let (n, h, w) = rows.size();
        let (oh, ow) = self.depthwise.out_size(h, w);
        self.in_bands((n, oh, ow), skip, |b, ys, out| {
            self.band((rows, skip), b, ys, (oh, ow), out)
        })
    }

    /// The block's `n` x `oh` x `ow` output, its rows in bands that `band(b, (y0, y1), out)`
    /// writes into `out` (the whole output): one band per thread, each sliding its own window.
    fn in_bands(
        &self,
        (n, oh, ow): (usize, usize, usize),
        skip: Option<&Feat>,
        band: impl Fn(usize, (usize, usize), *mut f32) + Sync,
    ) -> Feat {
        let cout = self.project.cout;
        if self.residual {
            let x = skip.expect("the skip of an inverted residual");
            assert_eq!((oh, ow, cout), (x.h, x.w, x.c), "skip of an inverted residual");
        }
        // Bands of output rows, one per thread (each image whole when the batch has as many
        // images as threads): a band boundary recomputes the few expanded rows two windows
        // share, which costs more than an uneven finish would save (two bands per thread were
        // 2-10% slower on MobileNetV2 at 688x512).
        let threads = rayon::current_num_threads().max(1);
        let per_image = threads.div_ceil(n).clamp(1, oh.max(1));
        let rows = oh.div_ceil(per_image).max(1);
        let bands: Vec<(usize, usize, usize)> = (0..n)
            .flat_map(|b| (0..oh).step_by(rows).map(move |y0| (b, y0, (y0 + rows).min(oh))))
            .collect();
        let mut out: Vec<f32> = Vec::with_capacity(n * oh * ow * cout);
        let out_ptr = SendPtr(out.as_mut_ptr());
        crate::pool::for_each(bands.len(), |i| {
            let (b, y0, y1) = bands[i];
            let o = &out_ptr;
            band(b, (y0, y1), o.0);
        });
        // SAFETY: the bands partition the output rows of every image, and each band wrote
        // every value of its rows.
        unsafe { out.set_len(n * oh * ow * cout) };
        Feat::new(n, oh, ow, cout, out)
    }

    /// Output rows `y0..y1` of image `b`, written into `out` (the N x oh x ow x cout output),
    /// from the depthwise input `rows` and the block's own input `skip`.
    fn band(
        &self,
        (rows, skip): (DwInput, Option<&Feat>),
        b: usize,
        (y0, y1): (usize, usize),
        (oh, ow): (usize, usize),
        out: *mut f32,
    ) {
        let dw = &self.depthwise;
        let hidden = dw.cout;
        let (stride, span) = (dw.stride, dw.dilation * (dw.k - 1) + 1);
        let (_, h, w) = rows.size();
        let row_floats = w * hidden;
        // Output rows per step: as many as the window holds, but enough pixels for the GEMMs.
        let by_cache = (WINDOW_FLOATS / row_floats.max(1)).saturating_sub(span) / stride + 1;
        let step = by_cache.max(MIN_GEMM_ROWS.div_ceil(ow.max(1))).min(y1 - y0).max(1);
        // Input rows (clipped to the image) that output rows a..c read.
        let needed = |a: usize, c: usize| -> (usize, usize) {
            let lo = (a * stride) as isize - dw.pad as isize;
            let hi = ((c - 1) * stride + span) as isize - dw.pad as isize;
            (lo.clamp(0, h as isize) as usize, hi.clamp(0, h as isize) as usize)
        };
        let capacity = ((step - 1) * stride + span).min(h);
        let in_window = !matches!(rows, DwInput::Map(_));
        let mut window = Window::new(if in_window { capacity } else { 0 }, row_floats, 0.0f32);
        let mut depthwise = vec![0.0f32; step * ow * hidden];
        let mut a = y0;
        while a < y1 {
            let c = (a + step).min(y1);
            // The depthwise input: the window of expanded rows, or the block's input itself.
            let (src, first_row) = match rows {
                DwInput::Map(x) => (&x.data[b * h * row_floats..(b + 1) * h * row_floats], 0),
                _ => {
                    let (lo, hi) = needed(a, c);
                    (window.slide((lo, hi), |first, dst| rows.fill(b, first, dst)), lo)
                }
            };
            let dws = &mut depthwise[..(c - a) * ow * hidden];
            for (r, dst) in dws.chunks_exact_mut(ow * hidden).enumerate() {
                let taps = dw.row_taps(a + r, h, |iy| (iy - first_row) * row_floats);
                depthwise_row(dw, src, w, &taps, dst);
            }
            // SAFETY: rows a..c of image b are this band's alone (see `fused_bands`).
            unsafe { self.project_rows(dws, skip, (b * oh + a) * ow, out) };
            a = c;
        }
    }

    /// Projects depthwise output pixels `dws` (hidden channels each) into `out` (the N x oh x
    /// ow x cout output) from pixel `first` on, with the bias, the activation and, where the
    /// block has one, the skip read from `skip` at the same pixels.
    ///
    /// # Safety
    /// Those output pixels belong to the caller alone; `out` holds the whole output.
    unsafe fn project_rows(&self, dws: &[f32], skip: Option<&Feat>, first: usize, out: *mut f32) {
        let project = &self.project;
        let (hidden, cout) = (project.cin, project.cout);
        let pixels = dws.len() / hidden;
        // SAFETY: the caller's contract; the GEMM writes all pixels x cout values.
        let dst = unsafe {
            gemm_bias_act(
                (dws, pixels, hidden),
                project.gemm_weights(),
                (&project.bias[..], project.act),
                out.add(first * cout),
            );
            std::slice::from_raw_parts_mut(out.add(first * cout), pixels * cout)
        };
        self.add_skip(dst, skip, first);
    }

    /// Adds the skip (where the block has one) to `dst`, the output from pixel `first` on.
    fn add_skip(&self, dst: &mut [f32], skip: Option<&Feat>, first: usize) {
        if self.residual {
            let skip = skip.expect("the skip of an inverted residual");
            let at = first * self.project.cout;
            let skip = &skip.data[at..at + dst.len()];
            for (v, s) in dst.iter_mut().zip(skip) {
                *v += s;
            }
        }
    }

    /// For the blocks that do not fuse whole ([`InvertedResidual::fuses_on`]): the expand
    /// layer as one operator over the whole map, then the depthwise and project layers fused
    /// per chunk of output rows. The depthwise rows go to a per-thread buffer that the
    /// projection reads while it is in cache, so the depthwise map is never written out whole.
    /// On MobileNetV2 at 688x512 (2-core AMD EPYC) the forward with the three operators took
    /// 1.002-1.034x its time with this (median of 40 alternated pairs, four times).
    pub(crate) fn forward_split(&self, x: &Feat) -> Feat {
        let expand = self.expand.as_ref().expect("a split block has an expand layer");
        let padded = (self.input_padding > 0).then(|| x.padded(self.input_padding));
        let h = expand.forward(padded.as_ref().unwrap_or(x));
        let (dw, project) = (&self.depthwise, &self.project);
        let (oh, ow) = dw.out_size(h.h, h.w);
        let (hidden, cout) = (dw.cout, project.cout);
        if self.residual {
            assert_eq!((oh, ow, cout), (x.h, x.w, x.c), "skip of an inverted residual");
        }
        // The fewest rows that make a projection GEMM of MIN_GEMM_ROWS pixels: each chunk
        // reads the projection's weights once, and with chunks of 2x or 4x as many rows the
        // forward took 1.02x and 1.07x the three operators' time (the buffer outgrows L2).
        let step = MIN_GEMM_ROWS.div_ceil(ow.max(1)).clamp(1, oh.max(1));
        let chunks: Vec<(usize, usize, usize)> = (0..h.n)
            .flat_map(|b| (0..oh).step_by(step).map(move |y0| (b, y0, (y0 + step).min(oh))))
            .collect();
        let mut out: Vec<f32> = Vec::with_capacity(h.n * oh * ow * cout);
        let out_ptr = SendPtr(out.as_mut_ptr());
        crate::pool::for_each_init(
            chunks.len(),
            || vec![0.0f32; step * ow * hidden],
            |buf, i| {
                let (b, y0, y1) = chunks[i];
                let o = &out_ptr;
                let dws = &mut buf[..(y1 - y0) * ow * hidden];
                for (r, dst) in dws.chunks_exact_mut(ow * hidden).enumerate() {
                    let taps = dw.row_taps(y0 + r, h.h, |iy| (b * h.h + iy) * h.w * hidden);
                    depthwise_row(dw, &h.data, h.w, &taps, dst);
                }
                // SAFETY: rows y0..y1 of image b are this chunk's alone.
                unsafe { self.project_rows(dws, Some(x), (b * oh + y0) * ow, o.0) };
            },
        );
        // SAFETY: the chunks partition the output rows of every image, and each chunk wrote
        // every value of its rows.
        unsafe { out.set_len(h.n * oh * ow * cout) };
        Feat::new(h.n, oh, ow, cout, out)
    }

    /// Whether all three layers are int8, so that the block runs on u8 codes from layer to
    /// layer ([`InvertedResidual::forward_int8`]).
    pub(crate) fn runs_int8(&self) -> bool {
        self.expand.as_ref().is_some_and(|e| e.int8.is_some())
            && self.depthwise.int8.is_some()
            && self.project.int8.is_some()
    }

    /// The int8 block's expand, depthwise and project layers, each with its int8 form.
    fn int8_layers(&self) -> [(&Conv, &crate::quant::Int8Conv); 3] {
        let expand = self.expand.as_ref().expect("an int8 block has an expand layer");
        [expand, &self.depthwise, &self.project]
            .map(|c| (c, c.int8.as_deref().expect("an int8 block's layers are int8")))
    }

    /// The int8 block: the expand layer writes the u8 codes the depthwise layer reads, and the
    /// depthwise layer those the projection reads, so the expanded maps stay bytes (a quarter
    /// of the f32 traffic) and are quantised in the epilogues, not in passes of their own.
    /// Each layer writes the codes the next would quantise its f32 output to: the same bytes
    /// and values as [`InvertedResidual::forward_ops`].
    pub(crate) fn forward_int8(&self, x: &Feat) -> Feat {
        let [(expand, qe), (dw, qd), (project, qp)] = self.int8_layers();
        let padded = (self.input_padding > 0).then(|| x.padded(self.input_padding));
        let input = padded.as_ref().unwrap_or(x);
        let (hidden, out) = (dw.cout, project.cout);
        let h = crate::profile::timed(
            || format!("  int8 expand {}->{hidden} at {}x{} to codes", x.c, input.h, input.w),
            || {
                let codes = CodeMap::quantize(input, qe.input, expand.pad);
                qe.run(
                    expand,
                    &codes,
                    Emit::Codes {
                        quant: qd.input,
                        pad: dw.pad,
                    },
                )
                .into_codes()
            },
        );
        let d = crate::profile::timed(
            || {
                format!(
                    "  int8 depthwise {hidden} at {}x{} s{} d{}",
                    h.h, h.w, dw.stride, dw.dilation
                )
            },
            || {
                qd.run(
                    dw,
                    &h,
                    Emit::Codes {
                        quant: qp.input,
                        pad: project.pad,
                    },
                )
                .into_codes()
            },
        );
        drop(h);
        let mut y = crate::profile::timed(
            || format!("  int8 project {hidden}->{out} at {}x{}", d.h, d.w),
            || qp.run(project, &d, Emit::F32).into_f32(),
        );
        if self.residual {
            y.add_assign(x);
        }
        y
    }

    /// Whether the int8 block runs fused ([`InvertedResidual::forward_int8_fused`]): its 1x1
    /// layers are plain GEMMs on code rows, and, as for the f32 block ([`FUSE_MIN_FLOATS`]),
    /// its expanded map is large or its expand layer thin. On MobileNetV2 at 688x512 (2-core
    /// AMD EPYC, VNNI) fusing the 1/16 map's blocks too (960 channels, 1.3 M codes) made no
    /// measurable difference.
    pub(crate) fn fuses_int8_on(&self, x: &Feat) -> bool {
        self.runs_int8()
            && self.project.pointwise()
            && self
                .expand
                .as_ref()
                .is_some_and(|e| e.pointwise() && (e.cin <= SHORT_EXPAND || self.large_expanded_map(x)))
    }

    /// The int8 block ([`InvertedResidual::forward_int8`]) in bands, as the f32 block fuses
    /// ([`InvertedResidual::forward_fused`]): each band quantises the input rows its step needs,
    /// expands them into a window of u8 codes (with the depthwise layer's zero-point padding),
    /// runs the int8 depthwise layer on the window into codes and projects those into the
    /// output. Neither expanded map goes through memory. The same kernels on the same bytes as
    /// [`InvertedResidual::forward_int8`]: the same values, bit for bit.
    pub(crate) fn forward_int8_fused(&self, x: &Feat) -> Feat {
        assert!(self.runs_int8(), "an int8 fused block needs int8 layers");
        let padded = (self.input_padding > 0).then(|| x.padded(self.input_padding));
        let src = padded.as_ref().unwrap_or(x);
        let dw = &self.depthwise;
        let (oh, ow) = dw.out_size(src.h, src.w);
        self.in_bands((src.n, oh, ow), Some(x), |b, ys, out| {
            self.band_int8((src, x), b, ys, (oh, ow), out)
        })
    }

    /// Output rows `y0..y1` of image `b` of [`InvertedResidual::forward_int8_fused`] into `out`
    /// (the whole output), from the (padded) block input `src` and the block's own input `skip`.
    fn band_int8(
        &self,
        (src, skip): (&Feat, &Feat),
        b: usize,
        (y0, y1): (usize, usize),
        (oh, ow): (usize, usize),
        out: *mut f32,
    ) {
        let [(expand, qe), (dw, qd), (project, qp)] = self.int8_layers();
        let (cin, hidden, cout) = (expand.cin, dw.cout, project.cout);
        let (cin4, c4) = (cin.next_multiple_of(4), hidden.next_multiple_of(4));
        // The depthwise input as a padded code map: rows of wp pixels, `pad` of them (and
        // `pad` whole rows above and below the image) the zero point.
        let (pad, stride, span) = (dw.pad, dw.stride, dw.dilation * (dw.k - 1) + 1);
        let (h, w) = (src.h, src.w);
        let wp = w + 2 * pad;
        let row_bytes = wp * c4;
        let by_cache = (WINDOW_CODES / row_bytes.max(1)).saturating_sub(span) / stride + 1;
        let step = by_cache.min(y1 - y0).max(1);
        let zero = qd.input.zero_point;
        let mut window = Window::new((step - 1) * stride + span, row_bytes, zero);
        let mut input_codes = vec![qe.input.zero_point; w * cin4];
        let mut depthwise = vec![qp.input.zero_point; step * ow * c4];
        let taps = crate::quant::depthwise_tap_offsets(dw, wp, c4);
        let mut expand_row = |y: usize, row: &mut [u8]| {
            if y < pad || y >= pad + h {
                row.fill(zero);
                return;
            }
            let at = (b * h + y - pad) * w * cin;
            crate::quant::quantize_pixels(&mut input_codes, &src.data[at..at + w * cin], cin, qe.input);
            // The row's padding columns hold the zero point already: the window starts so,
            // only the columns between are written, and rows move whole.
            let to = RowOut::Codes {
                ptr: row[pad * c4..].as_mut_ptr(),
                pixel: c4,
                quant: qd.input,
            };
            // SAFETY: the row holds w pixels of c4 bytes after its padding, this band's alone.
            unsafe { qe.pointwise_pixels(expand, &input_codes, cin4, to) };
        };
        let mut a = y0;
        while a < y1 {
            let c = (a + step).min(y1);
            // Padded rows a·stride.. of the depthwise input are those output rows a..c read.
            let lo = a * stride;
            let rows = window.slide((lo, (c - 1) * stride + span), |first, dst| {
                for (r, row) in dst.chunks_exact_mut(row_bytes).enumerate() {
                    expand_row(first + r, row);
                }
            });
            let codes = &mut depthwise[..(c - a) * ow * c4];
            for (r, dst) in codes.chunks_exact_mut(ow * c4).enumerate() {
                let first = ((a + r) * stride - lo) * row_bytes;
                let to = RowOut::Codes {
                    ptr: dst.as_mut_ptr(),
                    pixel: c4,
                    quant: qp.input,
                };
                // SAFETY: the row's ow pixels of c4 bytes are `dst`.
                unsafe { qd.depthwise_row(dw, (&rows[first..], wp, c4), &taps, to) };
            }
            let first = (b * oh + a) * ow;
            // SAFETY: rows a..c of image b are this band's alone (see `in_bands`); the
            // projection writes all their pixels x cout values.
            let dst = unsafe {
                let ptr = out.add(first * cout);
                qp.pointwise_pixels(project, codes, c4, RowOut::F32 { ptr, pixel: cout });
                std::slice::from_raw_parts_mut(ptr, (c - a) * ow * cout)
            };
            self.add_skip(dst, Some(skip), first);
            a = c;
        }
    }

    /// The block's name in the runtime profile (`MEMSEG_RUNTIME_PROFILE`).
    pub(crate) fn profile_label(&self, x: &Feat) -> String {
        self.label_at((x.h, x.w, x.c))
    }

    /// The name of the block fused after `stem` on `image` in the runtime profile.
    pub(crate) fn stem_profile_label(&self, stem: &Conv, image: &Feat) -> String {
        let (h, w) = stem.out_size(image.h, image.w);
        let at = self.label_at((h, w, stem.cout));
        format!("stem {}x{} s{} + {at}", stem.k, stem.k, stem.stride)
    }

    fn label_at(&self, (h, w, c): (usize, usize, usize)) -> String {
        let dw = &self.depthwise;
        format!(
            "inverted residual {h}x{w} {c}->{}->{} s{} d{}",
            dw.cout, self.project.cout, dw.stride, dw.dilation
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::lcg;
    use crate::conv::{Act, WinogradPolicy};
    use crate::exec::Native;

    fn conv(
        cout: usize,
        cin: usize,
        (k, groups): (usize, usize),
        (stride, dilation): (usize, usize),
        act: Act,
        (seed, padded): (u64, bool),
    ) -> Conv {
        let per_out = if groups > 1 { 1 } else { cin };
        let w = lcg(cout * per_out * k * k, seed);
        let bias = lcg(cout, seed + 1);
        let pad = if padded { dilation * (k - 1) / 2 } else { 0 };
        Conv::new(
            &w,
            Some(&bias),
            (cout, cin, k),
            groups,
            stride,
            dilation,
            pad,
            None,
            act,
            WinogradPolicy::Off,
        )
    }

    /// A block as MobileNetV2 builds it: no expand layer where `t` is 1; `official`: the block's
    /// input padded and the depthwise convolution unpadded.
    fn block(
        (cin, t, cout): (usize, usize, usize),
        (stride, dilation): (usize, usize),
        seed: u64,
        official: bool,
    ) -> InvertedResidual {
        let hidden = cin * t;
        InvertedResidual {
            expand: (t > 1).then(|| conv(hidden, cin, (1, 1), (1, 1), Act::Relu6, (seed, true))),
            depthwise: conv(
                hidden,
                hidden,
                (3, hidden),
                (stride, dilation),
                Act::Relu6,
                (seed + 2, !official),
            ),
            project: conv(cout, hidden, (1, 1), (1, 1), Act::None, (seed + 4, true)),
            residual: stride == 1 && cin == cout,
            input_padding: if official { dilation } else { 0 },
        }
    }

    /// A block as [`block`] builds it (expansion 6), its three layers quantised with the input
    /// ranges they see on an `n` x `h` x `w` input.
    fn int8_block(
        (cin, cout): (usize, usize),
        (stride, dilation): (usize, usize),
        official: bool,
        (n, h, w): (usize, usize, usize),
    ) -> InvertedResidual {
        use crate::quant::{ActQuant, Recorder};
        let mut b = block((cin, 6, cout), (stride, dilation), 5 + cin as u64, official);
        let x = Feat::new(n, h, w, cin, lcg(n * h * w * cin, 13).iter().map(|v| 4.0 * v).collect());
        let mut rec = Recorder::default();
        b.forward_ops(&mut rec, x);
        assert!(!b.runs_int8());
        for c in [b.expand.as_mut().unwrap(), &mut b.depthwise, &mut b.project] {
            let (lo, hi) = rec.ranges[&(&*c as *const Conv as usize)];
            c.quantize(ActQuant::from_range(lo, hi), false);
        }
        assert!(b.runs_int8());
        b
    }

    /// The fused pass, and where there is an expand layer the split one, against the three
    /// operators and the skip, on odd sizes, both strides, the dilations of MobileNetV2 at OS 8
    /// and 16, batches of 1 to 3, narrow maps whose windows hold one step and wide ones that
    /// slide over many (and split into many chunks), with and without the expand layer, in both
    /// variants (the official one pads the block's input).
    #[test]
    fn fused_block_matches_the_operators() {
        for &(cin, t, cout, stride, dilation, n, h, w, official) in &[
            (16, 6, 16, 1, 1, 1, 37, 29, false),
            (16, 6, 24, 2, 1, 1, 37, 29, false),
            (24, 6, 24, 1, 2, 3, 11, 13, false),
            (32, 6, 64, 2, 1, 3, 9, 8, false),
            (64, 6, 64, 1, 4, 1, 21, 17, false),
            (96, 6, 96, 1, 2, 1, 5, 7, false),
            (8, 6, 8, 1, 1, 2, 200, 150, false),
            (12, 6, 20, 2, 1, 1, 1, 1, false),
            (32, 1, 16, 1, 1, 1, 37, 29, false),
            (32, 1, 32, 1, 1, 2, 9, 11, false),
            (24, 1, 16, 2, 2, 1, 13, 10, false),
            (16, 6, 16, 1, 1, 1, 37, 29, true),
            (16, 6, 24, 2, 1, 2, 36, 30, true),
            (24, 6, 24, 1, 2, 3, 11, 13, true),
            (64, 6, 64, 1, 4, 1, 21, 17, true),
            (8, 6, 8, 1, 1, 2, 200, 150, true),
            (32, 1, 16, 1, 1, 1, 37, 29, true),
        ] {
            let b = block((cin, t, cout), (stride, dilation), 3 + cin as u64, official);
            assert!(b.fusable());
            let x = Feat::new(n, h, w, cin, lcg(n * h * w * cin, 11).iter().map(|v| 4.0 * v).collect());
            let want = b.forward_ops(&mut Native, x.clone());
            assert!(want.data.iter().any(|&v| v != 0.0));
            let mut passes = vec![("fused", b.forward_fused(&x))];
            if b.expand.is_some() {
                passes.push(("split", b.forward_split(&x)));
            }
            let dims = (want.n, want.h, want.w, want.c);
            let want: Vec<f64> = want.data.iter().map(|&v| f64::from(v)).collect();
            for (pass, got) in passes {
                assert_eq!((got.n, got.h, got.w, got.c), dims, "{pass}");
                let c = memseg_nn::compare::agreement(&got.data, &want);
                assert!(
                    c.relative < 1e-6,
                    "{pass} {cin}->{cout} s{stride} d{dilation} {n}x{h}x{w} official {official}: {c:?}"
                );
            }
        }
    }

    /// MobileNetV2's stem and first block fused give the stem's output and then the fused block
    /// bit for bit: the stem's shape (3x3, stride 2, 3 channels in), odd and even image sizes
    /// (windows of one step and of many), batches of 1 and 2, both strides of the block; it
    /// does not take blocks with an expand layer, a skip or the official padding, nor a stem
    /// the direct kernel does not run.
    #[test]
    fn stem_fused_with_the_first_block_is_the_two_passes() {
        for &(cout, stride, n, h, w) in &[
            (16, 1, 1, 37, 29),
            (16, 1, 2, 400, 300),
            (24, 2, 1, 36, 30),
            (16, 1, 1, 1, 1),
        ] {
            let stem = conv(32, 3, (3, 1), (2, 1), Act::Relu6, (5, true));
            let b = block((32, 1, cout), (stride, 1), 9, false);
            if !stem.runs_thin_input() {
                // A CPU without AVX2 and FMA runs the stem on im2col: nothing fuses.
                assert!(!b.fuses_after_stem(&stem));
                return;
            }
            assert!(b.fuses_after_stem(&stem));
            let image = Feat::new(n, h, w, 3, lcg(n * h * w * 3, 13).iter().map(|v| 2.0 * v).collect());
            let want = b.forward_fused(&stem.forward(&image));
            let got = b.forward_fused_after_stem(&stem, &image);
            assert_eq!((got.n, got.h, got.w, got.c), (want.n, want.h, want.w, want.c));
            let differing = crate::quant::tests::bits_differing(&got.data, &want.data);
            assert_eq!(
                differing, 0,
                "{cout} out, s{stride}, {n}x{h}x{w}: values whose bits differ"
            );
        }
        let stem = conv(32, 3, (3, 1), (2, 1), Act::Relu6, (5, true));
        assert!(
            !block((32, 6, 32), (1, 1), 9, false).fuses_after_stem(&stem),
            "an expand layer"
        );
        assert!(!block((32, 1, 32), (1, 1), 9, false).fuses_after_stem(&stem), "a skip");
        assert!(
            !block((32, 1, 16), (1, 1), 9, true).fuses_after_stem(&stem),
            "the official padding"
        );
        let wide = conv(32, 8, (3, 1), (2, 1), Act::Relu6, (5, true));
        assert!(
            !block((32, 1, 16), (1, 1), 9, false).fuses_after_stem(&wide),
            "an 8-channel stem"
        );
    }

    /// With all three layers int8, the block on u8 codes gives the three int8 operators' floats
    /// bit for bit: strides, dilations, both variants, a batch of 2, and the skip.
    #[test]
    fn int8_block_is_the_int8_operators() {
        for &(cin, cout, stride, dilation, n, h, w, official) in &[
            (64, 64, 1, 1, 1, 9, 11, false),
            (64, 96, 2, 1, 2, 10, 13, false),
            (96, 96, 1, 2, 1, 7, 6, false),
            (64, 64, 1, 4, 1, 11, 9, true),
            (80, 48, 1, 2, 2, 6, 8, true),
        ] {
            let case = format!("{cin}->{cout} s{stride} d{dilation} {n}x{h}x{w} official {official}");
            let b = int8_block((cin, cout), (stride, dilation), official, (n, h, w));
            let x = Feat::new(n, h, w, cin, lcg(n * h * w * cin, 13).iter().map(|v| 4.0 * v).collect());
            let want = b.forward_ops(&mut Native, x.clone());
            let got = b.forward_int8(&x);
            assert_eq!((got.n, got.h, got.w, got.c), (want.n, want.h, want.w, want.c), "{case}");
            let differing = crate::quant::tests::bits_differing(&got.data, &want.data);
            assert_eq!(differing, 0, "{case}: {differing} of {} values differ", got.data.len());
            assert!(got.data.iter().any(|&v| v != 0.0), "{case}");
        }
    }

    /// The int8 block in bands gives the int8 operators' values bit for bit: the thin blocks of
    /// the large maps and a wide one, strides, dilations, both variants, batches of 1 to 3, narrow
    /// maps whose window holds one step and tall ones that slide over many, the skip.
    #[test]
    fn int8_fused_block_is_the_int8_block() {
        use crate::quant::tests::bits_differing;
        for &(cin, cout, stride, dilation, n, h, w, official) in &[
            (16, 24, 2, 1, 1, 37, 29, false),
            (24, 24, 1, 1, 2, 40, 33, false),
            (24, 32, 2, 1, 1, 9, 8, false),
            (32, 32, 1, 2, 3, 11, 13, false),
            (64, 64, 1, 4, 1, 21, 17, false),
            (16, 16, 1, 1, 1, 300, 40, false),
            (17, 20, 1, 1, 2, 19, 23, false),
            (16, 16, 1, 1, 1, 37, 29, true),
            (24, 32, 2, 1, 2, 36, 30, true),
            (32, 32, 1, 2, 1, 11, 13, true),
            (20, 20, 2, 1, 1, 1, 1, false),
        ] {
            let case = format!("{cin}->{cout} s{stride} d{dilation} {n}x{h}x{w} official {official}");
            let b = int8_block((cin, cout), (stride, dilation), official, (n, h, w));
            let x = Feat::new(n, h, w, cin, lcg(n * h * w * cin, 17).iter().map(|v| 4.0 * v).collect());
            let want = b.forward_int8(&x);
            let got = b.forward_int8_fused(&x);
            assert_eq!((got.n, got.h, got.w, got.c), (want.n, want.h, want.w, want.c), "{case}");
            let differing = bits_differing(&got.data, &want.data);
            assert_eq!(differing, 0, "{case}: {differing} of {} values differ", got.data.len());
            assert!(got.data.iter().any(|&v| v != 0.0), "{case}");
        }
    }

    #[test]
    fn blocks_with_other_layers_are_not_fused() {
        let mut b = block((16, 6, 16), (1, 1), 1, false);
        b.project = conv(16, 96, (3, 1), (1, 1), Act::None, (7, true));
        assert!(!b.fusable());
    }
}
