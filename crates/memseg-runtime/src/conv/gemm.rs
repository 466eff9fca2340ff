//! The GEMM calls of the convolutions (the `gemm` crate, which dispatches on the CPU's features
//! itself) and the bias/activation epilogue that follows them.

use super::Act;
use crate::tensor::SendPtr;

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

/// `dst (+)= lhs · rhs` for row-major matrices with row strides: `(m, n, k)`, `(dst, its row
/// stride, accumulate)`, `(lhs, its row stride)`, `(rhs, its row stride)`, split by rows over
/// the runtime's team ([`crate::pool`]) when `parallel`.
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
    let tasks = if parallel {
        rayon::current_num_threads().min(m)
    } else {
        1
    };
    if tasks > 1 {
        let rows = m.div_ceil(tasks);
        let (d, l, r) = (SendPtr(dst), SendPtr(lhs as *mut f32), SendPtr(rhs as *mut f32));
        crate::pool::for_each(m.div_ceil(rows), |t| {
            let (r0, r1) = (t * rows, ((t + 1) * rows).min(m));
            let (d, l, r) = (&d, &l, &r);
            // SAFETY: rows r0..r1 of dst and lhs lie inside theirs (the caller's contract),
            // and the tasks' rows of dst are disjoint.
            unsafe {
                gemm_strided(
                    (r1 - r0, n, k),
                    (d.0.add(r0 * dst_rs), dst_rs, accumulate),
                    (l.0.add(r0 * lhs_rs), lhs_rs),
                    (r.0 as *const f32, rhs_rs),
                    false,
                )
            };
        });
        return;
    }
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
            gemm::Parallelism::None,
        );
    }
}

/// `dst[m x n] = lhs[m x k] * rhs[k x n]`, all row-major.
pub fn gemm_rows(lhs: &[f32], m: usize, k: usize, rhs: &[f32], n: usize, dst: &mut [f32]) {
    assert!(dst.len() >= m * n, "gemm destination size");
    gemm_raw(lhs, m, k, rhs, n, dst.as_mut_ptr(), m * n * k >= 1 << 18);
}

/// [`gemm_rows`] into a raw destination of at least m x n elements (which may be uninitialised:
/// every element is written), optionally split over the runtime's team.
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
