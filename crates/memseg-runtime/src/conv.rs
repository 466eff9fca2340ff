//! Convolutions with BatchNorm folded in and the activation applied in the same pass as the
//! bias: general ones as im2col (in bounded row tiles) + GEMM against weights packed once, 1x1
//! stride-1 ones as a GEMM straight on the NHWC input, depthwise ones by a direct kernel over
//! contiguous channels, stride-1 3x3 ones as Winograd ([`crate::winograd`]). Dilated ones
//! multiply only the taps in bounds, rectangle by rectangle of the output.

use crate::tensor::{Feat, SendPtr};
use crate::winograd::{Tile, Winograd};
use rayon::prelude::*;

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
    /// where `winograd` holds the weights instead.
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub act: Act,
    /// Stride-1 3x3 convolutions: the weights in the Winograd domain as well.
    pub winograd: Option<Winograd>,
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
const WINOGRAD_MAX_DILATION: usize = 6;

/// Reductions up to this size, and every 1x1 stride-1 convolution (a GEMM straight on the
/// input), take the row-chunk path ([`Conv::forward_row_chunks`]).
const SMALL_K: usize = 1024;
/// Output rows per chunk there: at most about 2 MB of im2col and 1 MB of output per thread (so
/// the epilogue finds the chunk in cache), between 64 and 4096 rows.
fn row_chunk(k: usize, cout: usize) -> usize {
    ((1 << 19) / k.max(1)).min((1 << 18) / cout.max(1)).clamp(64, 4096)
}

/// Rows of im2col per GEMM tile: bounds the column buffer to about 8 MB (tiles of a few hundred
/// rows still let the GEMM pack the weights once per tile and keep both threads busy).
fn tile_rows(k: usize) -> usize {
    ((1 << 21) / k.max(1)).clamp(256, 16384)
}

/// A piece of one rectangle of [`Conv::forward_rectangles`]: the output rows and columns of the
/// rectangle with their live-tap masks, and the piece's pixels (`start..start + len` in the
/// rectangle's N x rows x columns order).
struct Rectangle {
    ys: (usize, usize, u64),
    xs: (usize, usize, u64),
    start: usize,
    len: usize,
}

impl Rectangle {
    /// Live taps times pixels: the order the pieces are handed out in.
    fn work(&self) -> usize {
        (self.ys.2.count_ones() * self.xs.2.count_ones()) as usize * self.len
    }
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
        let mut weight = vec![0.0; taps * per_out * cout];
        for co in 0..cout {
            for ci in 0..per_out {
                for t in 0..taps {
                    let v = w_oihw[(co * per_out + ci) * taps + t] * scale[co];
                    let dst = if depthwise {
                        t * cout + co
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
        let winograd = winograd
            .tile(cin, cout)
            .filter(|_| {
                k == 3
                    && stride == 1
                    && !depthwise
                    && dilation <= WINOGRAD_MAX_DILATION
                    && cin.min(cout) >= WINOGRAD_MIN_CHANNELS
            })
            .map(|t| Winograd::new(&weight, cin, cout, t));
        // The transformed weights replace the plain ones: keeping both would cost their memory
        // twice for nothing (the export compiles with `WinogradPolicy::Off`).
        let weight = if winograd.is_some() { Vec::new() } else { weight };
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
        }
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
                let wino = if self.winograd.is_some() { " winograd" } else { "" };
                format!("{kind} {0}x{0} s{1} d{2}{wino}", self.k, self.stride, self.dilation)
            },
            || self.forward_untimed(x),
        )
    }

    fn forward_untimed(&self, x: &Feat) -> Feat {
        assert_eq!(x.c, self.cin, "conv input channels");
        if let Some(w) = &self.winograd {
            w.forward(x, self.dilation, self.pad, &self.bias, self.act)
        } else if self.depthwise {
            self.forward_depthwise(x)
        } else if self.k * self.k * self.cin <= SMALL_K || self.pointwise() {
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
        rows.par_chunks_mut(c * 64)
            .for_each(|chunk| epilogue_rows(chunk, bias, act));
    }

    /// Convolutions with a small reduction (1x1, the 3-channel stems, MobileNetV2's thin
    /// layers) are memory-bound: each thread takes chunks of output rows and does im2col (when
    /// needed), a serial GEMM and the bias/activation epilogue while the chunk is in cache, so
    /// the output is written once. The output is never zero-filled: every element is written.
    fn forward_row_chunks(&self, x: &Feat) -> Feat {
        let (oh, ow) = self.out_size(x.h, x.w);
        let rows = x.n * oh * ow;
        let taps = self.k * self.k;
        let kk = taps * self.cin;
        let direct = self.pointwise();
        let c = self.cout;
        // Equal chunks, as many as a multiple of the threads: 1376 rows in chunks of at most
        // 1024 would leave one thread a third of the other's work.
        let threads = rayon::current_num_threads().max(1);
        let chunks = rows.div_ceil(row_chunk(kk, c)).div_ceil(threads) * threads;
        let chunk = rows.div_ceil(chunks).max(1);
        let mut data: Vec<f32> = Vec::with_capacity(rows * c);
        data.spare_capacity_mut()[..rows * c]
            .par_chunks_mut(chunk * c)
            .enumerate()
            .for_each(|(i, dst)| {
                let start = i * chunk;
                let m = dst.len() / c;
                let dst_ptr = dst.as_mut_ptr() as *mut f32;
                if direct {
                    gemm_raw(
                        &x.data[start * kk..(start + m) * kk],
                        m,
                        kk,
                        &self.weight,
                        c,
                        dst_ptr,
                        false,
                    );
                } else {
                    let mut col = vec![0.0f32; m * kk];
                    for (r, d) in col.chunks_exact_mut(kk).enumerate() {
                        self.im2col_row_all(x, oh, ow, start + r, d);
                    }
                    gemm_raw(&col, m, kk, &self.weight, c, dst_ptr, false);
                }
                // SAFETY: the GEMM above wrote all m x c elements of this chunk.
                let out = unsafe { std::slice::from_raw_parts_mut(dst_ptr, m * c) };
                epilogue_rows(out, &self.bias, self.act);
            });
        // SAFETY: every chunk of the first rows * c elements was written above.
        unsafe { data.set_len(rows * c) };
        Feat::new(x.n, oh, ow, c, data)
    }

    /// One im2col row (output pixel `row`) over all taps. Without dilation the k taps of one
    /// kernel row read k neighbouring pixels, one contiguous run of k·cin values in NHWC (and
    /// in the packed weights' K order), copied at once where the run is inside the image: the
    /// 7x7 stem on 3 channels copies 7 runs of 21 values instead of 49 of 3.
    #[inline]
    fn im2col_row_all(&self, x: &Feat, oh: usize, ow: usize, row: usize, dst: &mut [f32]) {
        let (b, rem) = (row / (oh * ow), row % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        let run = self.k * self.cin;
        for ky in 0..self.k {
            let d = &mut dst[ky * run..(ky + 1) * run];
            let (iy, ix0) = self.source(oy, ox, ky * self.k);
            let row_in = iy >= 0 && (iy as usize) < x.h;
            if row_in && self.dilation == 1 && ix0 >= 0 && ix0 as usize + self.k <= x.w {
                let s = ((b * x.h + iy as usize) * x.w + ix0 as usize) * x.c;
                d.copy_from_slice(&x.data[s..s + run]);
            } else if !row_in {
                d.fill(0.0);
            } else {
                for kx in 0..self.k {
                    let (_, ix) = self.source(oy, ox, ky * self.k + kx);
                    let dd = &mut d[kx * self.cin..(kx + 1) * self.cin];
                    if ix >= 0 && (ix as usize) < x.w {
                        let s = ((b * x.h + iy as usize) * x.w + ix as usize) * x.c;
                        dd.copy_from_slice(&x.data[s..s + x.c]);
                    } else {
                        dd.fill(0.0);
                    }
                }
            }
        }
    }

    /// One im2col row (output pixel `row`) over the taps `live`.
    #[inline]
    fn im2col_row(&self, x: &Feat, oh: usize, ow: usize, row: usize, live: &[usize], dst: &mut [f32]) {
        let (b, rem) = (row / (oh * ow), row % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        for (j, &t) in live.iter().enumerate() {
            let (iy, ix) = self.source(oy, ox, t);
            let d = &mut dst[j * self.cin..(j + 1) * self.cin];
            if iy >= 0 && ix >= 0 && (iy as usize) < x.h && (ix as usize) < x.w {
                let s = ((b * x.h + iy as usize) * x.w + ix as usize) * x.c;
                d.copy_from_slice(&x.data[s..s + x.c]);
            } else {
                d.fill(0.0);
            }
        }
    }

    /// A 1x1 stride-1 convolution without padding: a GEMM straight on the NHWC input.
    pub(crate) fn pointwise(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0
    }

    /// Output ranges along one axis (input length `len`, output length `out`) on which the set
    /// of in-bounds kernel offsets is constant: `(start, end, mask)`, bit `i` of the mask for
    /// offset `i`.
    fn axis_ranges(&self, len: usize, out: usize) -> Vec<(usize, usize, u64)> {
        let mask = |o: usize| -> u64 {
            (0..self.k)
                .filter(|&i| {
                    let p = (o * self.stride + i * self.dilation) as isize - self.pad as isize;
                    p >= 0 && (p as usize) < len
                })
                .fold(0, |m, i| m | 1 << i)
        };
        let mut ranges: Vec<(usize, usize, u64)> = Vec::new();
        for o in 0..out {
            let m = mask(o);
            match ranges.last_mut() {
                Some(last) if last.2 == m => last.1 = o + 1,
                _ => ranges.push((o, o + 1, m)),
            }
        }
        ranges
    }

    /// Dilated convolutions (the ASPP's 12 and 18 on a 43x32 map, where about half of all taps
    /// read padding): the output is cut into rectangles on which the same taps are in bounds,
    /// and each rectangle multiplies only those, as one GEMM per kernel row over its run of
    /// in-bounds columns, accumulated. Its im2col has no padding left to fill.
    ///
    /// The rectangles are small (nine of 96 to 228 pixels there), so they run side by side,
    /// cut into pieces of rows, each piece a serial GEMM on one thread: a parallel GEMM per
    /// rectangle spent much of its time splitting and synchronising.
    fn forward_rectangles(&self, x: &Feat) -> Feat {
        assert!(self.k <= 64, "kernel sides up to 64");
        let (oh, ow) = self.out_size(x.h, x.w);
        let cout = self.cout;
        let mut pieces: Vec<Rectangle> = Vec::new();
        let piece_rows = (x.n * oh * ow)
            .div_ceil(4 * rayon::current_num_threads().max(1))
            .max(64);
        for &(y0, y1, ymask) in &self.axis_ranges(x.h, oh) {
            for &(x0, x1, xmask) in &self.axis_ranges(x.w, ow) {
                let live = (ymask.count_ones() * xmask.count_ones()) as usize;
                let pixels = x.n * (y1 - y0) * (x1 - x0);
                let rows = tile_rows((live * self.cin).max(1)).min(piece_rows);
                for start in (0..pixels).step_by(rows) {
                    pieces.push(Rectangle {
                        ys: (y0, y1, ymask),
                        xs: (x0, x1, xmask),
                        start,
                        len: rows.min(pixels - start),
                    });
                }
            }
        }
        // The largest pieces first, so that the threads finish together.
        pieces.sort_by_key(|p| std::cmp::Reverse(p.work()));
        let mut out: Vec<f32> = Vec::with_capacity(x.n * oh * ow * cout);
        let out_ptr = SendPtr(out.as_mut_ptr());
        pieces.par_iter().with_max_len(1).for_each(|p| {
            let o = &out_ptr;
            self.rectangle_piece(x, (oh, ow), p, o.0);
        });
        // SAFETY: the rectangles partition the output, their pieces partition each rectangle's
        // pixels, and every piece wrote all cout values of each of its pixels.
        unsafe { out.set_len(x.n * oh * ow * cout) };
        Feat::new(x.n, oh, ow, cout, out)
    }

    /// One piece of a rectangle of [`Conv::forward_rectangles`], on the calling thread, written
    /// into `out` (the N x oh x ow x cout output).
    fn rectangle_piece(&self, x: &Feat, (oh, ow): (usize, usize), p: &Rectangle, out: *mut f32) {
        let ((y0, y1, ymask), (x0, x1, xmask)) = (p.ys, p.xs);
        let (cin, cout) = (self.cin, self.cout);
        let rw = x1 - x0;
        let rh = y1 - y0;
        let kys: Vec<usize> = (0..self.k).filter(|i| ymask >> i & 1 == 1).collect();
        let kxs: Vec<usize> = (0..self.k).filter(|i| xmask >> i & 1 == 1).collect();
        let live: Vec<usize> = kys
            .iter()
            .flat_map(|ky| kxs.iter().map(move |kx| ky * self.k + kx))
            .collect();
        let kk = live.len() * cin;
        // (column of the im2col row, first weight row, length) of each contiguous run.
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for (j, &t) in live.iter().enumerate() {
            match runs.last_mut() {
                Some(r) if r.1 + r.2 == t * cin && r.0 + r.2 == j * cin => r.2 += cin,
                _ => runs.push((j * cin, t * cin, cin)),
            }
        }
        let m = p.len;
        // Pixel r of the piece: image, row and column in the output.
        let at = |r: usize| {
            let (b, rem) = ((p.start + r) / (rh * rw), (p.start + r) % (rh * rw));
            (b, y0 + rem / rw, x0 + rem % rw)
        };
        let mut col = vec![0.0f32; m * kk];
        if kk > 0 {
            for (r, dst) in col.chunks_exact_mut(kk).enumerate() {
                let (b, oy, ox) = at(r);
                self.im2col_row(x, oh, ow, (b * oh + oy) * ow + ox, &live, dst);
            }
        }
        let mut acc = vec![0.0f32; m * cout];
        for (i, &(c0, w0, len)) in runs.iter().enumerate() {
            // SAFETY: col holds m rows of kk values (c0 + len <= kk), the weights K x cout rows
            // (w0 + len <= K), acc m x cout values.
            unsafe {
                gemm_strided(
                    (m, cout, len),
                    (acc.as_mut_ptr(), cout, i > 0),
                    (col.as_ptr().add(c0), kk),
                    (self.weight.as_ptr().add(w0 * cout), cout),
                    false,
                )
            };
        }
        epilogue_rows(&mut acc, &self.bias, self.act);
        for (r, px) in acc.chunks_exact(cout).enumerate() {
            let (b, oy, ox) = at(r);
            let o = ((b * oh + oy) * ow + ox) * cout;
            // SAFETY: out holds N x oh x ow x cout values, and this pixel belongs to this piece
            // alone (see `forward_rectangles`).
            unsafe { std::ptr::copy_nonoverlapping(px.as_ptr(), out.add(o), cout) };
        }
    }

    /// Undilated convolutions with a large reduction: im2col in tiles, each a parallel GEMM.
    /// (Dilated ones, where whole taps meet only padding, take [`Conv::forward_rectangles`].)
    fn forward_im2col(&self, x: &Feat) -> Feat {
        let (oh, ow) = self.out_size(x.h, x.w);
        let mut out = Feat::zeros(x.n, oh, ow, self.cout);
        let rows = x.n * oh * ow;
        let kk = self.k * self.k * self.cin;
        let tile = tile_rows(kk).min(rows);
        let mut col = vec![0.0f32; tile * kk];
        let mut start = 0;
        while start < rows {
            let m = tile.min(rows - start);
            let col = &mut col[..m * kk];
            col.par_chunks_mut(kk)
                .enumerate()
                .for_each(|(r, dst)| self.im2col_row_all(x, oh, ow, start + r, dst));
            let dst = &mut out.data[start * self.cout..(start + m) * self.cout];
            gemm_rows(col, m, kk, &self.weight, self.cout, dst);
            self.epilogue(dst);
            start += m;
        }
        out
    }

    /// Input position of tap `t` for output pixel (oy, ox), before bounds checks.
    #[inline]
    fn source(&self, oy: usize, ox: usize, t: usize) -> (isize, isize) {
        let (ky, kx) = (t / self.k, t % self.k);
        (
            (oy * self.stride + ky * self.dilation) as isize - self.pad as isize,
            (ox * self.stride + kx * self.dilation) as isize - self.pad as isize,
        )
    }

    fn forward_depthwise(&self, x: &Feat) -> Feat {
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
    /// `v = act(v + bias)` over rows of `bias.len()` channels.
    pub(crate) fn epilogue_rows(rows: &mut [f32], bias: &[f32], act: Act) {
        for px in rows.chunks_exact_mut(bias.len()) {
            for (v, b) in px.iter_mut().zip(bias) {
                *v = act.apply(*v + b);
            }
        }
    }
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

/// `dst (+)= lhs · rhs` for row-major matrices with row strides: `(m, n, k)`, `(dst, its row
/// stride, accumulate)`, `(lhs, its row stride)`, `(rhs, its row stride)`, on the rayon pool
/// when `parallel`.
///
/// # Safety
/// Each pointer covers its matrix at its stride, and nothing else accesses `dst`'s elements
/// during the call.
pub(crate) unsafe fn gemm_strided(
    (m, n, k): (usize, usize, usize),
    (dst, dst_rs, accumulate): (*mut f32, usize, bool),
    (lhs, lhs_rs): (*const f32, usize),
    (rhs, rhs_rs): (*const f32, usize),
    parallel: bool,
) {
    let threads = if parallel {
        gemm::Parallelism::Rayon(rayon::current_num_threads())
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the caller's contract. With `accumulate`, dst = 1·dst + 1·lhs·rhs; without,
    // dst = lhs·rhs and dst is only written.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs,
            1,
            lhs_rs as isize,
            rhs,
            1,
            rhs_rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            threads,
        );
    }
}

/// `dst[m x n] = lhs[m x k] * rhs[k x n]`, all row-major.
pub fn gemm_rows(lhs: &[f32], m: usize, k: usize, rhs: &[f32], n: usize, dst: &mut [f32]) {
    assert!(dst.len() >= m * n, "gemm destination size");
    gemm_raw(lhs, m, k, rhs, n, dst.as_mut_ptr(), m * n * k >= 1 << 18);
}

/// [`gemm_rows`] into a raw destination of at least m x n elements (which may be uninitialised:
/// every element is written), optionally on the rayon pool.
pub(crate) fn gemm_raw(lhs: &[f32], m: usize, k: usize, rhs: &[f32], n: usize, dst: *mut f32, parallel: bool) {
    assert!(lhs.len() >= m * k && rhs.len() >= k * n, "gemm operand sizes");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for i in 0..m * n {
            // SAFETY: dst holds at least m x n elements (callers' contract).
            unsafe { dst.add(i).write(0.0) };
        }
        return;
    }
    // SAFETY: lhs and rhs hold the m x k and k x n row-major matrices (checked above), dst at
    // least m x n elements that nothing else accesses during the call (callers' contract).
    unsafe {
        gemm_strided(
            (m, n, k),
            (dst, n, false),
            (lhs.as_ptr(), k),
            (rhs.as_ptr(), n),
            parallel,
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn lcg(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    /// The convolution in float64, straight from the definition (OIHW weights, NHWC maps).
    pub(crate) fn direct_f64(
        x: &Feat,
        w: &[f32],
        bias: &[f32],
        cout: usize,
        d: usize,
        pad: usize,
        act: Act,
    ) -> Vec<f64> {
        let (oh, ow) = (x.h + 2 * pad - 2 * d, x.w + 2 * pad - 2 * d);
        let mut out = Vec::with_capacity(x.n * oh * ow * cout);
        for b in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for co in 0..cout {
                        let mut s = bias[co] as f64;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = (
                                    (oy + ky * d) as isize - pad as isize,
                                    (ox + kx * d) as isize - pad as isize,
                                );
                                if iy < 0 || ix < 0 || iy as usize >= x.h || ix as usize >= x.w {
                                    continue;
                                }
                                let px = ((b * x.h + iy as usize) * x.w + ix as usize) * x.c;
                                for ci in 0..x.c {
                                    s += x.data[px + ci] as f64 * w[((co * x.c + ci) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                        out.push(match act {
                            Act::None => s,
                            Act::Relu => s.max(0.0),
                            Act::Relu6 => s.clamp(0.0, 6.0),
                        });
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
            let w_oihw = lcg(cout * cin * 9, 5 + d as u64);
            let bias = lcg(cout, 9);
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
            assert!(conv.winograd.is_none() && 9 * cin > SMALL_K);
            let x = Feat {
                n: 2,
                h,
                w,
                c: cin,
                data: lcg(2 * h * w * cin, 13),
            };
            let got = conv.forward(&x);
            let c = memseg_nn::compare::agreement(&got.data, &direct_f64(&x, &w_oihw, &bias, cout, d, pad, act));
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
