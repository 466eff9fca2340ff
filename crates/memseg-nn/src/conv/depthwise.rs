//! Depthwise convolution (one filter per channel, `groups == channels`), forward and both
//! backward products, plane by plane: each kernel tap is one multiply-add over the rows of
//! the output it reaches, which the compiler vectorises along a row.

use super::geometry::{ConvDims, ConvGeometry};
use rayon::prelude::*;

/// Calls `f(tap, input_row, output_row, x0, x1, first)` for every tap and output row the tap
/// reaches: output columns `x0..x1` read input columns `first, first + stride, ...`.
fn for_each_tap_row(g: &ConvGeometry, d: &ConvDims, mut f: impl FnMut(usize, usize, usize, usize, usize, usize)) {
    let ([h, w], [ho, wo]) = (d.in_size, d.out_size);
    let [sh, sw] = g.stride;
    for tap in 0..g.taps() {
        let (dy, y0, y1) = g.tap_span(tap, 0, h, ho);
        let (dx, x0, x1) = g.tap_span(tap, 1, w, wo);
        if x0 == x1 {
            continue;
        }
        let first = ((x0 * sw) as isize + dx) as usize;
        for oy in y0..y1 {
            f(tap, ((oy * sh) as isize + dy) as usize, oy, x0, x1, first);
        }
    }
}

pub fn forward(x: &[f32], weight: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let ([_, w], [_, wo], sw) = (d.in_size, d.out_size, g.stride[1]);
    let mut y = vec![0.0; d.batch * c * out_plane];
    y.par_chunks_mut(out_plane).enumerate().for_each(|(bc, out)| {
        let (input, filter) = (&x[bc * plane..(bc + 1) * plane], &weight[(bc % c) * taps..][..taps]);
        for_each_tap_row(g, d, |tap, iy, oy, x0, x1, first| {
            let (wv, src) = (filter[tap], &input[iy * w + first..(iy + 1) * w]);
            let dst = &mut out[oy * wo + x0..oy * wo + x1];
            if sw == 1 {
                dst.iter_mut().zip(src).for_each(|(o, v)| *o += wv * v);
            } else {
                dst.iter_mut()
                    .zip(src.iter().step_by(sw))
                    .for_each(|(o, v)| *o += wv * v);
            }
        });
    });
    y
}

pub fn input_grad(weight: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let ([_, w], [_, wo], sw) = (d.in_size, d.out_size, g.stride[1]);
    let mut dx = vec![0.0; d.batch * c * plane];
    dx.par_chunks_mut(plane).enumerate().for_each(|(bc, dst_plane)| {
        let (dy, filter) = (
            &grad[bc * out_plane..(bc + 1) * out_plane],
            &weight[(bc % c) * taps..][..taps],
        );
        for_each_tap_row(g, d, |tap, iy, oy, x0, x1, first| {
            let (wv, src) = (filter[tap], &dy[oy * wo + x0..oy * wo + x1]);
            let dst = &mut dst_plane[iy * w + first..(iy + 1) * w];
            if sw == 1 {
                dst.iter_mut().zip(src).for_each(|(o, v)| *o += wv * v);
            } else {
                dst.iter_mut().step_by(sw).zip(src).for_each(|(o, v)| *o += wv * v);
            }
        });
    });
    dx
}

pub fn weight_grad(x: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let ([_, w], [_, wo], sw) = (d.in_size, d.out_size, g.stride[1]);
    let mut dw = vec![0.0; c * taps];
    dw.par_chunks_mut(taps).enumerate().for_each(|(ch, filter_grad)| {
        // f64 partial sums: each tap sums batch x out_plane products.
        let mut sums = vec![0.0f64; taps];
        for b in 0..d.batch {
            let bc = b * c + ch;
            let (input, dy) = (
                &x[bc * plane..(bc + 1) * plane],
                &grad[bc * out_plane..(bc + 1) * out_plane],
            );
            for_each_tap_row(g, d, |tap, iy, oy, x0, x1, first| {
                let (src, dys) = (&input[iy * w + first..(iy + 1) * w], &dy[oy * wo + x0..oy * wo + x1]);
                let row: f32 = if sw == 1 {
                    dot(dys, src)
                } else {
                    dys.iter().zip(src.iter().step_by(sw)).map(|(a, b)| a * b).sum()
                };
                sums[tap] += row as f64;
            });
        }
        filter_grad.iter_mut().zip(&sums).for_each(|(o, s)| *o = *s as f32);
    });
    dw
}

/// `Σ a[i]·b[i]` over `a`'s length in eight running sums, so that it vectorises.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let b = &b[..a.len()];
    let mut lanes = [0.0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8.remainder().iter().zip(b8.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in a8.zip(b8) {
        for l in 0..8 {
            lanes[l] += x[l] * y[l];
        }
    }
    lanes.iter().sum::<f32>() + tail
}
