//! The column matrix of one image's convolution and its adjoint.
//!
//! Row `(c * taps + t)` of the column matrix holds, for every output position, the input of
//! channel `c` under kernel tap `t` (zero where the tap falls in the padding), so that the
//! convolution is `weight[out, in * taps] · columns[in * taps, out_positions]`.

use super::geometry::{ConvDims, ConvGeometry};

/// Writes channel `channel`'s `taps` rows of the column matrix into `rows`
/// (`taps * out_plane` elements) from the channel's input plane.
pub(crate) fn im2col_channel(plane: &[f32], g: &ConvGeometry, d: &ConvDims, rows: &mut [f32]) {
    let ([h, w], [ho, wo]) = (d.in_size, d.out_size);
    let [sh, sw] = g.stride;
    for (tap, row) in rows.chunks_exact_mut(ho * wo).enumerate() {
        let (dy, y0, y1) = g.tap_span(tap, 0, h, ho);
        let (dx, x0, x1) = g.tap_span(tap, 1, w, wo);
        row[..y0 * wo].fill(0.0);
        row[y1 * wo..].fill(0.0);
        for oy in y0..y1 {
            let iy = ((oy * sh) as isize + dy) as usize;
            let src = &plane[iy * w..(iy + 1) * w];
            let dst = &mut row[oy * wo..(oy + 1) * wo];
            dst[..x0].fill(0.0);
            dst[x1..].fill(0.0);
            if x0 == x1 {
                continue;
            }
            let first = ((x0 * sw) as isize + dx) as usize;
            if sw == 1 {
                dst[x0..x1].copy_from_slice(&src[first..first + (x1 - x0)]);
            } else {
                for (o, v) in dst[x0..x1].iter_mut().zip(src[first..].iter().step_by(sw)) {
                    *o = *v;
                }
            }
        }
    }
}

/// Adds channel `channel`'s `taps` rows of a column-matrix gradient into the channel's input
/// plane gradient: the adjoint of [`im2col_channel`].
pub(crate) fn col2im_channel(rows: &[f32], g: &ConvGeometry, d: &ConvDims, plane: &mut [f32]) {
    let ([h, w], [ho, wo]) = (d.in_size, d.out_size);
    let [sh, sw] = g.stride;
    for (tap, row) in rows.chunks_exact(ho * wo).enumerate() {
        let (dy, y0, y1) = g.tap_span(tap, 0, h, ho);
        let (dx, x0, x1) = g.tap_span(tap, 1, w, wo);
        if x0 == x1 {
            continue;
        }
        for oy in y0..y1 {
            let iy = ((oy * sh) as isize + dy) as usize;
            let dst = &mut plane[iy * w..(iy + 1) * w];
            let src = &row[oy * wo + x0..oy * wo + x1];
            let first = ((x0 * sw) as isize + dx) as usize;
            if sw == 1 {
                for (o, v) in dst[first..first + src.len()].iter_mut().zip(src) {
                    *o += *v;
                }
            } else {
                for (o, v) in dst[first..].iter_mut().step_by(sw).zip(src) {
                    *o += *v;
                }
            }
        }
    }
}
