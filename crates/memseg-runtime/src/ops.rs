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
/// Most output pixels lie inside a region: one class is the first maximum at the four source
/// pixels they interpolate, ahead of every other class by far more than the interpolation's
/// rounding can move ([`SURE_LEAD`]), and then it is their argmax. Those pixels' classes come
/// from the source pixels' leaders ([`Leader`]), found once per image. Only the 16-pixel steps
/// that hold a pixel near a boundary (or a tie, or a value not finite) are interpolated: each
/// task takes consecutive output rows, which share their two source rows (about s output
/// rows per source row when upsampling by s), interpolates those steps of the two rows along
/// x once, and per output row between them along y, taking the argmax with a running maximum
/// per lane. The arithmetic is [`resize_bilinear`]'s, operation for operation (no fused
/// multiply-adds), so the chosen class is exactly the argmax of its logits (the first, on
/// ties).
pub fn resize_argmax(x: &Feat, oh: usize, ow: usize, align_corners: bool) -> Vec<u8> {
    assert!(x.c <= 256, "class ids are bytes");
    let (ty, tx) = (taps(x.h, oh, align_corners), taps(x.w, ow, align_corners));
    let rows = x.n * oh;
    let per_task = rows.div_ceil(4 * rayon::current_num_threads().max(1)).max(1);
    let mut out = vec![0u8; rows * ow];
    let leaders: Vec<Leader> = x.data.chunks_exact(x.c).map(Leader::of).collect();
    crate::pool::chunks_mut(&mut out, ow * per_task, |task, dst| {
        let mut plan = RowPairPlan::new(x.c, ow);
        for (i, drow) in dst.chunks_mut(ow).enumerate() {
            let row = task * per_task + i;
            let (b, oy) = (row / oh, row % oh);
            let (y0, y1, fy) = ty[oy];
            let pair = (b * x.h + y0, b * x.h + y1);
            if plan.rows != Some(pair) {
                plan.prepare(x, &leaders, &tx, pair);
            }
            plan.write_row(fy, drow);
        }
    });
    out
}

/// How far, relative to the largest magnitude among the logits of the four source pixels an
/// output pixel interpolates, one class must lead at each of them for it to be that pixel's
/// argmax without interpolating. The exact bilinear value of every class is the same convex
/// combination of its four corners, so the leader's exact lead is at least its smallest lead
/// at a corner. Each of the six roundings of `top = a + (b - a)·fx`, `bot = c + (d - c)·fx`,
/// `top + (bot - top)·fy` is at most 2⁻²⁴ of an operand at most twice that magnitude: each
/// computed logit lies within about 10·2⁻²⁴ of its exact value, two of them within 2⁻¹⁹ of
/// their exact difference. 2⁻¹⁶ leaves a factor of 8.
const SURE_LEAD: f32 = 1.0 / 65536.0;
/// An absolute floor for that lead, above the rounding of subnormal values.
const SURE_LEAD_FLOOR: f32 = 1e-30;
/// Magnitudes from which `b - a` can overflow: those pixels are always interpolated.
const SURE_MAGNITUDE_MAX: f32 = 1e37;

/// A source pixel's first maximum: its class, how far it leads the runner-up, and the largest
/// magnitude among the pixel's logits. NaNs neither lead nor count, as in the per-lane argmax,
/// where a NaN never wins.
#[derive(Clone, Copy)]
struct Leader {
    class: u8,
    lead: f32,
    magnitude: f32,
}

impl Leader {
    fn of(logits: &[f32]) -> Self {
        let (mut best, mut second, mut class, mut magnitude) = (f32::NEG_INFINITY, f32::NEG_INFINITY, 0, 0.0f32);
        for (k, &v) in logits.iter().enumerate() {
            if v > best {
                (second, best, class) = (best, v, k);
            } else if v > second {
                second = v;
            }
            if v.abs() > magnitude {
                magnitude = v.abs();
            }
        }
        // A tie leads by 0; all NaN by NaN: neither is sure.
        Self {
            class: class as u8,
            lead: best - second,
            magnitude,
        }
    }
}

/// What [`resize_argmax`] knows of the output rows between two source rows.
struct RowPairPlan {
    c: usize,
    /// The two source rows (image row indices), once prepared.
    rows: Option<(usize, usize)>,
    /// Per output column, its class where its step is sure.
    classes: Vec<u8>,
    /// Per step of 16 columns: whether every column in it is sure.
    sure: Vec<bool>,
    /// The steps that are not.
    unsure: Vec<UnsureStep>,
    /// The unsure steps' candidate classes, in increasing order.
    candidates: Vec<u8>,
    /// Per unsure step, its 16 columns of the two rows interpolated along x for each candidate,
    /// class-major (the upper row's, then the lower row's).
    values: Vec<f32>,
    /// Per class, its least and greatest logit among the source pixels of a step.
    low: Vec<f32>,
    high: Vec<f32>,
}

/// A step of [`RowPairPlan`] to interpolate: its index, its candidates (a range of
/// [`RowPairPlan::candidates`]) and where its values start.
struct UnsureStep {
    step: usize,
    candidates: std::ops::Range<usize>,
    values: usize,
}

impl RowPairPlan {
    fn new(c: usize, ow: usize) -> Self {
        Self {
            c,
            rows: None,
            classes: vec![0; ow],
            sure: vec![false; ow.div_ceil(16)],
            unsure: Vec::new(),
            candidates: Vec::new(),
            values: room_for_every_step(c, ow),
            low: vec![0.0; c],
            high: vec![0.0; c],
        }
    }

    /// Decides every column between the source rows `rows` of `x` from the source pixels'
    /// leaders, and interpolates the steps left undecided along x, for their candidates only.
    fn prepare(&mut self, x: &Feat, leaders: &[Leader], tx: &[(usize, usize, f32)], rows: (usize, usize)) {
        let (c, w) = (self.c, x.w);
        let (upper, lower) = (
            &leaders[rows.0 * w..(rows.0 + 1) * w],
            &leaders[rows.1 * w..(rows.1 + 1) * w],
        );
        let row_values = |r: usize| &x.data[r * w * c..(r + 1) * w * c];
        self.unsure.clear();
        self.candidates.clear();
        self.values.clear();
        // The decision of the last source columns met: upsampled, runs of columns share them.
        let mut last: Option<((usize, usize), (bool, u8))> = None;
        for (step, (cols, taps)) in self.classes.chunks_mut(16).zip(tx.chunks(16)).enumerate() {
            let mut every = true;
            for (class, &(x0, x1, _)) in cols.iter_mut().zip(taps) {
                let (sure, leader) = match last {
                    Some((at, decision)) if at == (x0, x1) => decision,
                    _ => {
                        let corners = [upper[x0], upper[x1], lower[x0], lower[x1]];
                        let magnitude = corners.iter().fold(0.0f32, |m, l| m.max(l.magnitude));
                        let need = magnitude * SURE_LEAD + SURE_LEAD_FLOOR;
                        // False where a lead is NaN, and where a value is infinite (need is
                        // then too).
                        let sure = magnitude < SURE_MAGNITUDE_MAX
                            && corners.iter().all(|l| l.class == corners[0].class && l.lead > need);
                        let decision = (sure, corners[0].class);
                        last = Some(((x0, x1), decision));
                        decision
                    }
                };
                every &= sure;
                *class = leader;
            }
            self.sure[step] = every;
            if every {
                continue;
            }
            // The taps grow with the column: every pixel of the step interpolates source
            // pixels of these columns.
            let span = taps[0].0..=taps[taps.len() - 1].1;
            let first = self.candidates.len();
            let bounds = (&mut self.low[..], &mut self.high[..]);
            push_candidates(
                &[row_values(rows.0), row_values(rows.1)],
                span,
                c,
                bounds,
                &mut self.candidates,
            );
            let candidates = first..self.candidates.len();
            let at = self.values.len();
            let m = candidates.len();
            self.values.resize(at + 2 * m * 16, 0.0);
            let (top, bot) = self.values[at..].split_at_mut(m * 16);
            let classes = &self.candidates[candidates.clone()];
            interpolate_step_x(row_values(rows.0), taps, classes, c, top);
            interpolate_step_x(row_values(rows.1), taps, classes, c, bot);
            self.unsure.push(UnsureStep {
                step,
                candidates,
                values: at,
            });
        }
        self.rows = Some(rows);
    }

    /// One output row at `fy` between the two source rows.
    fn write_row(&self, fy: f32, dst: &mut [u8]) {
        for (step, out) in dst.chunks_mut(16).enumerate() {
            if self.sure[step] {
                out.copy_from_slice(&self.classes[step * 16..step * 16 + out.len()]);
            }
        }
        argmax_steps(self, fy, dst);
    }
}

/// An empty buffer with room for every step's values at once (2 rows x c classes x 16
/// columns each), allocated zeroed, as the earlier kernel's row buffers were. Grown pair by
/// pair, or reserved without zeroing, it left ResNet18-DeepLabv3's peak RSS 20-40 MB higher in
/// benchmark runs (the heap's layout between forwards, not the bytes it holds); allocated so,
/// the peak stays within 1-3 MB of the earlier kernel's.
fn room_for_every_step(c: usize, ow: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; 2 * c * ow.div_ceil(16) * 16];
    v.clear();
    v
}

/// Appends to `candidates` the classes that can be the argmax somewhere between the source
/// pixels of columns `span` of the two rows `rows` (`c` classes per pixel). Every pixel there
/// takes a convex combination of those pixels, so each class's value lies between its least
/// and greatest logit among them (`low`, `high`), and the argmax's value is at least the
/// greatest least logit: a class whose greatest logit falls short of that by more than twice
/// the rounding ([`SURE_LEAD`]) can neither win nor tie. Every class where a value is not
/// finite or is too large.
fn push_candidates(
    rows: &[&[f32]; 2],
    span: std::ops::RangeInclusive<usize>,
    c: usize,
    (low, high): (&mut [f32], &mut [f32]),
    candidates: &mut Vec<u8>,
) {
    low.fill(f32::INFINITY);
    high.fill(f32::NEG_INFINITY);
    let magnitudes = rows.map(|row| bound_classes(&row[span.start() * c..(span.end() + 1) * c], c, low, high));
    let floor = low.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let magnitude = if magnitudes[0] > magnitudes[1] {
        magnitudes[0]
    } else {
        magnitudes[1]
    };
    let slack = magnitude * SURE_LEAD + SURE_LEAD_FLOOR;
    // False where a value is NaN or infinite (its row's magnitude is then NaN or infinite).
    let bounded = magnitudes.iter().all(|&m| m < SURE_MAGNITUDE_MAX);
    for (k, &high) in high.iter().enumerate() {
        if !bounded || high >= floor - slack {
            candidates.push(k as u8);
        }
    }
}

crate::simd::multiversion! {
    /// Lowers `low` and raises `high` (per class) to the logits of `pixels` (`c` classes each),
    /// and returns the largest magnitude among them: NaN where one is NaN.
    fn bound_classes(pixels: &[f32], c: usize, low: &mut [f32], high: &mut [f32]) -> f32 {
        let mut magnitude = 0.0f32;
        let mut nan = false;
        for px in pixels.chunks_exact(c) {
            for ((low, high), &v) in low.iter_mut().zip(high.iter_mut()).zip(px) {
                *low = if v < *low { v } else { *low };
                *high = if v > *high { v } else { *high };
                let a = v.abs();
                magnitude = if a > magnitude { a } else { magnitude };
                nan |= v.is_nan();
            }
        }
        if nan { f32::NAN } else { magnitude }
    }
}

crate::simd::multiversion! {
    /// The columns `tx` (at most 16) of one source row (`w` pixels of `c` classes, NHWC)
    /// interpolated along x for the classes `classes`, into `dst` class-major: the i-th
    /// class's values at `i * 16 ..`.
    fn interpolate_step_x(src: &[f32], tx: &[(usize, usize, f32)], classes: &[u8], c: usize, dst: &mut [f32]) {
        for (j, &(x0, x1, fx)) in tx.iter().enumerate() {
            let (a, b) = (&src[x0 * c..x0 * c + c], &src[x1 * c..x1 * c + c]);
            for (i, &k) in classes.iter().enumerate() {
                let k = k as usize;
                dst[i * 16 + j] = a[k] + (b[k] - a[k]) * fx;
            }
        }
    }
}

crate::simd::multiversion! {
    /// The argmax of `plan`'s unsure steps on one output row, at `fy` between the two rows of
    /// each step's values: one candidate at a time, in increasing class order, with a running
    /// maximum per lane.
    fn argmax_steps(plan: &RowPairPlan, fy: f32, dst: &mut [u8]) {
        for s in &plan.unsure {
            let classes = &plan.candidates[s.candidates.clone()];
            let m = classes.len();
            let (top, bot) = plan.values[s.values..s.values + 2 * m * 16].split_at(m * 16);
            let mut best = [f32::NEG_INFINITY; 16];
            let mut arg = [0u32; 16];
            for (i, &k) in classes.iter().enumerate() {
                let t: &[f32; 16] = top[i * 16..i * 16 + 16].try_into().expect("a step");
                let u: &[f32; 16] = bot[i * 16..i * 16 + 16].try_into().expect("a step");
                for l in 0..16 {
                    let v = t[l] + (u[l] - t[l]) * fy;
                    let better = v > best[l];
                    best[l] = if better { v } else { best[l] };
                    arg[l] = if better { k as u32 } else { arg[l] };
                }
            }
            let end = (s.step * 16 + 16).min(dst.len());
            for (d, a) in dst[s.step * 16..end].iter_mut().zip(arg) {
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

    /// The first maximum of [`resize_bilinear`]'s logits per pixel.
    fn argmax_of_resized(x: &Feat, oh: usize, ow: usize, align_corners: bool) -> Vec<u8> {
        resize_bilinear(x, oh, ow, align_corners)
            .data
            .chunks_exact(x.c)
            .map(|px| {
                let best = px.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                px.iter().position(|&v| v == best).unwrap_or(0) as u8
            })
            .collect()
    }

    /// Logits of regions, as a segmentation network gives: each source pixel's class from a
    /// few discs and bands, that class `lead` ahead, plus noise of `noise`.
    fn region_logits(n: usize, h: usize, w: usize, c: usize, (lead, noise): (f32, f32)) -> Feat {
        let jitter = lcg(n * h * w * c, 7);
        let mut data = Vec::with_capacity(n * h * w * c);
        for b in 0..n {
            for y in 0..h {
                for x in 0..w {
                    let (fy, fx) = (y as f32 / h as f32, x as f32 / w as f32);
                    let disc = ((fy - 0.4).powi(2) + (fx - 0.3 - 0.1 * b as f32).powi(2)).sqrt() < 0.25;
                    let class = if disc { 1 } else { 2 + (fy * 3.0 + fx) as usize } % c;
                    for k in 0..c {
                        let i = data.len();
                        data.push(if k == class { lead } else { 0.0 } + noise * jitter[i]);
                    }
                }
            }
        }
        Feat::new(n, h, w, c, data)
    }

    /// On region logits most steps are decided once per pair of source rows (the path that
    /// test must cover), and the mask is still exactly the argmax: at the network's size and
    /// an odd one, with logits near zero (the absolute floor), huge ones, ties and non-finite
    /// values.
    #[test]
    fn resize_argmax_of_regions_is_the_argmax_of_the_resized_logits() {
        for &(n, h, w, c, oh, ow) in &[(1, 32, 43, 24, 512, 688), (2, 9, 7, 5, 61, 45)] {
            for (lead, noise) in [(4.0, 1.0), (1e-33, 1e-34), (3e30, 1e30), (1.5e38, 1e37), (0.5, 0.0)] {
                let mut x = region_logits(n, h, w, c, (lead, noise));
                if lead == 4.0 {
                    x.data[5 * c + 2] = f32::NAN;
                    x.data[9 * c] = f32::INFINITY;
                    x.data[13 * c + 1] = f32::NEG_INFINITY;
                }
                for align_corners in [false, true] {
                    let want = argmax_of_resized(&x, oh, ow, align_corners);
                    let got = resize_argmax(&x, oh, ow, align_corners);
                    let differ = got.iter().zip(&want).filter(|(a, b)| a != b).count();
                    assert_eq!(
                        differ, 0,
                        "{n}x{h}x{w}x{c} to {oh}x{ow}, lead {lead}, align {align_corners}"
                    );
                }
            }
        }
        // The network's case: most steps are decided from the leaders.
        let x = region_logits(1, 32, 43, 24, (4.0, 1.0));
        let leaders: Vec<Leader> = x.data.chunks_exact(24).map(Leader::of).collect();
        let tx = taps(43, 688, false);
        let (mut sure, mut steps) = (0, 0);
        for (y0, y1, _) in taps(32, 512, false) {
            let mut plan = RowPairPlan::new(24, 688);
            plan.prepare(&x, &leaders, &tx, (y0, y1));
            sure += plan.sure.iter().filter(|&&s| s).count();
            steps += plan.sure.len();
        }
        assert!(sure * 2 > steps, "{sure} of {steps} steps sure");
    }

    /// Where a class's difference between two source pixels overflows, its interpolation is
    /// infinite and wins even though another class leads at every corner: such pixels are
    /// interpolated, whatever the leads.
    #[test]
    fn resize_argmax_keeps_an_overflow_exact() {
        // Class 1 at 3e38 everywhere; class 0 at 0 in the upper row, at -3e38 and 1e38 in the
        // lower one (whose difference overflows to inf).
        let (upper, lower) = ([0.0f32, 3e38, 0.0, 3e38], [-3e38f32, 3e38, 1e38, 3e38]);
        let x = Feat::new(1, 2, 2, 2, [upper, lower].concat());
        let want = argmax_of_resized(&x, 4, 8, false);
        assert!(
            want.contains(&0) && want.contains(&1),
            "the overflow wins somewhere: {want:?}"
        );
        assert_eq!(resize_argmax(&x, 4, 8, false), want);
    }

    /// Where a class leads in both source rows by an ulp, the y step's rounding can still tie
    /// it with a lower class, which then wins: such pixels are interpolated per row. Each
    /// column below is such a case (found by searching float32 arithmetic), the lower class
    /// winning at one output row.
    #[test]
    fn resize_argmax_keeps_a_lead_of_an_ulp_exact() {
        // Per column: (upper row: class 0, class 1), (lower row: class 0, class 1).
        let cases: [([f32; 2], [f32; 2]); 4] = [
            ([-0.118_472_21, -0.118_472_2], [3.845_897_4, 3.845_897_7]),
            ([-3.804_074_8, -3.804_074_5], [1.387_678_7, 1.387_679_1]),
            ([2.482_194_7, 2.482_195], [-1.265_642_4, -1.265_642_2]),
            ([3.797_542_3, 3.797_542_6], [1.002_091_6, 1.002_091_9]),
        ];
        let w = cases.len();
        let mut data = vec![0.0f32; 2 * w * 2];
        for (col, (upper, lower)) in cases.iter().enumerate() {
            data[col * 2..col * 2 + 2].copy_from_slice(upper);
            data[(w + col) * 2..(w + col) * 2 + 2].copy_from_slice(lower);
        }
        // Same width: the x pass keeps the values exactly.
        let x = Feat::new(1, 2, w, 2, data);
        let want = argmax_of_resized(&x, 32, w, false);
        assert!(
            (0..w).all(|col| (0..32).any(|row| want[row * w + col] == 0)),
            "each column has a row where class 0 ties and wins"
        );
        assert_eq!(resize_argmax(&x, 32, w, false), want);
    }
}
