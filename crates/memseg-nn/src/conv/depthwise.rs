//! Depthwise convolution (one filter per channel, `groups == channels`), forward and both
//! backward products, plane by plane (one image's channel per task).
//!
//! Each plane is first copied into a zero-padded buffer whose columns are split by phase
//! (column mod the stride): with the padding in the buffer no tap needs bounds, and with the
//! phases apart every tap of a strided convolution reads (or, for the input gradient, writes)
//! one contiguous run per output row, so the multiply-adds vectorise along the row. Walking
//! the taps with bounds and stepping through strided columns instead cost up to 20x more: the
//! stride-2 input gradient of MobileNetV2's 96-channel 128x128 layer (batch 8) took 74 ms.
//!
//! Per output value the forward pass and the input gradient add the taps' products in tap
//! order, as a definition-level loop does (the padding adds zeros).

use super::geometry::{ConvDims, ConvGeometry};
use rayon::prelude::*;

/// The padded, phase-split layout of one plane: `rows` rows, each `phases` runs of `len`
/// values; run `q` of row `r` holds padded columns `q, q + s, q + 2s, ...`.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
struct Phased {
    rows: usize,
    phases: usize,
    len: usize,
    pad: [usize; 2],
}

impl Phased {
    fn new(g: &ConvGeometry, d: &ConvDims) -> Self {
        let ([h, w], [ho, wo]) = (d.in_size, d.out_size);
        // Large enough for every tap of every output, even where the output size formula
        // saturated (an input smaller than the kernel's span).
        let extent = |n: usize, o: usize, a: usize| {
            (n + 2 * g.padding[a]).max((o.max(1) - 1) * g.stride[a] + (g.kernel[a] - 1) * g.dilation[a] + 1)
        };
        let (rows, cols) = (extent(h, ho, 0), extent(w, wo, 1));
        let phases = g.stride[1];
        Self {
            rows,
            phases,
            len: cols.div_ceil(phases),
            pad: g.padding,
        }
    }

    fn size(&self) -> usize {
        self.rows * self.phases * self.len
    }

    /// Index of padded position `(r, c)`.
    fn at(&self, r: usize, c: usize) -> usize {
        (r * self.phases + c % self.phases) * self.len + c / self.phases
    }

    /// The columns `x` of an input row that fall in phase `q`, as (first `x`, its index in
    /// the phase's run); the next ones follow every `phases` columns, one index apart.
    fn phase_columns(&self, q: usize) -> (usize, usize) {
        let s = self.phases;
        let x0 = (q + s - self.pad[1] % s) % s;
        (x0, (x0 + self.pad[1]) / s)
    }

    /// `buf` becomes `plane` (`h x w`) padded and phase-split. Only the inside is written when
    /// `buf` last held a plane of this layout: its padding is still zero.
    fn fill(&self, buf: &mut PhasedBuf, plane: &[f32], [h, w]: [usize; 2]) {
        if buf.zeroed_for != Some(*self) {
            buf.data.clear();
            buf.data.resize(self.size(), 0.0);
            buf.zeroed_for = Some(*self);
        }
        for (y, row) in plane.chunks_exact(w).take(h).enumerate() {
            let r = y + self.pad[0];
            for q in 0..self.phases {
                let (x0, j0) = self.phase_columns(q);
                let run = &mut buf.data[(r * self.phases + q) * self.len..][..self.len];
                if self.phases == 1 {
                    run[j0..j0 + w].copy_from_slice(row);
                } else {
                    for (dst, &v) in run[j0..].iter_mut().zip(row.iter().skip(x0).step_by(self.phases)) {
                        *dst = v;
                    }
                }
            }
        }
    }

    /// The inverse of [`Phased::fill`]: the `h x w` inside of `buf` into `plane`.
    fn extract(&self, buf: &[f32], plane: &mut [f32], [h, w]: [usize; 2]) {
        for (y, row) in plane.chunks_exact_mut(w).take(h).enumerate() {
            let r = y + self.pad[0];
            for q in 0..self.phases {
                let (x0, j0) = self.phase_columns(q);
                let run = &buf[(r * self.phases + q) * self.len..][..self.len];
                for (v, &src) in row.iter_mut().skip(x0).step_by(self.phases).zip(&run[j0..]) {
                    *v = src;
                }
            }
        }
    }

    /// Where tap `tap`'s values for output row `oy` start: `wo` consecutive values from here
    /// are the padded inputs of outputs `0..wo`.
    fn tap_start(&self, g: &ConvGeometry, tap: usize, oy: usize) -> usize {
        let (ky, kx) = (tap / g.kernel[1], tap % g.kernel[1]);
        self.at(oy * g.stride[0] + ky * g.dilation[0], kx * g.dilation[1])
    }

    /// [`Phased::tap_start`] as a table: each tap's start for output row 0, and the step from
    /// one output row to the next (no division per row: on 16x16 planes the index arithmetic
    /// cost more than the multiply-adds).
    fn taps(&self, g: &ConvGeometry) -> Taps {
        Taps {
            first: (0..g.taps()).map(|t| self.tap_start(g, t, 0)).collect(),
            row_step: g.stride[0] * self.phases * self.len,
        }
    }
}

struct Taps {
    first: Vec<usize>,
    row_step: usize,
}

/// One plane in a [`Phased`] layout, and the layout whose zero padding it holds (nothing but
/// [`Phased::fill`] writes it, and that writes only the inside).
#[derive(Default)]
struct PhasedBuf {
    data: Vec<f32>,
    zeroed_for: Option<Phased>,
}

crate::multiversion! {
    /// One plane of the forward pass: `out` (`ho x wo`) from the phase-split input in `buf`.
    fn forward_plane(taps: &Taps, buf: &[f32], filter: &[f32], out: &mut [f32], wo: usize) {
        for (oy, dst) in out.chunks_exact_mut(wo).enumerate() {
            let row = oy * taps.row_step;
            for (&first, &wv) in taps.first.iter().zip(filter) {
                let start = first + row;
                let src = &buf[start..start + wo];
                dst.iter_mut().zip(src).for_each(|(o, v)| *o += wv * v);
            }
        }
    }
}

crate::multiversion! {
    /// One plane of the input gradient, accumulated into the phase-split `buf`. Taps
    /// outermost, so that each input value receives its products in tap order.
    fn input_grad_plane(taps: &Taps, buf: &mut [f32], filter: &[f32], dy: &[f32], wo: usize) {
        for (&first, &wv) in taps.first.iter().zip(filter) {
            for (oy, src) in dy.chunks_exact(wo).enumerate() {
                let start = first + oy * taps.row_step;
                let dst = &mut buf[start..start + wo];
                dst.iter_mut().zip(src).for_each(|(o, v)| *o += wv * v);
            }
        }
    }
}

crate::multiversion! {
    /// One plane's contribution to the weight gradient: `sums[tap] += Σ dy · input`.
    fn weight_grad_plane(taps: &Taps, buf: &[f32], dy: &[f32], sums: &mut [f64], wo: usize) {
        for (&first, sum) in taps.first.iter().zip(sums.iter_mut()) {
            for (oy, dys) in dy.chunks_exact(wo).enumerate() {
                let start = first + oy * taps.row_step;
                *sum += dot(dys, &buf[start..start + wo]) as f64;
            }
        }
    }
}

/// `count` planes of `plane` values, each zeroed and then written by `f(index, plane, scratch)`
/// in its own task (a plane is zeroed while it is in cache, not the whole output up front), with
/// one scratch buffer per thread.
fn planes_in_parallel<S: Default>(
    count: usize,
    plane: usize,
    f: impl Fn(usize, &mut [f32], &mut S) + Sync,
) -> Vec<f32> {
    let len = count * plane;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(plane.max(1))
        .enumerate()
        .for_each_init(S::default, |buf, (index, part)| f(index, init_zeroed(part), buf));
    // SAFETY: the chunks cover all `len` values and `init_zeroed` initialised each.
    unsafe { out.set_len(len) };
    out
}

pub fn forward(x: &[f32], weight: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let layout = Phased::new(g, d);
    let tap_table = layout.taps(g);
    planes_in_parallel(d.batch * c, out_plane, |bc, out, buf: &mut PhasedBuf| {
        layout.fill(buf, &x[bc * plane..(bc + 1) * plane], d.in_size);
        let filter = &weight[(bc % c) * taps..][..taps];
        forward_plane(&tap_table, &buf.data, filter, out, d.out_size[1]);
    })
}

pub fn input_grad(weight: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let layout = Phased::new(g, d);
    let tap_table = layout.taps(g);
    planes_in_parallel(d.batch * c, plane, |bc, dst_plane, buf: &mut Vec<f32>| {
        buf.clear();
        buf.resize(layout.size(), 0.0);
        let (dy, filter) = (
            &grad[bc * out_plane..(bc + 1) * out_plane],
            &weight[(bc % c) * taps..][..taps],
        );
        input_grad_plane(&tap_table, buf, filter, dy, d.out_size[1]);
        layout.extract(buf, dst_plane, d.in_size);
    })
}

pub fn weight_grad(x: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (c, plane, out_plane, taps) = (d.in_channels, d.in_plane(), d.out_plane(), g.taps());
    let layout = Phased::new(g, d);
    let tap_table = layout.taps(g);
    let mut dw = vec![0.0; c * taps];
    dw.par_chunks_mut(taps)
        .enumerate()
        .for_each_init(PhasedBuf::default, |buf, (ch, filter_grad)| {
            // f64 partial sums: each tap sums batch x out_plane products.
            let mut sums = vec![0.0f64; taps];
            for b in 0..d.batch {
                let bc = b * c + ch;
                layout.fill(buf, &x[bc * plane..(bc + 1) * plane], d.in_size);
                let dy = &grad[bc * out_plane..(bc + 1) * out_plane];
                weight_grad_plane(&tap_table, &buf.data, dy, &mut sums, d.out_size[1]);
            }
            filter_grad.iter_mut().zip(&sums).for_each(|(o, s)| *o = *s as f32);
        });
    dw
}

/// `part` initialised to zeros, as the `f32`s it now holds. A plane is zeroed here, while
/// its task is about to write it and it is in cache, rather than the whole output up front.
fn init_zeroed(part: &mut [std::mem::MaybeUninit<f32>]) -> &mut [f32] {
    part.fill(std::mem::MaybeUninit::new(0.0));
    // SAFETY: every element was just initialised, and MaybeUninit<f32> has f32's layout.
    unsafe { &mut *(part as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) }
}

/// `Σ a[i]·b[i]` over `a`'s length in eight running sums, so that it vectorises.
#[inline(always)]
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Padded positions round-trip through the phase-split layout, and every tap of every
    /// output reads inside one run.
    #[test]
    fn the_layout_holds_every_tap() {
        for (k, s, p, dil, n) in [
            (3, 1, 1, 1, 7),
            (3, 2, 1, 1, 8),
            (3, 2, 1, 1, 9),
            (3, 1, 2, 2, 5),
            (3, 2, 0, 1, 2),
        ] {
            let g = ConvGeometry {
                kernel: [k, k],
                stride: [s, s],
                padding: [p, p],
                dilation: [dil, dil],
            };
            let out = g.output_size([n, n + 1]);
            let d = ConvDims {
                batch: 1,
                in_channels: 1,
                in_size: [n, n + 1],
                out_channels: 1,
                out_size: out,
            };
            let layout = Phased::new(&g, &d);
            let plane: Vec<f32> = (0..n * (n + 1)).map(|i| i as f32 + 1.0).collect();
            let mut buf = PhasedBuf::default();
            layout.fill(&mut buf, &plane, d.in_size);
            let mut back = vec![0.0; plane.len()];
            layout.extract(&buf.data, &mut back, d.in_size);
            assert_eq!(back, plane);
            // Refilled with another plane, only the inside changes: the padding stays zero.
            let other: Vec<f32> = plane.iter().map(|v| -v).collect();
            layout.fill(&mut buf, &other, d.in_size);
            let mut fresh = PhasedBuf::default();
            layout.fill(&mut fresh, &other, d.in_size);
            assert_eq!(buf.data, fresh.data);
            for tap in 0..g.taps() {
                for oy in 0..out[0] {
                    // Within one row's run of its phase.
                    assert!(layout.tap_start(&g, tap, oy) % layout.len + out[1] <= layout.len);
                }
            }
        }
    }
}
