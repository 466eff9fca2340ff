//! Dilated convolutions with a large reduction, rectangle by rectangle of the output: each
//! rectangle multiplies only the taps that are in bounds on it.

use super::Conv;
use super::gemm::{epilogue_rows, gemm_strided};
use super::im2col::tile_rows;
use crate::tensor::{Feat, SendPtr};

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
    /// Output ranges along one axis (input length `len`, output length `out`) on which the set
    /// of in-bounds kernel offsets is constant: `(start, end, mask)`, bit `i` of the mask for
    /// offset `i`.
    pub(super) fn axis_ranges(&self, len: usize, out: usize) -> Vec<(usize, usize, u64)> {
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
    pub(super) fn forward_rectangles(&self, x: &Feat) -> Feat {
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
        crate::pool::for_each(pieces.len(), |i| {
            let o = &out_ptr;
            self.rectangle_piece(x, (oh, ow), &pieces[i], o.0);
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
}
