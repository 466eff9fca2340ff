//! `dst = act(lhs · W + bias)` for the convolutions that are one GEMM on NHWC rows (1x1, and
//! the row-chunk im2col path: stems, MobileNetV2's thin layers), with the bias and activation
//! in the same pass as the multiply.
//!
//! On CPUs with AVX2 + FMA the weights are packed once, when the network is compiled, into
//! panels of 16 output channels ([`Panels`]), and our kernel runs on them: a tile of 6 pixels x
//! 16 channels (AVX2: twelve 8-float registers) or of 8 pixels x 32 channels (AVX-512: sixteen
//! 16-float registers; 12 pixels made LLVM store the accumulators on every step) stays in
//! registers over a block of the reduction, starts from the bias, and is stored once per
//! block, with the activation after the last. The `gemm` crate, which other CPUs keep, packs
//! both operands again on every call (the weights of a 160 -> 960 layer, 600 KB, once per row
//! chunk) and leaves the bias and activation to a second pass over an output that no longer
//! fits the core's L2 (see docs/runtime.md for the figures).

use super::Act;
use super::gemm::{epilogue_rows, gemm_raw};
use memseg_nn::simd::FloatIsa;

/// Output channels per panel; a layer whose channel count is an odd multiple of 8 ends with an
/// 8-wide one.
const PANEL: usize = 16;

/// The weights of a K x N GEMM (row-major `[k][n]` in the source) as consecutive panels of 16
/// columns, each K x 16 contiguous (the last K x 8 when N is an odd multiple of 8): the kernel
/// reads each panel as one stream instead of K rows N floats apart.
#[derive(Clone, Debug)]
pub(crate) struct Panels {
    data: Vec<f32>,
    k: usize,
    n: usize,
}

/// Panels borrowed from wherever they are stored (a convolution's own [`Panels`], or one
/// transform point's block of a Winograd layer's weights).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PanelView<'a> {
    data: &'a [f32],
    k: usize,
    n: usize,
}

impl<'a> PanelView<'a> {
    /// `data` laid out by [`Panels::index`] for a K x N matrix.
    pub(crate) fn new(data: &'a [f32], k: usize, n: usize) -> Self {
        assert!(
            n.is_multiple_of(8) && data.len() == k * n,
            "panels need K x N floats with N a multiple of 8"
        );
        Self { data, k, n }
    }

    /// The row-major K x N matrix back.
    fn unpack(&self) -> Vec<f32> {
        let (k, n) = (self.k, self.n);
        let mut w = vec![0.0; k * n];
        for j0 in (0..n).step_by(PANEL) {
            let width = PANEL.min(n - j0);
            let panel = &self.data[j0 * k..j0 * k + k * width];
            for (row, src) in w.chunks_exact_mut(n).zip(panel.chunks_exact(width)) {
                row[j0..j0 + width].copy_from_slice(src);
            }
        }
        w
    }
}

impl Panels {
    /// Where element (`row`, `col`) of a K x N matrix (N a multiple of 8) lies in the panels:
    /// the panels before it hold K x 16 floats each.
    pub(crate) fn index(k: usize, n: usize, row: usize, col: usize) -> usize {
        let j0 = col - col % PANEL;
        j0 * k + row * PANEL.min(n - j0) + (col - j0)
    }

    /// Weights already laid out by [`Panels::index`].
    pub(crate) fn from_packed(data: Vec<f32>, k: usize, n: usize) -> Self {
        PanelView::new(&data, k, n); // the same sizes' check
        Self { data, k, n }
    }

    /// Packs a row-major K x N matrix (N a multiple of 8).
    #[cfg(test)]
    pub(crate) fn pack(w: &[f32], k: usize, n: usize) -> Self {
        let mut data = vec![0.0; k * n];
        for (row, r) in w.chunks_exact(n).enumerate() {
            for (col, &v) in r.iter().enumerate() {
                data[Self::index(k, n, row, col)] = v;
            }
        }
        Self::from_packed(data, k, n)
    }

    /// The row-major K x N matrix back (for the ONNX export and the int8 quantiser).
    pub(crate) fn unpack(&self) -> Vec<f32> {
        self.view().unpack()
    }

    pub(crate) fn view(&self) -> PanelView<'_> {
        PanelView {
            data: &self.data,
            k: self.k,
            n: self.n,
        }
    }
}

/// The instruction set of a panel kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PanelIsa {
    /// Tiles of 6 pixels x 16 channels in 8-float registers.
    Avx2,
    /// Tiles of 8 pixels x 32 channels in 16-float registers.
    Avx512,
}

impl PanelIsa {
    /// Whether this CPU runs the kernel (the tests run each that it does).
    #[cfg(test)]
    pub(crate) fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            has!("avx2") && has!("fma") && (self == PanelIsa::Avx2 || has!("avx512f"))
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// The kernel of the float path in use ([`FloatIsa::in_use`]).
    pub(crate) fn best() -> Option<PanelIsa> {
        match FloatIsa::in_use() {
            FloatIsa::Avx512 => Some(PanelIsa::Avx512),
            FloatIsa::Avx2 => Some(PanelIsa::Avx2),
            FloatIsa::Baseline => None,
        }
    }
}

/// Whether this CPU runs a panel kernel on a GEMM into `n` channels (which decides, when a
/// network is compiled, whether its weights are packed into [`Panels`]).
pub(crate) fn packs_panels(n: usize) -> bool {
    n > 0 && n.is_multiple_of(8) && PanelIsa::best().is_some()
}

/// The weights of a GEMM convolution, in the form this CPU's kernel reads.
#[derive(Clone, Debug)]
pub(crate) enum GemmWeights<'a> {
    RowMajor(&'a [f32]),
    Panels(&'a Panels),
}

/// `dst[m x n] = act(lhs[m x k] · W + bias)`, `lhs` row-major, on the calling thread. Every
/// element of `dst` is written (it may be uninitialised).
pub(crate) fn gemm_bias_act(
    (lhs, m, k): (&[f32], usize, usize),
    w: GemmWeights,
    (bias, act): (&[f32], Act),
    dst: *mut f32,
) {
    let n = bias.len();
    assert!(lhs.len() >= m * k, "gemm_bias_act lhs size");
    match w {
        GemmWeights::Panels(p) => {
            assert!(p.k == k && p.n == n, "gemm_bias_act panel sizes");
            #[cfg(target_arch = "x86_64")]
            if let Some(isa) = PanelIsa::best().filter(|_| packs_panels(n)) {
                // SAFETY: the CPU runs `isa` (best), lhs holds m x k floats and the panels
                // k x n (checked above), dst m x n floats (the caller's contract).
                unsafe { x86::gemm_panels(isa, (lhs.as_ptr(), m, k), p.view(), (Some(bias), act), (dst, n)) };
                return;
            }
            // Panels are only packed where the kernel runs; this keeps other builds correct.
            let w = p.unpack();
            gemm_raw(lhs, m, k, &w, n, dst, false);
        }
        GemmWeights::RowMajor(w) => {
            assert!(w.len() >= k * n, "gemm_bias_act weight size");
            gemm_raw(lhs, m, k, w, n, dst, false);
        }
    }
    // SAFETY: gemm_raw wrote all m x n elements of dst.
    let out = unsafe { std::slice::from_raw_parts_mut(dst, m * n) };
    epilogue_rows(out, bias, act);
}

/// `dst = lhs · W` for `m` rows of `lhs`, `lda` floats apart, into rows of `dst`, `ldc` floats
/// apart, on the calling thread: the Winograd point GEMMs, whose operands are interleaved by
/// transform point.
///
/// # Safety
/// `lhs` holds m rows of `w.k` floats at stride `lda`, `dst` m rows of `w.n` writable floats at
/// stride `ldc` that nothing else accesses during the call.
pub(crate) unsafe fn gemm_panels_strided(
    (lhs, m, lda): (*const f32, usize, usize),
    w: PanelView,
    (dst, ldc): (*mut f32, usize),
) {
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = PanelIsa::best().filter(|_| packs_panels(w.n)) {
        // SAFETY: the CPU runs `isa` (best); the operands: the caller's contract.
        unsafe { x86::gemm_panels(isa, (lhs, m, lda), w, (None, Act::None), (dst, ldc)) };
        return;
    }
    // Panels are only packed where the kernel runs; this keeps other builds correct.
    let plain = w.unpack();
    // SAFETY: the caller's contract; `plain` is the k x n row-major matrix.
    unsafe {
        super::gemm_strided(
            (m, w.n, w.k),
            (dst, ldc, false),
            (lhs, lda),
            (plain.as_ptr(), w.n),
            false,
        )
    };
}

#[cfg(target_arch = "x86_64")]
pub(super) mod x86 {
    use super::{Act, PANEL, PanelIsa, PanelView};
    use std::arch::x86_64::*;

    /// Longest block of the reduction: a tile's inputs over a block (up to 8 x 512 floats,
    /// 16 KB) stay in L1 while it runs over the block's panels.
    const MAX_BLOCK_K: usize = 512;
    /// Floats of weights one column block holds (128 KB, in L2 with the rows it multiplies).
    const BLOCK_WEIGHTS: usize = 1 << 15;

    /// `dst = act(a · W + bias)` (no bias: 0) for m rows of `a`, `lda` floats apart, into rows of
    /// `dst`, `ldc` floats apart, on `isa`'s tiles.
    ///
    /// # Safety
    /// The CPU runs `isa`; `a` points to m rows of the panels' k
    /// floats, `bias` holds their n floats, `dst` m rows of n writable floats nothing else
    /// accesses.
    pub(crate) unsafe fn gemm_panels(
        isa: PanelIsa,
        a: (*const f32, usize, usize),
        w: PanelView,
        epilogue: (Option<&[f32]>, Act),
        dst: (*mut f32, usize),
    ) {
        // SAFETY: the caller's contract.
        unsafe {
            match isa {
                PanelIsa::Avx2 => gemm_avx2(a, w, epilogue, dst),
                PanelIsa::Avx512 => gemm_avx512(a, w, epilogue, dst),
            }
        }
    }

    /// 6 pixels x 16 channels per register tile (twelve 8-float registers).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gemm_avx2(a: (*const f32, usize, usize), w: PanelView, e: (Option<&[f32]>, Act), d: (*mut f32, usize)) {
        // SAFETY: the caller's contract; the CPU has AVX2 and FMA.
        unsafe { drive(a, w, e, d, 6, rows_avx2) }
    }

    /// 8 pixels x 32 channels per register tile (sixteen 16-float registers).
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn gemm_avx512(a: (*const f32, usize, usize), w: PanelView, e: (Option<&[f32]>, Act), d: (*mut f32, usize)) {
        // SAFETY: the caller's contract; the CPU has AVX-512F, AVX2 and FMA.
        unsafe { drive(a, w, e, d, 8, rows_avx512) }
    }

    /// `rows` (1 to 6) pixels of `block` on the AVX2 tiles (`drive` gets it as a constant
    /// function pointer, which LLVM inlines: the release build has no call per tile).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; the rows lie inside the operands.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(block: &Block, rows: usize, a: *const f32, c: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe {
            match rows {
                6 => block.rows_avx2::<6>(a, c),
                5 => block.rows_avx2::<5>(a, c),
                4 => block.rows_avx2::<4>(a, c),
                3 => block.rows_avx2::<3>(a, c),
                2 => block.rows_avx2::<2>(a, c),
                _ => block.rows_avx2::<1>(a, c),
            }
        }
    }

    /// `rows` (1 to 8) pixels of `block` on the AVX-512 tiles.
    ///
    /// # Safety
    /// The CPU has AVX-512F, AVX2 and FMA; the rows lie inside the operands.
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn rows_avx512(block: &Block, rows: usize, a: *const f32, c: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe {
            match rows {
                8 => block.rows_avx512::<8>(a, c),
                7 => block.rows_avx512::<7>(a, c),
                6 => block.rows_avx512::<6>(a, c),
                5 => block.rows_avx512::<5>(a, c),
                4 => block.rows_avx512::<4>(a, c),
                3 => block.rows_avx512::<3>(a, c),
                2 => block.rows_avx512::<2>(a, c),
                _ => block.rows_avx512::<1>(a, c),
            }
        }
    }

    /// The blocking both tile widths share: equal blocks of the reduction, columns in blocks
    /// whose weights stay in L2, rows `tile_rows` at a time (`rows(block, r, a, c)` runs r of
    /// them, compiled for its path's features).
    ///
    /// # Safety
    /// As [`gemm_panels`]; `rows` runs the tiles of a CPU feature set the caller has.
    #[inline(always)]
    unsafe fn drive(
        (a, m, lda): (*const f32, usize, usize),
        w: PanelView,
        (bias, act): (Option<&[f32]>, Act),
        (dst, ldc): (*mut f32, usize),
        tile_rows: usize,
        rows: unsafe fn(&Block, usize, *const f32, *mut f32),
    ) {
        let (k, n) = (w.k, w.n);
        debug_assert!(bias.is_none_or(|b| b.len() == n) && n.is_multiple_of(8));
        if k == 0 {
            // An empty reduction: the bias alone.
            for i in 0..m {
                for j in 0..n {
                    let b = bias.map_or(0.0, |b| b[j]);
                    // SAFETY: dst holds m rows of n floats.
                    unsafe { dst.add(i * ldc + j).write(act.apply(b)) };
                }
            }
            return;
        }
        // Equal blocks of the reduction, each at most MAX_BLOCK_K long.
        let k_blocks = k.div_ceil(MAX_BLOCK_K);
        let kb_max = k.div_ceil(k_blocks);
        // Columns per block: whole panels whose weights fit BLOCK_WEIGHTS.
        let cols = (BLOCK_WEIGHTS / kb_max / PANEL).max(1) * PANEL;
        let mut k0 = 0;
        while k0 < k {
            let kb = kb_max.min(k - k0);
            let (first, last) = (k0 == 0, k0 + kb == k);
            for j0 in (0..n).step_by(cols) {
                let block = Block {
                    w: &w,
                    lda,
                    ldc,
                    k0,
                    kb,
                    j0,
                    j1: (j0 + cols).min(n),
                    bias: bias.map_or(std::ptr::null(), |b| b.as_ptr()),
                    act,
                    first,
                    last,
                };
                let mut i = 0;
                while i < m {
                    let r = tile_rows.min(m - i);
                    // SAFETY: rows i..i + r of a and dst, and the block's columns, lie inside
                    // the operands (the caller's contract).
                    unsafe { rows(&block, r, a.add(i * lda), dst.add(i * ldc)) };
                    i += r;
                }
            }
            k0 += kb;
        }
    }

    /// One block of the GEMM: reduction steps `k0..k0 + kb`, columns `j0..j1` (whole panels).
    struct Block<'a> {
        w: &'a PanelView<'a>,
        /// Row strides of the input and the output.
        lda: usize,
        ldc: usize,
        k0: usize,
        kb: usize,
        j0: usize,
        j1: usize,
        /// Null for none.
        bias: *const f32,
        act: Act,
        /// The first block starts from the bias, later ones from what the previous stored.
        first: bool,
        /// The last block applies the activation.
        last: bool,
    }

    impl Block<'_> {
        /// Panel `j`'s weights from the block's first reduction step, and its width.
        fn panel(&self, j: usize) -> (*const f32, usize) {
            let (k, n) = (self.w.k, self.w.n);
            let width = PANEL.min(n - j);
            // Panel j starts j·k floats in and holds k x width floats.
            (self.w.data[j * k + self.k0 * width..].as_ptr(), width)
        }

        /// The bias of channels `j..`, or null.
        fn bias_at(&self, j: usize) -> *const f32 {
            if self.bias.is_null() {
                self.bias
            } else {
                // SAFETY: j < n, and the bias holds n floats.
                unsafe { self.bias.add(j) }
            }
        }

        /// R pixels (rows of `a`, lda apart; of `c`, ldc apart) over the block's panels, 8 or
        /// 16 channels a tile.
        #[inline(always)]
        unsafe fn rows_avx2<const R: usize>(&self, a: *const f32, c: *mut f32) {
            let mut j = self.j0;
            while j < self.j1 {
                let (b, width) = self.panel(j);
                // SAFETY: the block's rows and columns are inside a, c and the bias (the
                // caller's bounds); the CPU has AVX2 and FMA.
                unsafe {
                    let (a, c) = (a.add(self.k0), c.add(j));
                    if width == PANEL {
                        self.tile_avx2::<R, 2>(a, b, self.bias_at(j), c);
                    } else {
                        self.tile_avx2::<R, 1>(a, b, self.bias_at(j), c);
                    }
                }
                j += width;
            }
        }

        /// R pixels over the block's panels, two 16-channel panels a tile where there are two
        /// (an 8-channel last panel on the AVX2 tile).
        #[inline(always)]
        unsafe fn rows_avx512<const R: usize>(&self, a: *const f32, c: *mut f32) {
            let mut j = self.j0;
            while j < self.j1 {
                let (b, width) = self.panel(j);
                // SAFETY: as in rows_avx2; the CPU has AVX-512F too.
                unsafe {
                    let (a, c) = (a.add(self.k0), c.add(j));
                    if width == PANEL && j + 2 * PANEL <= self.j1 {
                        self.tile_avx512::<R, 2>(a, [b, self.panel(j + PANEL).0], self.bias_at(j), c);
                        j += 2 * PANEL;
                    } else if width == PANEL {
                        self.tile_avx512::<R, 1>(a, [b, b], self.bias_at(j), c);
                        j += PANEL;
                    } else {
                        self.tile_avx2::<R, 1>(a, b, self.bias_at(j), c);
                        j += width;
                    }
                }
            }
        }

        /// R pixels x 8·V channels over the block's reduction steps, in order (one FMA each).
        #[inline(always)]
        unsafe fn tile_avx2<const R: usize, const V: usize>(
            &self,
            a: *const f32,
            b: *const f32,
            bias: *const f32,
            c: *mut f32,
        ) {
            let (lda, ldc, width) = (self.lda, self.ldc, 8 * V);
            // SAFETY: rows 0..R of a (kb floats each, lda apart) and c (8·V floats, ldc apart),
            // kb x 8·V floats of b and 8·V of bias where there is one: the caller's bounds.
            unsafe {
                let mut acc = [[_mm256_setzero_ps(); V]; R];
                for (r, row) in acc.iter_mut().enumerate() {
                    for (v, s) in row.iter_mut().enumerate() {
                        *s = if !self.first {
                            _mm256_loadu_ps(c.add(r * ldc + 8 * v))
                        } else if bias.is_null() {
                            _mm256_setzero_ps()
                        } else {
                            _mm256_loadu_ps(bias.add(8 * v))
                        };
                    }
                }
                for kk in 0..self.kb {
                    let mut bv = [_mm256_setzero_ps(); V];
                    for (v, w) in bv.iter_mut().enumerate() {
                        *w = _mm256_loadu_ps(b.add(kk * width + 8 * v));
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let av = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                        for (s, w) in row.iter_mut().zip(bv) {
                            *s = _mm256_fmadd_ps(av, w, *s);
                        }
                    }
                }
                for (r, row) in acc.iter().enumerate() {
                    for (v, &s) in row.iter().enumerate() {
                        let y = if self.last { self.act.apply_avx2(s) } else { s };
                        _mm256_storeu_ps(c.add(r * ldc + 8 * v), y);
                    }
                }
            }
        }

        /// R pixels x 16·P channels (P whole panels, `b[p]` from the block's first step) over
        /// the block's reduction steps, in order (one FMA each).
        #[inline(always)]
        unsafe fn tile_avx512<const R: usize, const P: usize>(
            &self,
            a: *const f32,
            b: [*const f32; 2],
            bias: *const f32,
            c: *mut f32,
        ) {
            let (lda, ldc) = (self.lda, self.ldc);
            // SAFETY: rows 0..R of a (kb floats each, lda apart) and c (16·P floats, ldc
            // apart), kb x 16 floats of each b[p] and 16·P of bias where there is one: the
            // caller's bounds.
            unsafe {
                let mut acc = [[_mm512_setzero_ps(); P]; R];
                for (r, row) in acc.iter_mut().enumerate() {
                    for (p, s) in row.iter_mut().enumerate() {
                        *s = if !self.first {
                            _mm512_loadu_ps(c.add(r * ldc + PANEL * p))
                        } else if bias.is_null() {
                            _mm512_setzero_ps()
                        } else {
                            _mm512_loadu_ps(bias.add(PANEL * p))
                        };
                    }
                }
                for kk in 0..self.kb {
                    let mut bv = [_mm512_setzero_ps(); P];
                    for (p, w) in bv.iter_mut().enumerate() {
                        *w = _mm512_loadu_ps(b[p].add(kk * PANEL));
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let av = _mm512_set1_ps(*a.add(r * lda + kk));
                        for (s, w) in row.iter_mut().zip(bv) {
                            *s = _mm512_fmadd_ps(av, w, *s);
                        }
                    }
                }
                for (r, row) in acc.iter().enumerate() {
                    for (p, &s) in row.iter().enumerate() {
                        let y = if self.last { self.act.apply_avx512(s) } else { s };
                        _mm512_storeu_ps(c.add(r * ldc + PANEL * p), y);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{act_f64, assert_within, lcg};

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

    #[test]
    fn panels_unpack_to_the_matrix_they_packed() {
        for (k, n) in [(1, 8), (3, 16), (5, 24), (7, 40), (2, 64)] {
            let w = lcg(k * n, (k * n) as u64);
            let p = Panels::pack(&w, k, n);
            assert_eq!(p.data.len(), k * n);
            assert_eq!(p.unpack(), w, "k{k} n{n}");
            // Panel 1 starts after 16 columns of k rows, its rows `width` apart.
            if n > PANEL {
                let width = PANEL.min(n - PANEL);
                assert_eq!(p.data[PANEL * k + width + 1], w[n + PANEL + 1], "k{k} n{n}");
            }
        }
    }

    /// Every row tail (m mod 6 and mod 8), both panel widths and a mixed one (n = 8, 16, 24, 40), short
    /// reductions (the stem, MobileNetV2's expand layers), ones split into blocks (513, 960:
    /// the bias taken once, the activation only after the last block), columns split into
    /// blocks (n = 528 at k = 96), an empty reduction, each activation: within 1e-6 of the
    /// float64 definition per tensor, from row-major and from packed weights (which take the
    /// kernel where this CPU has it).
    #[test]
    fn fused_gemms_match_the_definition() {
        println!("this CPU's panel kernel: {:?}", PanelIsa::best());
        let mut worst = (0.0f64, 0.0f64);
        for (m, k, n) in [
            (13, 16, 96),
            (7, 24, 24),
            (1, 27, 32),
            (12, 32, 16),
            (11, 48, 40),
            (5, 1, 8),
            (9, 160, 16),
            (8, 513, 24),
            (3, 960, 8),
            (14, 96, 528),
            (2, 0, 16),
            (4, 3, 12),
        ] {
            let (lhs, rhs) = (lcg(m * k, (m * k) as u64), lcg(k * n, (k + n) as u64));
            let bias: Vec<f32> = lcg(n, 7).iter().map(|b| b * 4.0).collect();
            for act in [Act::None, Act::Relu, Act::Relu6] {
                // Scaled so that Relu6 clips some values.
                let lhs: Vec<f32> = lhs.iter().map(|v| v * 8.0).collect();
                let want = definition(&lhs, m, k, &rhs, n, &bias, act);
                let panels = n.is_multiple_of(8).then(|| Panels::pack(&rhs, k, n));
                let mut forms = vec![("row-major", GemmWeights::RowMajor(&rhs))];
                forms.extend(panels.as_ref().map(|p| ("panels", GemmWeights::Panels(p))));
                for (path, weights) in forms {
                    let mut got = vec![f32::NAN; m * n];
                    gemm_bias_act((&lhs, m, k), weights, (&bias, act), got.as_mut_ptr());
                    let case = format!("{path} m{m} k{k} n{n} {act:?}");
                    assert_within(&case, &got, &want, 1e-6, &mut worst);
                }
                // Each panel kernel this CPU runs, not only the one it picks.
                #[cfg(target_arch = "x86_64")]
                for isa in [PanelIsa::Avx2, PanelIsa::Avx512].into_iter().filter(|i| i.supported()) {
                    let Some(p) = &panels else { continue };
                    let mut got = vec![f32::NAN; m * n];
                    // SAFETY: the CPU runs `isa`; lhs holds m x k floats, p k x n, got m x n.
                    unsafe {
                        x86::gemm_panels(
                            isa,
                            (lhs.as_ptr(), m, k),
                            p.view(),
                            (Some(&bias), act),
                            (got.as_mut_ptr(), n),
                        )
                    };
                    let case = format!("{isa:?} m{m} k{k} n{n} {act:?}");
                    assert_within(&case, &got, &want, 1e-6, &mut worst);
                }
            }
        }
        println!("worst relative difference {:.2e}, max abs {:.2e}", worst.0, worst.1);
    }

    /// The Winograd point GEMMs' form: rows of the input and output interleaved with other
    /// points' (strides past k and n), no bias. Within 1e-6 of the definition per tensor, and
    /// the values between the rows are left as they were.
    #[test]
    fn strided_gemms_write_only_their_rows() {
        for (m, k, n, lda, ldc) in [
            (13, 64, 64, 64 * 36, 64 * 36),
            (7, 96, 40, 100, 45),
            (6, 600, 16, 601, 17),
        ] {
            let (lhs, rhs) = (lcg(m * lda, 5), lcg(k * n, 6));
            let panels = Panels::pack(&rhs, k, n);
            let mut dst = vec![f32::NAN; m * ldc];
            // SAFETY: lhs holds m rows of k floats lda apart, dst m rows of n floats ldc apart.
            unsafe { gemm_panels_strided((lhs.as_ptr(), m, lda), panels.view(), (dst.as_mut_ptr(), ldc)) };
            let rows: Vec<f32> = (0..m).flat_map(|i| lhs[i * lda..i * lda + k].to_vec()).collect();
            let want = definition(&rows, m, k, &rhs, n, &vec![0.0; n], Act::None);
            let got: Vec<f32> = (0..m).flat_map(|i| dst[i * ldc..i * ldc + n].to_vec()).collect();
            assert_within(&format!("m{m} k{k} n{n}"), &got, &want, 1e-6, &mut (0.0, 0.0));
            assert!(
                (0..m).all(|i| dst[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan())),
                "m{m} k{k} n{n}: wrote between rows"
            );
        }
    }

    #[test]
    fn only_whole_vectors_of_channels_are_packed() {
        assert!(!packs_panels(12));
        assert!(!packs_panels(0));
    }
}
