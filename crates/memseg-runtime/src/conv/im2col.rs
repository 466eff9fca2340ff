//! General convolutions as im2col + GEMM: small reductions (1x1, the stems, MobileNetV2's thin
//! layers) in per-thread chunks of output rows, large ones in bounded tiles with a parallel GEMM.

use super::Conv;
use super::fused_gemm::gemm_bias_act;
use super::gemm::gemm_rows;
use crate::tensor::Feat;

/// Reductions up to this size, and every 1x1 stride-1 convolution (a GEMM straight on the
/// input), take the row-chunk path ([`Conv::forward_row_chunks`]).
pub(super) const SMALL_K: usize = 1024;
/// Output rows per chunk there: at most about 2 MB of im2col and 1 MB of output per thread (so
/// the epilogue finds the chunk in cache), between 64 and 4096 rows.
fn row_chunk(k: usize, cout: usize) -> usize {
    ((1 << 19) / k.max(1)).min((1 << 18) / cout.max(1)).clamp(64, 4096)
}

/// Rows of im2col per GEMM tile: bounds the column buffer to about 8 MB (tiles of a few hundred
/// rows still let the GEMM pack the weights once per tile and keep both threads busy).
pub(super) fn tile_rows(k: usize) -> usize {
    ((1 << 21) / k.max(1)).clamp(256, 16384)
}

impl Conv {
    /// Convolutions with a small reduction (1x1, the 3-channel stems, MobileNetV2's thin
    /// layers) are memory-bound: each thread takes chunks of output rows and does im2col (when
    /// needed), a serial GEMM and the bias/activation epilogue while the chunk is in cache (in
    /// the same pass where the weights are packed in panels: [`gemm_bias_act`]), so the output
    /// is written once. The output is never zero-filled: every element is written.
    pub(super) fn forward_row_chunks(&self, x: &Feat) -> Feat {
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
        crate::pool::chunks_mut(&mut data.spare_capacity_mut()[..rows * c], chunk * c, |i, dst| {
            let start = i * chunk;
            let m = dst.len() / c;
            let dst_ptr = dst.as_mut_ptr() as *mut f32;
            let (bias, act) = (&self.bias, self.act);
            if direct {
                let rows = &x.data[start * kk..(start + m) * kk];
                gemm_bias_act((rows, m, kk), self.gemm_weights(), (bias, act), dst_ptr);
            } else {
                let mut col = vec![0.0f32; m * kk];
                for (r, d) in col.chunks_exact_mut(kk).enumerate() {
                    self.im2col_row_all(x, oh, ow, start + r, d);
                }
                gemm_bias_act((&col, m, kk), self.gemm_weights(), (bias, act), dst_ptr);
            }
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
    pub(super) fn im2col_row(&self, x: &Feat, oh: usize, ow: usize, row: usize, live: &[usize], dst: &mut [f32]) {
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

    /// Undilated convolutions with a large reduction: im2col in tiles, each a parallel GEMM.
    /// (Dilated ones, where whole taps meet only padding, take [`Conv::forward_rectangles`].)
    pub(super) fn forward_im2col(&self, x: &Feat) -> Feat {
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
            crate::pool::chunks_mut(col, kk, |r, dst| self.im2col_row_all(x, oh, ow, start + r, dst));
            let dst = &mut out.data[start * self.cout..(start + m) * self.cout];
            gemm_rows(col, m, kk, &self.weight, self.cout, dst);
            self.epilogue(dst);
            start += m;
        }
        out
    }
}
