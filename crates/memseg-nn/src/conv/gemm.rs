//! One strided single-precision GEMM call, the building block of every convolution here.

use std::mem::MaybeUninit;

/// A matrix operand: its first element and the distance between neighbours along a row
/// (`col_stride`) and down a column (`row_stride`), in elements. A transposed view is the same
/// pointer with the two strides swapped.
#[derive(Clone, Copy)]
pub(crate) struct Operand {
    pub ptr: *const f32,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl Operand {
    /// A row-major matrix with `cols` columns.
    pub fn rows(data: &[f32], cols: usize) -> Self {
        Self {
            ptr: data.as_ptr(),
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(data: &[f32], cols: usize) -> Self {
        Self {
            ptr: data.as_ptr(),
            row_stride: 1,
            col_stride: cols,
        }
    }
}

/// `dst (+)= lhs · rhs` with `dst` an m x n row-major matrix, `lhs` m x k and `rhs` k x n.
/// With `accumulate` the product is added to `dst`; otherwise `dst` is overwritten. `parallel`
/// splits the product over the rayon pool.
///
/// # Safety
/// `lhs` and `rhs` cover their m x k and k x n matrices at their strides.
pub(crate) unsafe fn gemm(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
    parallel: bool,
) {
    assert!(dst.len() >= m * n, "gemm destination smaller than {m} x {n}");
    // SAFETY: dst holds m x n initialised elements (checked) and is borrowed mutably; the
    // operands are the caller's contract.
    unsafe { gemm_raw((m, n, k), dst.as_mut_ptr(), accumulate, lhs, rhs, parallel) }
}

/// `dst = lhs · rhs` into a destination that need not be initialised: every one of its first
/// m x n elements is written.
///
/// # Safety
/// As [`gemm`].
pub(crate) unsafe fn gemm_write(
    (m, n, k): (usize, usize, usize),
    dst: &mut [MaybeUninit<f32>],
    lhs: Operand,
    rhs: Operand,
    parallel: bool,
) {
    assert!(dst.len() >= m * n, "gemm destination smaller than {m} x {n}");
    // SAFETY: as in `gemm`; without accumulation the destination is only written.
    unsafe { gemm_raw((m, n, k), dst.as_mut_ptr().cast(), false, lhs, rhs, parallel) }
}

/// # Safety
/// `dst` points to m x n elements nothing else accesses during the call (initialised when
/// `accumulate`), and the operands cover their matrices.
unsafe fn gemm_raw(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m * n {
                // SAFETY: within the m x n elements of the contract.
                unsafe { dst.add(i).write(0.0) };
            }
        }
        return;
    }
    let parallelism = if parallel {
        ::gemm::Parallelism::Rayon(rayon::current_num_threads())
    } else {
        ::gemm::Parallelism::None
    };
    // SAFETY: the contract above. dst = alpha·dst + beta·lhs·rhs with alpha = 1 when
    // accumulating (the old value read) and 0 otherwise (dst only written).
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            accumulate,
            lhs.ptr,
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.ptr,
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}
