//! Ungrouped convolution, forward and both backward products, as GEMMs over a column matrix
//! per image (none for 1x1 stride-1 convolutions, whose input already is that matrix).
//!
//! With at least as many images as threads, each thread takes whole images with a serial
//! GEMM; with fewer, the images go one after another and each GEMM (and the column copies)
//! is split over the pool.

use super::gemm::{Operand, gemm, gemm_write};
use super::geometry::{ConvDims, ConvGeometry};
use super::im2col::{col2im_channel, im2col_channel};
use rayon::prelude::*;
use std::cell::RefCell;
use std::mem::MaybeUninit;

thread_local! {
    /// This thread's column matrix, kept between calls. At training sizes a column matrix is
    /// tens of MB: allocated afresh per call it came from mmap, and every call paid the page
    /// faults and the zeroing of it (a tenth of a ResNet18 step at 512 x 512) before im2col
    /// overwrote it anyway.
    static COLUMNS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a scratch column matrix of `len` values whose contents are undefined: this
/// thread's kept one, or a fresh one if that is in use (a rayon thread that steals work while a
/// caller up its stack holds it).
fn with_columns<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    COLUMNS.with(|kept| match kept.try_borrow_mut() {
        Ok(mut columns) => {
            if columns.len() < len {
                // Grow without copying what is there: the contents are scratch.
                columns.clear();
                columns.resize(len, 0.0);
            }
            f(&mut columns[..len])
        }
        Err(_) => f(&mut vec![0.0; len]),
    })
}

fn images_in_parallel(d: &ConvDims) -> bool {
    d.batch >= rayon::current_num_threads()
}

/// The column matrix of one image (`in_channels * taps` rows of `out_plane`).
fn im2col(image: &[f32], g: &ConvGeometry, d: &ConvDims, columns: &mut [f32], parallel: bool) {
    let (plane, rows) = (d.in_plane(), g.taps() * d.out_plane());
    let each = |(c, dst): (usize, &mut [f32])| im2col_channel(&image[c * plane..(c + 1) * plane], g, d, dst);
    if parallel {
        columns.par_chunks_mut(rows).enumerate().for_each(each);
    } else {
        columns.chunks_mut(rows).enumerate().for_each(each);
    }
}

/// One image's input gradient from its column-matrix gradient (`image` need not be
/// initialised: it is zeroed, then the columns are added in).
fn col2im(columns: &[f32], g: &ConvGeometry, d: &ConvDims, image: &mut [MaybeUninit<f32>], parallel: bool) {
    let (plane, rows) = (d.in_plane(), g.taps() * d.out_plane());
    image.fill(MaybeUninit::new(0.0));
    // SAFETY: every element was initialised just above.
    let image = unsafe { &mut *(image as *mut [MaybeUninit<f32>] as *mut [f32]) };
    let each = |(c, dst): (usize, &mut [f32])| col2im_channel(&columns[c * rows..(c + 1) * rows], g, d, dst);
    if parallel {
        image.par_chunks_mut(plane).enumerate().for_each(each);
    } else {
        image.chunks_mut(plane).enumerate().for_each(each);
    }
}

/// Runs `per_image(b, output_b, scratch)` for every image, over the pool or serially (then
/// `per_image` is told to parallelise inside); `scratch` holds `scratch_len` undefined values.
/// Returns the output, `batch * out_per_image` values, each of which `per_image` must write:
/// it is not zeroed first (at training sizes that is a pass over memory of its own).
fn for_each_image(
    d: &ConvDims,
    out_per_image: usize,
    scratch_len: usize,
    per_image: impl Fn(usize, &mut [MaybeUninit<f32>], &mut [f32], bool) + Sync,
) -> Vec<f32> {
    let len = d.batch * out_per_image;
    let mut data: Vec<f32> = Vec::with_capacity(len);
    let out = &mut data.spare_capacity_mut()[..len];
    if images_in_parallel(d) {
        out.par_chunks_mut(out_per_image)
            .enumerate()
            .for_each(|(b, o)| with_columns(scratch_len, |scratch| per_image(b, o, scratch, false)));
    } else {
        with_columns(scratch_len, |scratch| {
            for (b, o) in out.chunks_mut(out_per_image).enumerate() {
                per_image(b, o, scratch, true);
            }
        });
    }
    // SAFETY: `per_image` wrote every value of every image's chunk (its contract).
    unsafe { data.set_len(len) };
    data
}

/// `y[b, out, oy, ox] = Σ weight[out, in, ky, kx] · x[b, in, oy·s + ky·d − p, ox·s + kx·d − p]`.
pub fn forward(x: &[f32], weight: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (cin, cout, plane, out_plane) = (d.in_channels, d.out_channels, d.in_plane(), d.out_plane());
    let k = cin * g.taps();
    let scratch = if g.is_pointwise() { 0 } else { k * out_plane };
    for_each_image(d, cout * out_plane, scratch, |b, y_b, columns, parallel| {
        let x_b = &x[b * cin * plane..(b + 1) * cin * plane];
        let rhs = if g.is_pointwise() {
            Operand::rows(x_b, plane)
        } else {
            im2col(x_b, g, d, columns, parallel);
            Operand::rows(columns, out_plane)
        };
        // SAFETY: weight is cout x k, rhs k x out_plane, both row-major; every value of y_b
        // is written.
        unsafe { gemm_write((cout, out_plane, k), y_b, Operand::rows(weight, k), rhs, parallel) };
    })
}

/// The input gradient: `weightᵀ · grad` per image, folded back onto the input positions.
pub fn input_grad(weight: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (cin, cout, plane, out_plane) = (d.in_channels, d.out_channels, d.in_plane(), d.out_plane());
    let k = cin * g.taps();
    let scratch = if g.is_pointwise() { 0 } else { k * out_plane };
    for_each_image(d, cin * plane, scratch, |b, dx_b, columns, parallel| {
        let grad_b = Operand::rows(&grad[b * cout * out_plane..(b + 1) * cout * out_plane], out_plane);
        let weight_t = Operand::transposed(weight, k);
        if g.is_pointwise() {
            // SAFETY: weightᵀ is cin x cout here (k = cin), grad_b cout x plane, dx_b cin x plane,
            // every value of it written.
            unsafe { gemm_write((cin, plane, cout), dx_b, weight_t, grad_b, parallel) };
        } else {
            // SAFETY: weightᵀ is k x cout, grad_b cout x out_plane, columns k x out_plane.
            unsafe { gemm((k, out_plane, cout), columns, false, weight_t, grad_b, parallel) };
            col2im(columns, g, d, dx_b, parallel);
        }
    })
}

/// The weight gradient: `Σ_b grad_b · columns_bᵀ`.
pub fn weight_grad(x: &[f32], grad: &[f32], g: &ConvGeometry, d: &ConvDims) -> Vec<f32> {
    let (cin, cout, plane, out_plane) = (d.in_channels, d.out_channels, d.in_plane(), d.out_plane());
    let k = cin * g.taps();
    let scratch = if g.is_pointwise() { 0 } else { k * out_plane };
    let accumulate = |b: usize, dw: &mut [f32], columns: &mut [f32], first: bool, parallel: bool| {
        let x_b = &x[b * cin * plane..(b + 1) * cin * plane];
        let grad_b = Operand::rows(&grad[b * cout * out_plane..(b + 1) * cout * out_plane], out_plane);
        let columns_t = if g.is_pointwise() {
            Operand::transposed(x_b, plane)
        } else {
            im2col(x_b, g, d, columns, parallel);
            Operand::transposed(columns, out_plane)
        };
        // SAFETY: grad_b is cout x out_plane, columnsᵀ out_plane x k.
        unsafe { gemm((cout, k, out_plane), dw, !first, grad_b, columns_t, parallel) };
    };
    if images_in_parallel(d) {
        let threads = rayon::current_num_threads().min(d.batch);
        let per = d.batch.div_ceil(threads);
        let partials: Vec<Vec<f32>> = (0..threads)
            .into_par_iter()
            .map(|t| {
                let mut dw = vec![0.0; cout * k];
                with_columns(scratch, |columns| {
                    for (i, b) in (t * per..((t + 1) * per).min(d.batch)).enumerate() {
                        accumulate(b, &mut dw, columns, i == 0, false);
                    }
                });
                dw
            })
            .collect();
        let mut partials = partials.into_iter();
        let mut dw = partials.next().expect("at least one thread");
        for p in partials {
            dw.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        }
        dw
    } else {
        let mut dw = vec![0.0; cout * k];
        with_columns(scratch, |columns| {
            for b in 0..d.batch {
                accumulate(b, &mut dw, columns, b == 0, true);
            }
        });
        dw
    }
}
