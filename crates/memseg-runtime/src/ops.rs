//! The non-convolution operators, on NHWC maps: max pooling, average pooling, bilinear resizing
//! (and the final resize fused with the argmax), DANet's two attentions, the memory read.

use crate::conv::gemm_rows;
use crate::tensor::Feat;
use rayon::prelude::*;

/// 3x3 max pooling, stride 2, padding 1 (the ResNet stem's), padding never wins.
pub fn max_pool_3x3_s2(x: &Feat) -> Feat {
    let (oh, ow) = ((x.h + 2 - 3) / 2 + 1, (x.w + 2 - 3) / 2 + 1);
    let c = x.c;
    let mut out = Feat::zeros(x.n, oh, ow, c);
    out.data.par_chunks_mut(ow * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / oh, row % oh);
        for ox in 0..ow {
            let acc = &mut dst[ox * c..(ox + 1) * c];
            acc.fill(f32::NEG_INFINITY);
            for dy in 0..3 {
                let iy = (oy * 2 + dy) as isize - 1;
                if iy < 0 || iy as usize >= x.h {
                    continue;
                }
                for dx in 0..3 {
                    let ix = (ox * 2 + dx) as isize - 1;
                    if ix < 0 || ix as usize >= x.w {
                        continue;
                    }
                    let s = ((b * x.h + iy as usize) * x.w + ix as usize) * c;
                    for (a, v) in acc.iter_mut().zip(&x.data[s..s + c]) {
                        *a = a.max(*v);
                    }
                }
            }
        }
    });
    out
}

/// Adaptive average pooling to `bins x bins` (PyTorch's bin edges: floor(i*H/b), ceil((i+1)*H/b)).
pub fn adaptive_avg_pool(x: &Feat, bins: usize) -> Feat {
    let c = x.c;
    let mut out = Feat::zeros(x.n, bins, bins, c);
    for b in 0..x.n {
        for by in 0..bins {
            let (y0, y1) = (by * x.h / bins, ((by + 1) * x.h).div_ceil(bins));
            for bx in 0..bins {
                let (x0, x1) = (bx * x.w / bins, ((bx + 1) * x.w).div_ceil(bins));
                let dst = &mut out.data[((b * bins + by) * bins + bx) * c..((b * bins + by) * bins + bx + 1) * c];
                for iy in y0..y1 {
                    for ix in x0..x1 {
                        let s = ((b * x.h + iy) * x.w + ix) * c;
                        for (a, v) in dst.iter_mut().zip(&x.data[s..s + c]) {
                            *a += v;
                        }
                    }
                }
                let inv = 1.0 / ((y1 - y0) * (x1 - x0)) as f32;
                for a in dst.iter_mut() {
                    *a *= inv;
                }
            }
        }
    }
    out
}

/// Source taps of bilinear resizing along one axis: (i0, i1, weight of i1), as PyTorch and Burn
/// compute them (align_corners = false: half-pixel centres clamped at 0).
pub fn taps(input: usize, output: usize, align_corners: bool) -> Vec<(usize, usize, f32)> {
    (0..output)
        .map(|o| {
            let src = if align_corners {
                if output > 1 {
                    o as f64 * (input - 1) as f64 / (output - 1) as f64
                } else {
                    0.0
                }
            } else {
                ((o as f64 + 0.5) * input as f64 / output as f64 - 0.5).max(0.0)
            };
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

pub fn resize_bilinear(x: &Feat, oh: usize, ow: usize, align_corners: bool) -> Feat {
    if (oh, ow) == (x.h, x.w) {
        return x.clone();
    }
    let (ty, tx) = (taps(x.h, oh, align_corners), taps(x.w, ow, align_corners));
    let c = x.c;
    let mut out = Feat::zeros(x.n, oh, ow, c);
    out.data.par_chunks_mut(ow * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / oh, row % oh);
        let (y0, y1, fy) = ty[oy];
        let r0 = &x.data[(b * x.h + y0) * x.w * c..(b * x.h + y0 + 1) * x.w * c];
        let r1 = &x.data[(b * x.h + y1) * x.w * c..(b * x.h + y1 + 1) * x.w * c];
        for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
            let d = &mut dst[ox * c..(ox + 1) * c];
            let (a, bb) = (&r0[x0 * c..(x0 + 1) * c], &r0[x1 * c..(x1 + 1) * c]);
            let (cc, dd) = (&r1[x0 * c..(x0 + 1) * c], &r1[x1 * c..(x1 + 1) * c]);
            for k in 0..c {
                let top = a[k] + (bb[k] - a[k]) * fx;
                let bot = cc[k] + (dd[k] - cc[k]) * fx;
                d[k] = top + (bot - top) * fy;
            }
        }
    });
    out
}

/// The final bilinear resize of the logits fused with the argmax: full-size logits are never
/// stored. Returns one class id per pixel, row-major per image.
pub fn resize_argmax(x: &Feat, oh: usize, ow: usize, align_corners: bool) -> Vec<u8> {
    let (ty, tx) = (taps(x.h, oh, align_corners), taps(x.w, ow, align_corners));
    let c = x.c;
    let mut out = vec![0u8; x.n * oh * ow];
    out.par_chunks_mut(ow).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / oh, row % oh);
        let (y0, y1, fy) = ty[oy];
        let r0 = &x.data[(b * x.h + y0) * x.w * c..(b * x.h + y0 + 1) * x.w * c];
        let r1 = &x.data[(b * x.h + y1) * x.w * c..(b * x.h + y1 + 1) * x.w * c];
        resize_argmax_row(r0, r1, fy, &tx, c, dst);
    });
    out
}

crate::simd::multiversion! {
    /// One output row of [`resize_argmax`] between input rows `r0` and `r1`: the class values
    /// of a pixel are interpolated together (vectorised), then scanned for the first maximum.
    fn resize_argmax_row(r0: &[f32], r1: &[f32], fy: f32, tx: &[(usize, usize, f32)], c: usize, dst: &mut [u8]) {
        let mut v = vec![0.0f32; c];
        for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
            let (a0, a1) = (&r0[x0 * c..x0 * c + c], &r0[x1 * c..x1 * c + c]);
            let (b0, b1) = (&r1[x0 * c..x0 * c + c], &r1[x1 * c..x1 * c + c]);
            for k in 0..c {
                let top = a0[k] + (a1[k] - a0[k]) * fx;
                let bot = b0[k] + (b1[k] - b0[k]) * fx;
                v[k] = top + (bot - top) * fy;
            }
            let (mut best, mut arg) = (f32::NEG_INFINITY, 0usize);
            for (k, &val) in v.iter().enumerate() {
                if val > best {
                    best = val;
                    arg = k;
                }
            }
            dst[ox] = arg as u8;
        }
    }
}

/// Softmax of each row of a row-major matrix, in place.
pub fn softmax_rows(m: &mut [f32], cols: usize) {
    m.par_chunks_mut(cols).for_each(|row| softmax_rows_serial(row, cols));
}

/// [`softmax_rows`] on the calling thread.
fn softmax_rows_serial(m: &mut [f32], cols: usize) {
    for row in m.chunks_exact_mut(cols) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for v in row.iter_mut() {
            *v = (*v - max).exp();
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

crate::simd::multiversion! {
    /// Row `i` of `m` (rows of `m.len() / factors.len()` values) times `factors[i]`.
    fn scale_rows(m: &mut [f32], factors: &[f32]) {
        let cols = m.len() / factors.len();
        for (row, &f) in m.chunks_exact_mut(cols).zip(factors) {
            for v in row.iter_mut() {
                *v *= f;
            }
        }
    }
}

/// Σ v², in 16 interleaved partial sums: a single running sum is a chain of dependent adds
/// that cannot vectorise, and took most of the memory read's time.
#[inline(always)]
fn sum_of_squares(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let chunks = v.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().map(|x| x * x).sum();
    for c in chunks {
        for l in 0..16 {
            acc[l] += c[l] * c[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

crate::simd::multiversion! {
    /// `out = base + gamma * out`.
    fn add_scaled(out: &mut [f32], base: &[f32], gamma: f32) {
        for (o, b) in out.iter_mut().zip(base) {
            *o = b + gamma * *o;
        }
    }
}

/// Transpose of a row-major `rows x cols` matrix.
pub fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

/// DANet's position attention, given the query, key and value maps of `x`:
/// out = gamma * V softmax(Q^T K)^T + x, per image.
pub fn position_attention(q: &Feat, k: &Feat, v: &Feat, x: &Feat, gamma: f32) -> Feat {
    let n = x.h * x.w;
    let mut out = x.clone();
    for b in 0..x.n {
        let (qs, ks) = (
            &q.data[b * n * q.c..(b + 1) * n * q.c],
            &k.data[b * n * k.c..(b + 1) * n * k.c],
        );
        let kt = transpose(ks, n, k.c);
        let mut att = vec![0.0; n * n];
        gemm_rows(qs, n, q.c, &kt, n, &mut att);
        softmax_rows(&mut att, n);
        let mut o = vec![0.0; n * v.c];
        gemm_rows(&att, n, n, &v.data[b * n * v.c..(b + 1) * n * v.c], v.c, &mut o);
        for (d, s) in out.data[b * n * x.c..(b + 1) * n * x.c].iter_mut().zip(&o) {
            *d += gamma * s;
        }
    }
    out
}

/// DANet's channel attention: energy = X^T X (C x C), softmax(max - energy), out = gamma * X att^T + x.
pub fn channel_attention(x: &Feat, gamma: f32) -> Feat {
    let (n, c) = (x.h * x.w, x.c);
    let mut out = x.clone();
    for b in 0..x.n {
        let xs = &x.data[b * n * c..(b + 1) * n * c];
        let xt = transpose(xs, n, c);
        let mut energy = vec![0.0; c * c];
        gemm_rows(&xt, c, n, xs, c, &mut energy);
        for row in energy.chunks_exact_mut(c) {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            for v in row.iter_mut() {
                *v = max - *v;
            }
        }
        softmax_rows(&mut energy, c);
        let att_t = transpose(&energy, c, c);
        let mut o = vec![0.0; n * c];
        gemm_rows(xs, n, c, &att_t, c, &mut o);
        for (d, s) in out.data[b * n * c..(b + 1) * n * c].iter_mut().zip(&o) {
            *d += gamma * s;
        }
    }
    out
}

/// The memory read with the items baked in: G = base + gamma * softmax(unit(F) M^T) M, base =
/// unit(F) when the query is normalised (the official code), F otherwise.
#[derive(Clone, Debug)]
pub struct MemoryRead {
    /// K x D, row-major.
    pub items: Vec<f32>,
    /// D x K: the transposed items for the similarity product.
    pub items_t: Vec<f32>,
    pub k: usize,
    pub d: usize,
    pub gamma: f32,
    pub normalize_query: bool,
}

impl MemoryRead {
    pub fn new(items: Vec<f32>, k: usize, d: usize, gamma: f32, normalize_query: bool) -> Self {
        let items_t = transpose(&items, k, d);
        Self {
            items,
            items_t,
            k,
            d,
            gamma,
            normalize_query,
        }
    }

    /// The read for every pixel: G = F + γ·softmax(F̂·Mᵀ)·M (F̂ = F / ‖F‖, and G starts from F̂
    /// instead of F with `normalize_query`). Rows are taken in per-thread chunks that run all
    /// steps while the chunk is in cache.
    pub fn forward(&self, f: &Feat) -> Feat {
        assert_eq!(f.c, self.d, "memory dimension");
        let d = self.d;
        let rows = f.pixels();
        let chunk = rows.div_ceil(4 * rayon::current_num_threads().max(1)).clamp(16, 256);
        let mut out = vec![0.0f32; rows * d];
        out.par_chunks_mut(chunk * d)
            .zip(f.data.par_chunks(chunk * d))
            .for_each(|(o, x)| self.read_rows(x, o));
        Feat {
            n: f.n,
            h: f.h,
            w: f.w,
            c: f.c,
            data: out,
        }
    }

    fn read_rows(&self, x: &[f32], out: &mut [f32]) {
        let (d, k) = (self.d, self.k);
        let m = x.len() / d;
        // Cosine similarity = (x · item) / ‖x‖ (the items are unit vectors): the GEMM runs on
        // x itself and each pixel's k scores are scaled, instead of dividing its d values.
        let inv_norms: Vec<f32> = x
            .chunks_exact(d)
            .map(|px| 1.0 / sum_of_squares(px).sqrt().max(1e-12))
            .collect();
        let mut scores = vec![0.0; m * k];
        // SAFETY: x is m x d, items_t d x k, scores m x k, items k x d, out m x d.
        unsafe {
            crate::conv::gemm_strided(
                (m, k, d),
                (scores.as_mut_ptr(), k, false),
                (x.as_ptr(), d),
                (self.items_t.as_ptr(), k),
                false,
            );
        }
        scale_rows(&mut scores, &inv_norms);
        softmax_rows_serial(&mut scores, k);
        // SAFETY: as above.
        unsafe {
            crate::conv::gemm_strided(
                (m, d, k),
                (out.as_mut_ptr(), d, false),
                (scores.as_ptr(), k),
                (self.items.as_ptr(), d),
                false,
            );
        }
        if self.normalize_query {
            let mut unit = x.to_vec();
            scale_rows(&mut unit, &inv_norms);
            add_scaled(out, &unit, self.gamma);
        } else {
            add_scaled(out, x, self.gamma);
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn memory_read_matches_its_definition() {
        // G = F + γ·softmax(F̂·Mᵀ)·M per pixel, in float64, for both query conventions.
        let (k, d, px) = (5, 37, 23);
        let items: Vec<f32> = (0..k * d).map(|i| ((i * 7 % 13) as f32 - 6.0) / 9.0).collect();
        let f = crate::tensor::Feat {
            n: 1,
            h: 1,
            w: px,
            c: d,
            data: (0..px * d).map(|i| ((i * 11 % 17) as f32 - 8.0) / 5.0).collect(),
        };
        for normalize_query in [false, true] {
            let read = super::MemoryRead::new(items.clone(), k, d, 0.3, normalize_query).forward(&f);
            let mut want = Vec::new();
            for x in f.data.chunks(d) {
                let norm = x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt().max(1e-12);
                let unit: Vec<f64> = x.iter().map(|&v| v as f64 / norm).collect();
                let s: Vec<f64> = items
                    .chunks(d)
                    .map(|m| m.iter().zip(&unit).map(|(&a, b)| a as f64 * b).sum())
                    .collect();
                let top = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - top).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..d {
                    let r: f64 = (0..k).map(|j| e[j] / z * items[j * d + c] as f64).sum();
                    let base = if normalize_query { unit[c] } else { x[c] as f64 };
                    want.push(base + 0.3 * r);
                }
            }
            let c = memseg_nn::compare::agreement(&read.data, &want);
            assert!(c.relative < 1e-6, "normalize_query {normalize_query}: {c:?}");
        }
    }
}
