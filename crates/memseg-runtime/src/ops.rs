//! The non-convolution operators, on NHWC maps: max pooling, average pooling, bilinear resizing
//! (and the final resize fused with the argmax), DANet's two attentions.

use crate::conv::gemm_rows;
use crate::tensor::Feat;

/// 3x3 max pooling, stride 2, padding 1 (the ResNet stem's), padding never wins.
pub fn max_pool_3x3_s2(x: &Feat) -> Feat {
    let (oh, ow) = ((x.h + 2 - 3) / 2 + 1, (x.w + 2 - 3) / 2 + 1);
    let c = x.c;
    let mut out = Feat::zeros(x.n, oh, ow, c);
    crate::pool::chunks_mut(&mut out.data, ow * c, |row, dst| {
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
    crate::pool::chunks_mut(&mut out.data, ow * c, |row, dst| {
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
///
/// Separable: each task takes consecutive output rows, which share their source rows (about s
/// output rows per source row when upsampling by s), interpolates each source row along x once
/// into a class-major row, and per output row interpolates between two such rows and takes the
/// argmax, 16 pixels per step with a running maximum per lane. The arithmetic is
/// [`resize_bilinear`]'s, operation for operation (no fused multiply-adds; the x pass is the
/// same expression on the same inputs), so the chosen class is exactly the argmax of its
/// logits (the first, on ties).
pub fn resize_argmax(x: &Feat, oh: usize, ow: usize, align_corners: bool) -> Vec<u8> {
    assert!(x.c <= 256, "class ids are bytes");
    let (ty, tx) = (taps(x.h, oh, align_corners), taps(x.w, ow, align_corners));
    let c = x.c;
    // Class-major rows padded to whole 16-pixel steps.
    let stride = ow.div_ceil(16) * 16;
    let rows = x.n * oh;
    let per_task = rows.div_ceil(4 * rayon::current_num_threads().max(1)).max(1);
    let mut out = vec![0u8; rows * ow];
    crate::pool::chunks_mut(&mut out, ow * per_task, |task, dst| {
        // The two source rows last interpolated along x: (image row, values).
        let mut slots: [(usize, Vec<f32>); 2] =
            [(usize::MAX, vec![0.0; c * stride]), (usize::MAX, vec![0.0; c * stride])];
        for (i, drow) in dst.chunks_mut(ow).enumerate() {
            let row = task * per_task + i;
            let (b, oy) = (row / oh, row % oh);
            let (y0, y1, fy) = ty[oy];
            let (k0, k1) = (b * x.h + y0, b * x.h + y1);
            let mut slot_of = |key: usize, keep: usize| -> usize {
                if let Some(i) = slots.iter().position(|s| s.0 == key) {
                    return i;
                }
                let i = if slots[0].0 == keep { 1 } else { 0 };
                let src = &x.data[key * x.w * c..(key + 1) * x.w * c];
                resize_x_class_major(src, &tx, c, stride, &mut slots[i].1);
                slots[i].0 = key;
                i
            };
            let i0 = slot_of(k0, k1);
            let i1 = slot_of(k1, k0);
            resize_argmax_row(&slots[i0].1, &slots[i1].1, fy, c, stride, drow);
        }
    });
    out
}

crate::simd::multiversion! {
    /// One source row (`w` pixels of `c` classes, NHWC) interpolated along x at the output
    /// columns `tx`, into `dst` class-major: class k's values at `k * stride ..`.
    fn resize_x_class_major(src: &[f32], tx: &[(usize, usize, f32)], c: usize, stride: usize, dst: &mut [f32]) {
        for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
            let (a, b) = (&src[x0 * c..x0 * c + c], &src[x1 * c..x1 * c + c]);
            for k in 0..c {
                dst[k * stride + ox] = a[k] + (b[k] - a[k]) * fx;
            }
        }
    }
}

crate::simd::multiversion! {
    /// One output row of [`resize_argmax`] from two class-major rows interpolated along x:
    /// per 16 pixels, one class at a time, with a running maximum per lane.
    fn resize_argmax_row(top: &[f32], bot: &[f32], fy: f32, c: usize, stride: usize, dst: &mut [u8]) {
        for (step, out) in dst.chunks_mut(16).enumerate() {
            let o = step * 16;
            let mut best = [f32::NEG_INFINITY; 16];
            let mut arg = [0u32; 16];
            for k in 0..c {
                let t: &[f32; 16] = top[k * stride + o..k * stride + o + 16].try_into().expect("padded row");
                let u: &[f32; 16] = bot[k * stride + o..k * stride + o + 16].try_into().expect("padded row");
                for l in 0..16 {
                    let v = t[l] + (u[l] - t[l]) * fy;
                    let better = v > best[l];
                    best[l] = if better { v } else { best[l] };
                    arg[l] = if better { k as u32 } else { arg[l] };
                }
            }
            for (d, a) in out.iter_mut().zip(arg) {
                *d = a as u8;
            }
        }
    }
}

/// Softmax of each row of a row-major matrix, in place.
pub fn softmax_rows(m: &mut [f32], cols: usize) {
    crate::pool::chunks_mut(m, cols, |_, row| {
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
    });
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::lcg;

    /// The fused resize + argmax is exactly the first maximum of [`resize_bilinear`]'s logits:
    /// upsampling by whole and odd factors, the same size, downsampling and a single pixel,
    /// both corner conventions, widths that are not multiples of 16, several images, and
    /// logits rounded to halves so that ties occur.
    #[test]
    fn resize_argmax_is_the_argmax_of_the_resized_logits() {
        for &(n, h, w, c, oh, ow) in &[
            (1, 3, 4, 24, 48, 64),
            (2, 7, 9, 5, 50, 37),
            (1, 7, 9, 3, 7, 9),
            (1, 8, 6, 7, 3, 4),
            (3, 2, 2, 2, 1, 1),
            (1, 43, 32, 24, 688, 512),
        ] {
            for (round, align_corners) in [(false, false), (false, true), (true, false)] {
                let data: Vec<f32> = lcg(n * h * w * c, (h * w + c) as u64)
                    .iter()
                    .map(|v| if round { (v * 4.0).round() / 2.0 } else { v * 8.0 })
                    .collect();
                let x = Feat::new(n, h, w, c, data);
                let logits = resize_bilinear(&x, oh, ow, align_corners);
                let want: Vec<u8> = logits
                    .data
                    .chunks_exact(c)
                    .map(|px| {
                        let best = px.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                        px.iter().position(|&v| v == best).unwrap() as u8
                    })
                    .collect();
                let got = resize_argmax(&x, oh, ow, align_corners);
                assert_eq!(got.len(), want.len());
                let differ = got.iter().zip(&want).filter(|(a, b)| a != b).count();
                assert_eq!(
                    differ, 0,
                    "{n}x{h}x{w}x{c} to {oh}x{ow}, align {align_corners}, rounded {round}"
                );
            }
        }
    }
}
