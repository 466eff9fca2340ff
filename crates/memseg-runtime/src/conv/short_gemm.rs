//! `dst = act(lhs · rhs + bias)` for the GEMMs with a short reduction: MobileNetV2's expand
//! layers (16 to 32 input channels), the first block's projection and the stem's im2col (27).
//! There the `gemm` crate spends as much time packing its operands as multiplying, and the
//! bias/activation is a second pass over the output. On AVX2 + FMA (without AVX-512) these GEMMs
//! run a kernel of our own instead: a tile of 6 pixels x 16 channels stays in twelve registers
//! over the whole reduction, starting from the bias, and is stored once with the activation
//! applied. The weights are read in place (row-major, K x N): a 16-column panel of a reduction
//! this short is at most 3 KB and stays in L1. Single-threaded on a 2-core AMD EPYC (Zen 3),
//! against the `gemm` crate plus the epilogue, it took 0.60-0.76x the time for K = 16 to 32,
//! 0.83x for K = 48 and the same for K = 64; from K = 96 up the `gemm` crate was as fast or
//! faster, so longer reductions, N not a multiple of 8 and every other CPU keep that path.

use super::Act;
use super::gemm::{epilogue_rows, gemm_raw};

/// The longest reduction the kernel takes.
pub(crate) const SHORT_K_MAX: usize = 48;

/// `dst[m x n] = act(lhs[m x k] · rhs[k x n] + bias)`, all row-major, on the calling thread.
/// Every element of `dst` is written (it may be uninitialised).
pub(crate) fn gemm_bias_act(
    (lhs, m, k): (&[f32], usize, usize),
    (rhs, n): (&[f32], usize),
    (bias, act): (&[f32], Act),
    dst: *mut f32,
) {
    assert!(
        lhs.len() >= m * k && rhs.len() >= k * n && bias.len() == n,
        "gemm_bias_act operand sizes"
    );
    #[cfg(target_arch = "x86_64")]
    if takes_kernel(k, n) {
        // SAFETY: the CPU has AVX2 and FMA (takes_kernel), the operands' sizes were checked
        // above, n is a multiple of 8, and dst holds m x n floats (the caller's contract).
        unsafe { avx2::gemm_bias_act((lhs, m, k), (rhs, n), (bias, act), dst) };
        return;
    }
    gemm_raw(lhs, m, k, rhs, n, dst, false);
    // SAFETY: gemm_raw wrote all m x n elements of dst.
    let out = unsafe { std::slice::from_raw_parts_mut(dst, m * n) };
    epilogue_rows(out, bias, act);
}

/// Whether [`gemm_bias_act`] runs the kernel on this CPU for a `k`-long reduction into `n`
/// channels.
pub(crate) fn takes_kernel(k: usize, n: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        (1..=SHORT_K_MAX).contains(&k)
            && n.is_multiple_of(8)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && !std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (k, n);
        false
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use super::Act;
    use std::arch::x86_64::*;

    /// Rows per block: a block's lhs rows (at most 96 x 48 floats, 18 KB) stay in L1 while
    /// every column panel runs over them.
    const BLOCK_ROWS: usize = 96;

    /// # Safety
    /// The CPU has AVX2 and FMA; `lhs`, `rhs` and `bias` hold m x k, k x n and n floats; `n` is a
    /// multiple of 8; `dst` points to m x n writable floats nothing else accesses.
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn gemm_bias_act(
        (lhs, m, k): (&[f32], usize, usize),
        (rhs, n): (&[f32], usize),
        (bias, act): (&[f32], Act),
        dst: *mut f32,
    ) {
        debug_assert!(n.is_multiple_of(8) && lhs.len() >= m * k && rhs.len() >= k * n && bias.len() >= n);
        let (a, b, bias) = (lhs.as_ptr(), rhs.as_ptr(), bias.as_ptr());
        for i0 in (0..m).step_by(BLOCK_ROWS) {
            let rows = BLOCK_ROWS.min(m - i0);
            let lhs = (a.wrapping_add(i0 * k), rows, k);
            let mut j = 0;
            while j < n {
                let (rhs, epilogue, c) = (
                    (b.wrapping_add(j), n),
                    (bias.wrapping_add(j), act),
                    dst.wrapping_add(i0 * n + j),
                );
                let wide = j + 16 <= n;
                // SAFETY: rows i0..i0 + rows and columns j..j + 16 (or + 8) lie inside the
                // operands and dst (n is a multiple of 8).
                unsafe {
                    if wide {
                        panel::<2>(lhs, rhs, epilogue, c);
                    } else {
                        panel::<1>(lhs, rhs, epilogue, c);
                    }
                }
                j += if wide { 16 } else { 8 };
            }
        }
    }

    /// `rows` rows of one panel of 8·V columns, in tiles of 6 rows and one shorter tile.
    #[inline(always)]
    unsafe fn panel<const V: usize>(
        (a, rows, k): (*const f32, usize, usize),
        (b, n): (*const f32, usize),
        (bias, act): (*const f32, Act),
        c: *mut f32,
    ) {
        let mut i = 0;
        // SAFETY: the caller's bounds, row by row.
        unsafe {
            while i + 6 <= rows {
                tile::<6, V>(a.add(i * k), k, b, n, bias, act, c.add(i * n));
                i += 6;
            }
            let (a, c) = (a.add(i * k), c.add(i * n));
            match rows - i {
                5 => tile::<5, V>(a, k, b, n, bias, act, c),
                4 => tile::<4, V>(a, k, b, n, bias, act, c),
                3 => tile::<3, V>(a, k, b, n, bias, act, c),
                2 => tile::<2, V>(a, k, b, n, bias, act, c),
                1 => tile::<1, V>(a, k, b, n, bias, act, c),
                _ => {}
            }
        }
    }

    /// R rows x 8·V columns: the bias, then the reduction in order (one FMA per term), then the
    /// activation and one store.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const V: usize>(
        a: *const f32,
        k: usize,
        b: *const f32,
        n: usize,
        bias: *const f32,
        act: Act,
        c: *mut f32,
    ) {
        // SAFETY: rows 0..R of a (k floats each, k apart) and of c (n apart), columns 0..8·V of b
        // (k rows, n apart), bias and c: the caller's bounds.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); V]; R];
            for v in 0..V {
                let bv = _mm256_loadu_ps(bias.add(8 * v));
                for row in acc.iter_mut() {
                    row[v] = bv;
                }
            }
            for kk in 0..k {
                let mut bv = [_mm256_setzero_ps(); V];
                for (v, w) in bv.iter_mut().enumerate() {
                    *w = _mm256_loadu_ps(b.add(kk * n + 8 * v));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let av = _mm256_broadcast_ss(&*a.add(r * k + kk));
                    for (s, w) in row.iter_mut().zip(bv) {
                        *s = _mm256_fmadd_ps(av, w, *s);
                    }
                }
            }
            let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
            for (r, row) in acc.iter().enumerate() {
                for (v, &s) in row.iter().enumerate() {
                    let y = match act {
                        Act::None => s,
                        Act::Relu => _mm256_max_ps(s, zero),
                        Act::Relu6 => _mm256_min_ps(_mm256_max_ps(s, zero), six),
                    };
                    _mm256_storeu_ps(c.add(r * n + 8 * v), y);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{act_f64, lcg};
    use memseg_nn::compare::agreement;

    fn definition(lhs: &[f32], m: usize, k: usize, rhs: &[f32], n: usize, bias: &[f32], act: Act) -> Vec<f64> {
        let mut out = Vec::with_capacity(m * n);
        for i in 0..m {
            for j in 0..n {
                let s = (0..k).fold(bias[j] as f64, |s, p| s + lhs[i * k + p] as f64 * rhs[p * n + j] as f64);
                out.push(act_f64(act, s));
            }
        }
        out
    }

    /// Every row tail (m mod 6), both panel widths and a mixed one (n = 8, 16, 24, 40), the
    /// reductions of MobileNetV2 and the stem, the kernel's longest one and one past it, each
    /// activation: within 1e-6 of the float64 definition per tensor, through the dispatch and,
    /// where the CPU has AVX2 and FMA, the kernel itself.
    #[test]
    fn short_reductions_match_the_definition() {
        let has_kernel = cfg!(target_arch = "x86_64") && takes_kernel(16, 16);
        println!("this CPU runs the short-reduction kernel: {has_kernel}");
        let mut worst = (0.0f64, 0.0f64);
        for (m, k, n) in [
            (13, 16, 96),
            (7, 24, 24),
            (1, 27, 32),
            (12, 32, 16),
            (11, 48, 40),
            (5, 1, 8),
            (9, 49, 16),
            (4, 3, 12),
        ] {
            let (lhs, rhs) = (lcg(m * k, (m * k) as u64), lcg(k * n, (k + n) as u64));
            let bias: Vec<f32> = lcg(n, 7).iter().map(|b| b * 4.0).collect();
            for act in [Act::None, Act::Relu, Act::Relu6] {
                // Scaled so that Relu6 clips some values.
                let lhs: Vec<f32> = lhs.iter().map(|v| v * 8.0).collect();
                let want = definition(&lhs, m, k, &rhs, n, &bias, act);
                let mut got = vec![f32::NAN; m * n];
                gemm_bias_act((&lhs, m, k), (&rhs, n), (&bias, act), got.as_mut_ptr());
                let mut runs = vec![("dispatch", got)];
                #[cfg(target_arch = "x86_64")]
                if has_kernel && n.is_multiple_of(8) {
                    let mut direct = vec![f32::NAN; m * n];
                    // SAFETY: the CPU has AVX2 and FMA, n is a multiple of 8, the sizes match.
                    unsafe { avx2::gemm_bias_act((&lhs, m, k), (&rhs, n), (&bias, act), direct.as_mut_ptr()) };
                    runs.push(("kernel", direct));
                }
                for (path, got) in runs {
                    let a = agreement(&got, &want);
                    assert!(
                        a.relative <= 1e-6,
                        "{path} m{m} k{k} n{n} {act:?}: relative {:.2e}, max abs {:.2e}",
                        a.relative,
                        a.max_abs
                    );
                    worst = (worst.0.max(a.relative), worst.1.max(a.max_abs));
                }
            }
        }
        println!("worst relative difference {:.2e}, max abs {:.2e}", worst.0, worst.1);
    }

    #[test]
    fn only_short_reductions_into_whole_vectors_take_the_kernel() {
        assert!(!takes_kernel(SHORT_K_MAX + 1, 16));
        assert!(!takes_kernel(16, 12));
        assert!(!takes_kernel(0, 16));
    }
}
