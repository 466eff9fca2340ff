//! int8 Winograd F(2x2, 3x3) for the stride-1 3x3 convolutions of an int8 network: the direct
//! kernel's exact s32 sums ([`super::kernel`]) with 16 multiplies per 4 outputs instead of 36.
//!
//! All in integers. The input, `q - zero_point` (|.| ≤ 255), goes through `Bᵀ d B`, whose
//! entries are 0 and ±1 (|V| ≤ 1020: an i16). The int8 weights go through `(2G) g (2G)ᵀ`, whose
//! entries are 0, 1 and 2 (|U| ≤ 9 x 63 = 567: an i16). Each transform point is one GEMM of
//! i16 pairs summed into s32 (`vpmaddwd`: on AVX2 as many products per instruction as the
//! direct kernel's u8 x s8 pairs, which need a second instruction to widen), and `Aᵀ M A`
//! (entries 0 and ±1) gives 4x the direct sum, the 4 being 2G's twice. Sums on the way may pass
//! i32's range (M: up to cin x 1020 x 567 each; the output transform adds nine), but the final
//! 4x sum fits ([`MAX_CIN`]), and wrapping arithmetic is exact modulo 2^32: the quotient by 4 is
//! the direct sum exactly, and the direct kernel's epilogue on it gives the same floats.

// The transforms index several small arrays by the same (point, channel) pair; index loops keep
// that visible, and the vectoriser handles them.
#![allow(clippy::needless_range_loop)]

use super::isa::Isa;
use super::lanes::Lanes16;
use crate::conv::Act;
use crate::tensor::{Feat, SendPtr};
use crate::winograd::{TileAt, tile_origins};

/// Transform points per tile (α = 4).
const POINTS: usize = 16;
/// Output channels per weight panel: two AVX2 vectors of s32 sums.
const NR: usize = 16;
/// Channels per step of the transforms (their loops vectorise over it).
const CB: usize = 16;
/// Thinner convolutions stay direct: their transforms would cost more than the multiplies
/// they save.
pub(crate) const MIN_CIN: usize = 32;
/// The widest input for which 4x the direct sum, up to 4 x 9 x cin x 255 x 63, fits in i32.
pub(crate) const MAX_CIN: usize = (i32::MAX as usize) / (4 * 9 * 255 * 63);
/// Layers whose transformed weights take at most this many bytes (256 x 256 channels: 2 MB)
/// run blocks of tiles per thread through all three steps; wider ones split each block's
/// GEMMs by point, so that each point's weights are read once per block.
const NARROW_BYTES: usize = POINTS * 256 * 256 * 2;
/// Bytes of one panel group the GEMM runs a row tile over (in L2 with the rows it multiplies).
const BLOCK_BYTES: usize = 1 << 17;

/// The quantised input of one convolution: u8 NHWC, padded by the convolution's padding (with
/// the zero point), `c4` channels per pixel (the real ones, then zero points).
pub(crate) struct QuantizedMap<'a> {
    pub(crate) data: &'a [u8],
    pub(crate) n: usize,
    /// The padded height and width.
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) c4: usize,
    pub(crate) zero_point: u8,
}

/// The epilogue shared with the direct kernel: `act(sum * multiplier + bias)` per channel.
pub(crate) struct Epilogue<'a> {
    pub(crate) multiplier: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) act: Act,
}

/// `(2G) v` along one axis: F(2,3)'s kernel transform times 2, in integers.
#[inline(always)]
fn g2(v: [i32; 3]) -> [i32; 4] {
    [2 * v[0], v[0] + v[1] + v[2], v[0] - v[1] + v[2], 2 * v[2]]
}

/// The inverse of [`g2`] on its image.
#[inline(always)]
fn g2_inverse(r: [i32; 4]) -> [i32; 3] {
    [r[0] / 2, (r[1] - r[2]) / 2, r[3] / 2]
}

/// `Bᵀ d` along one axis.
#[inline(always)]
fn bt4(d: [i16; 4]) -> [i16; 4] {
    [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]]
}

/// `Aᵀ m` along one axis, wrapping (see the module's comment).
#[inline(always)]
fn at4(m: [i32; 4]) -> [i32; 2] {
    [
        m[0].wrapping_add(m[1]).wrapping_add(m[2]),
        m[1].wrapping_sub(m[2]).wrapping_sub(m[3]),
    ]
}

/// A 3x3 int8 convolution's weights in the Winograd domain.
#[derive(Clone, Debug)]
pub(crate) struct Int8Winograd {
    cin: usize,
    cout: usize,
    /// The reduction: input channels rounded up to a multiple of four, as the quantised input
    /// holds them (the extra ones are zero after the zero point is taken off).
    c4: usize,
    /// Output channels rounded up to whole panels.
    n16: usize,
    /// Per point, per panel of [`NR`] output channels, per pair of input channels: NR x 2 i16,
    /// channel c's pair at 2c, 2c + 1 ([`Int8Winograd::index`]): the `vpmaddwd` operand.
    u: Vec<i16>,
}

impl Int8Winograd {
    /// Whether a stride-1 3x3 convolution with `cin` inputs runs this way.
    pub(crate) fn takes(cin: usize) -> bool {
        (MIN_CIN..=MAX_CIN).contains(&cin)
    }

    fn index(&self, p: usize, ci: usize, co: usize) -> usize {
        p * self.c4 * self.n16 + (co / NR) * self.c4 * NR + (ci / 2) * 2 * NR + 2 * (co % NR) + ci % 2
    }

    /// From quantised weights `q[co][tap][ci]` (tap = ky·3 + kx, |q| ≤ [`super::WEIGHT_MAX`]).
    pub(crate) fn new(q: &[i8], cin: usize, cout: usize) -> Self {
        assert!(Self::takes(cin), "int8 Winograd: {cin} input channels");
        assert_eq!(q.len(), cout * 9 * cin, "int8 Winograd weight size");
        let (c4, n16) = (cin.next_multiple_of(4), cout.next_multiple_of(NR));
        let mut w = Self {
            cin,
            cout,
            c4,
            n16,
            u: Vec::new(),
        };
        let mut u = vec![0i16; POINTS * c4 * n16];
        for co in 0..cout {
            for ci in 0..cin {
                let g = |ky: usize, kx: usize| q[(co * 9 + ky * 3 + kx) * cin + ci] as i32;
                // (2G) g along the height, then along the width.
                let cols: [[i32; 4]; 3] = std::array::from_fn(|kx| g2([g(0, kx), g(1, kx), g(2, kx)]));
                for xi in 0..4 {
                    let row = g2([cols[0][xi], cols[1][xi], cols[2][xi]]);
                    for (nu, &v) in row.iter().enumerate() {
                        u[w.index(xi * 4 + nu, ci, co)] = v as i16;
                    }
                }
            }
        }
        w.u = u;
        w
    }

    /// The int8 weights back, in PyTorch's layout `[cout][cin][ky][kx]` (for the QDQ export).
    pub(crate) fn weights_oihw(&self) -> Vec<i8> {
        let (cin, cout) = (self.cin, self.cout);
        let mut out = vec![0i8; cout * cin * 9];
        for co in 0..cout {
            for ci in 0..cin {
                let u = |xi: usize, nu: usize| self.u[self.index(xi * 4 + nu, ci, co)] as i32;
                let rows: [[i32; 3]; 4] =
                    std::array::from_fn(|xi| g2_inverse([u(xi, 0), u(xi, 1), u(xi, 2), u(xi, 3)]));
                for kx in 0..3 {
                    let col = g2_inverse([rows[0][kx], rows[1][kx], rows[2][kx], rows[3][kx]]);
                    for (ky, &v) in col.iter().enumerate() {
                        out[(co * cin + ci) * 9 + ky * 3 + kx] = v as i8;
                    }
                }
            }
        }
        out
    }

    /// The convolution (stride 1, dilation `d`) of `map` into an `oh x ow` output.
    pub(crate) fn forward(&self, map: &QuantizedMap, d: usize, (oh, ow): (usize, usize), e: &Epilogue) -> Feat {
        assert_eq!(map.c4, self.c4, "int8 Winograd input channels");
        assert!(
            map.data.len() >= map.n * map.h * map.w * map.c4,
            "int8 Winograd input size"
        );
        assert_eq!((oh + 2 * d, ow + 2 * d), (map.h, map.w), "int8 Winograd output size");
        let tiles = tile_origins(map.n, (oh, ow), d, 2);
        let (c4, n16, cout) = (self.c4, self.n16, self.cout);
        let mut out: Vec<f32> = Vec::with_capacity(map.n * oh * ow * cout);
        let out_ptr = SendPtr(out.as_mut_ptr());
        let (v_len, m_len) = (POINTS * c4, POINTS * n16);
        let tile_bytes = 2 * v_len + 4 * m_len;
        let output = |src: &[i32], at: &TileAt| {
            let o = &out_ptr;
            output_tile(src, *at, d, (oh, ow), (cout, n16), e, SendPtr(o.0));
        };
        if POINTS * c4 * n16 * 2 <= NARROW_BYTES {
            // Each thread takes small blocks of tiles through the three steps, in its L2.
            let block = ((1usize << 19) / tile_bytes).max(8);
            crate::pool::for_each_init(
                tiles.len().div_ceil(block),
                || (vec![0i16; block * v_len], vec![0i32; block * m_len]),
                |(v, m), i| {
                    let chunk = &tiles[i * block..((i + 1) * block).min(tiles.len())];
                    let (v, m) = (&mut v[..chunk.len() * v_len], &mut m[..chunk.len() * m_len]);
                    for (dst, at) in v.chunks_exact_mut(v_len).zip(chunk) {
                        input_tile(map, *at, d, dst);
                    }
                    for p in 0..POINTS {
                        // SAFETY: this thread's own buffers, sized for chunk.len() tiles.
                        unsafe { self.point_gemm(p, (v.as_ptr(), chunk.len()), m.as_mut_ptr()) };
                    }
                    for (src, at) in m.chunks_exact(m_len).zip(chunk) {
                        output(src, at);
                    }
                },
            );
        } else {
            // Large equal blocks, each step parallel on its own, the GEMMs split by point.
            let block = ((1usize << 23) / tile_bytes).max(16);
            let block = tiles.len().div_ceil(tiles.len().div_ceil(block).max(1)).max(1);
            let mut v = vec![0i16; block.min(tiles.len()) * v_len];
            let mut m = vec![0i32; block.min(tiles.len()) * m_len];
            for chunk in tiles.chunks(block) {
                let t = chunk.len();
                let (v, m) = (&mut v[..t * v_len], &mut m[..t * m_len]);
                crate::pool::chunks_mut(v, v_len, |i, dst| input_tile(map, chunk[i], d, dst));
                let (vp, mp) = (SendPtr(v.as_mut_ptr()), SendPtr(m.as_mut_ptr()));
                crate::pool::for_each(POINTS, |p| {
                    let (vp, mp) = (&vp, &mp);
                    // SAFETY: point p reads the p-th run of every tile's V and writes the p-th
                    // run of every tile's M: the tasks touch disjoint elements.
                    unsafe { self.point_gemm(p, (vp.0 as *const i16, t), mp.0) };
                });
                crate::pool::for_each(t, |i| output(&m[i * m_len..(i + 1) * m_len], &chunk[i]));
            }
        }
        // SAFETY: the tiles cover every output pixel, and each pixel's cout values were written
        // by the output transform of exactly one tile.
        unsafe { out.set_len(map.n * oh * ow * cout) };
        Feat::new(map.n, oh, ow, cout, out)
    }

    /// `M_p = V_p · U_p` for transform point `p` over `t` tiles.
    ///
    /// # Safety
    /// `v` holds t tiles of POINTS x c4 values and `m` t tiles of POINTS x n16, and nothing
    /// else accesses the p-th runs of `m` during the call.
    unsafe fn point_gemm(&self, p: usize, (v, t): (*const i16, usize), m: *mut i32) {
        let (c4, n16) = (self.c4, self.n16);
        let u = &self.u[p * c4 * n16..(p + 1) * c4 * n16];
        // SAFETY: the caller's contract: t rows of c4 (of n16) values, POINTS·c4 (POINTS·n16)
        // apart, from the p-th run on.
        unsafe {
            gemm_on(
                Isa::in_use(),
                (v.add(p * c4), t, POINTS * c4),
                u,
                (c4, n16),
                (m.add(p * n16), POINTS * n16),
            )
        }
    }
}

/// `c[r] = a[r] · U` for `rows` rows of `a` (k i16 each, lda apart) into rows of `c` (n16 s32,
/// ldc apart), U one point's panels (k x n16 in [`Int8Winograd::index`]'s order), on the path
/// `isa`, which this CPU must support. The products are `vpmaddwd`'s (or `vpdpwssd`'s) pairs,
/// the sums wrap: every path gives the same s32 values.
///
/// # Safety
/// `a` and `c` hold those rows, `u` k x n16 values, k is even and n16 a multiple of [`NR`].
unsafe fn gemm_on(isa: Isa, a: (*const i16, usize, usize), u: &[i16], (k, n16): (usize, usize), c: (*mut i32, usize)) {
    assert!(isa.supported(), "int8 path {isa:?} on a CPU without it");
    assert!(
        u.len() == k * n16 && k.is_multiple_of(2) && n16.is_multiple_of(NR),
        "int8 Winograd GEMM shape"
    );
    // SAFETY: the CPU runs `isa` (asserted above); the rest is the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => x86::gemm_avx512_vnni(a, u, (k, n16), c),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Bw => x86::gemm_avx512_bw(a, u, (k, n16), c),
            #[cfg(target_arch = "x86_64")]
            Isa::AvxVnni => x86::gemm_avx_vnni(a, u, (k, n16), c),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => x86::gemm_avx2(a, u, (k, n16), c),
            _ => gemm_portable(a, u, (k, n16), c),
        }
    }
}

/// The point GEMM in plain integer arithmetic (the baseline path, and the tests' reference).
///
/// # Safety
/// As [`gemm_on`].
unsafe fn gemm_portable(
    (a, rows, lda): (*const i16, usize, usize),
    u: &[i16],
    (k, n16): (usize, usize),
    (c, ldc): (*mut i32, usize),
) {
    for r in 0..rows {
        for co in 0..n16 {
            let mut s = 0i32;
            for ci in 0..k {
                let w = u[(co / NR) * k * NR + (ci / 2) * 2 * NR + 2 * (co % NR) + ci % 2];
                // SAFETY: row r of a holds k values (the caller's contract).
                let x = unsafe { *a.add(r * lda + ci) };
                s = s.wrapping_add(x as i32 * w as i32);
            }
            // SAFETY: row r of c holds n16 values (the caller's contract).
            unsafe { c.add(r * ldc + co).write(s) };
        }
    }
}

/// Rows of the 512-bit register tile: 12 accumulators of a whole panel each, its weight vector
/// and a broadcast fit AVX-512's 32 registers.
const ROWS_512: usize = 12;

type Gemm<'a> = ((*const i16, usize, usize), &'a [i16], (usize, usize), (*mut i32, usize));

/// The loops over column blocks (of about [`BLOCK_BYTES`] of weights) and row tiles of
/// `TILE` rows; `tile(a, lda, u, (k, j0, j1), c, ldc, rows)` computes `rows <= TILE` rows.
///
/// # Safety
/// [`gemm_on`]'s bounds.
#[inline(always)]
#[allow(clippy::type_complexity)]
unsafe fn blocks<const TILE: usize>(
    ((a, rows, lda), u, (k, n16), (c, ldc)): Gemm,
    tile: impl Fn(*const i16, usize, &[i16], (usize, usize, usize), *mut i32, usize, usize),
) {
    let panel = k * NR;
    let cols = (BLOCK_BYTES / (2 * panel)).max(1) * NR;
    for j0 in (0..n16).step_by(cols) {
        let j1 = (j0 + cols).min(n16);
        for i in (0..rows).step_by(TILE) {
            // SAFETY: rows i..i + TILE (or to the end) of a and c, and panels j0..j1 of u:
            // the caller's bounds.
            unsafe {
                tile(
                    a.add(i * lda),
                    lda,
                    u,
                    (k, j0, j1),
                    c.add(i * ldc),
                    ldc,
                    TILE.min(rows - i),
                )
            };
        }
    }
}

/// The 512-bit GEMMs' register tiles, over any [`Lanes16`] (the intrinsics, or the tests'
/// emulation): `rows` (up to [`ROWS_512`]) rows over the panels of columns j0..j1.
///
/// # Safety
/// The CPU runs `V`'s and `madd`'s instructions; the rows and panels are in bounds.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panels_lanes16<V: Lanes16>(
    a: *const i16,
    lda: usize,
    u: &[i16],
    cols: (usize, usize, usize),
    c: *mut i32,
    ldc: usize,
    rows: usize,
    madd: impl Fn(V, V, V) -> V,
) {
    // SAFETY: the caller's contract.
    unsafe {
        match rows {
            12 => panels_lanes16_rows::<V, 12>(a, lda, u, cols, c, ldc, &madd),
            11 => panels_lanes16_rows::<V, 11>(a, lda, u, cols, c, ldc, &madd),
            10 => panels_lanes16_rows::<V, 10>(a, lda, u, cols, c, ldc, &madd),
            9 => panels_lanes16_rows::<V, 9>(a, lda, u, cols, c, ldc, &madd),
            8 => panels_lanes16_rows::<V, 8>(a, lda, u, cols, c, ldc, &madd),
            7 => panels_lanes16_rows::<V, 7>(a, lda, u, cols, c, ldc, &madd),
            6 => panels_lanes16_rows::<V, 6>(a, lda, u, cols, c, ldc, &madd),
            5 => panels_lanes16_rows::<V, 5>(a, lda, u, cols, c, ldc, &madd),
            4 => panels_lanes16_rows::<V, 4>(a, lda, u, cols, c, ldc, &madd),
            3 => panels_lanes16_rows::<V, 3>(a, lda, u, cols, c, ldc, &madd),
            2 => panels_lanes16_rows::<V, 2>(a, lda, u, cols, c, ldc, &madd),
            _ => panels_lanes16_rows::<V, 1>(a, lda, u, cols, c, ldc, &madd),
        }
    }
}

/// R rows over the panels of columns j0..j1: per pair of inputs, one vector holds the
/// whole panel's 16 weight pairs.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panels_lanes16_rows<V: Lanes16, const R: usize>(
    a: *const i16,
    lda: usize,
    u: &[i16],
    (k, j0, j1): (usize, usize, usize),
    c: *mut i32,
    ldc: usize,
    madd: &impl Fn(V, V, V) -> V,
) {
    for j in (j0..j1).step_by(NR) {
        // SAFETY: panel j/NR holds k x NR values of u; rows 0..R of a hold k values and of
        // c j + NR (the caller's bounds); the CPU runs V's instructions.
        unsafe {
            let w = u.as_ptr().add(j * k);
            let mut acc = [V::zero(); R];
            for kk in 0..k / 2 {
                let wv = V::load(w.add(kk * 2 * NR).cast());
                for (r, acc) in acc.iter_mut().enumerate() {
                    *acc = madd(*acc, V::splat(a.add(r * lda + 2 * kk).cast()), wv);
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                acc.store(c.add(r * ldc + j));
            }
        }
    }
}

/// The SIMD point GEMMs: one body per register width, instantiated per instruction set with its
/// multiply-accumulate `madd(acc, a pair broadcast, weight pairs)`.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{NR, ROWS_512, blocks, panels_lanes16};
    use std::arch::x86_64::*;

    /// Pixels per register tile at 256 bits: 6 x 2 accumulators, 2 weight vectors, a broadcast.
    const ROWS_256: usize = 6;

    /// One path's GEMM: `$name`, compiled for `$features`, running [`super::blocks`] of `$rows`
    /// rows with `$tile` and the multiply-accumulate `$madd`.
    macro_rules! gemm_path {
        ($name:ident, $features:literal, $rows:expr, $tile:expr, $madd:expr) => {
            /// # Safety
            /// The CPU has the features named; [`super::gemm_on`]'s bounds.
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $name(
                a: (*const i16, usize, usize),
                u: &[i16],
                kn: (usize, usize),
                c: (*mut i32, usize),
            ) {
                let madd = $madd;
                // SAFETY: the caller's contract.
                unsafe {
                    blocks::<{ $rows }>((a, u, kn, c), |a, lda, u, cols, c, ldc, rows| {
                        $tile(a, lda, u, cols, c, ldc, rows, madd)
                    })
                }
            }
        };
    }

    gemm_path!(gemm_avx2, "avx2", ROWS_256, panels256, |acc, a, w| {
        _mm256_add_epi32(acc, _mm256_madd_epi16(a, w))
    });
    gemm_path!(gemm_avx_vnni, "avx2,avxvnni", ROWS_256, panels256, |acc, a, w| {
        _mm256_dpwssd_avx_epi32(acc, a, w)
    });
    gemm_path!(
        gemm_avx512_bw,
        "avx512f,avx512bw",
        ROWS_512,
        panels_lanes16::<__m512i>,
        |acc, a, w| { _mm512_add_epi32(acc, _mm512_madd_epi16(a, w)) }
    );
    gemm_path!(
        gemm_avx512_vnni,
        "avx512f,avx512bw,avx512vnni",
        ROWS_512,
        panels_lanes16::<__m512i>,
        |acc, a, w| { _mm512_dpwssd_epi32(acc, a, w) }
    );

    /// `rows` (up to [`ROWS_256`]) rows over the panels of columns j0..j1, the register tile's
    /// height fixed at compile time for each.
    ///
    /// # Safety
    /// The CPU runs `madd`'s instructions and has AVX2; the rows and panels are in bounds.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panels256(
        a: *const i16,
        lda: usize,
        u: &[i16],
        cols: (usize, usize, usize),
        c: *mut i32,
        ldc: usize,
        rows: usize,
        madd: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
    ) {
        // SAFETY: the caller's contract.
        unsafe {
            match rows {
                6 => panels256_rows::<6>(a, lda, u, cols, c, ldc, &madd),
                5 => panels256_rows::<5>(a, lda, u, cols, c, ldc, &madd),
                4 => panels256_rows::<4>(a, lda, u, cols, c, ldc, &madd),
                3 => panels256_rows::<3>(a, lda, u, cols, c, ldc, &madd),
                2 => panels256_rows::<2>(a, lda, u, cols, c, ldc, &madd),
                _ => panels256_rows::<1>(a, lda, u, cols, c, ldc, &madd),
            }
        }
    }

    /// R rows over the panels of columns j0..j1, each over the whole reduction: per pair of
    /// inputs, two vectors of 8 channels' weight pairs.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panels256_rows<const R: usize>(
        a: *const i16,
        lda: usize,
        u: &[i16],
        (k, j0, j1): (usize, usize, usize),
        c: *mut i32,
        ldc: usize,
        madd: &impl Fn(__m256i, __m256i, __m256i) -> __m256i,
    ) {
        for j in (j0..j1).step_by(NR) {
            // SAFETY: panel j/NR holds k x NR values of u; rows 0..R of a hold k values and of
            // c j + NR (the caller's bounds); the CPU has AVX2.
            unsafe {
                let w = u.as_ptr().add(j * k);
                let mut acc = [[_mm256_setzero_si256(); 2]; R];
                for kk in 0..k / 2 {
                    let w0 = _mm256_loadu_si256(w.add(kk * 2 * NR).cast());
                    let w1 = _mm256_loadu_si256(w.add(kk * 2 * NR + NR).cast());
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let pair = (a.add(r * lda + 2 * kk) as *const i32).read_unaligned();
                        let av = _mm256_set1_epi32(pair);
                        acc[0] = madd(acc[0], av, w0);
                        acc[1] = madd(acc[1], av, w1);
                    }
                }
                for (r, acc) in acc.iter().enumerate() {
                    let dst = c.add(r * ldc + j) as *mut __m256i;
                    _mm256_storeu_si256(dst, acc[0]);
                    _mm256_storeu_si256(dst.add(1), acc[1]);
                }
            }
        }
    }
}

crate::simd::multiversion! {
    /// `V = Bᵀ d B` of one tile of `map` (`q - zero_point`, zero outside the padded map),
    /// written `[ξ·4 + ν][c4]`.
    fn input_tile(map: &QuantizedMap, at: TileAt, d: usize, dst: &mut [i16]) {
        let (c4, zp) = (map.c4, map.zero_point as i16);
        let rows: [Option<usize>; 4] = std::array::from_fn(|i| Some(at.oy + d * i).filter(|&y| y < map.h));
        let cols: [Option<usize>; 4] = std::array::from_fn(|j| Some(at.ox + d * j).filter(|&x| x < map.w));
        let mut t = [[[0i16; CB]; 4]; 4];
        for c0 in (0..c4).step_by(CB) {
            let cb = CB.min(c4 - c0);
            for (i, r) in rows.iter().enumerate() {
                for (j, col) in cols.iter().enumerate() {
                    let lane = &mut t[i][j];
                    match (r, col) {
                        (Some(r), Some(col)) => {
                            let s = ((at.b * map.h + r) * map.w + col) * c4 + c0;
                            if cb == CB {
                                let src: &[u8; CB] = map.data[s..s + CB].try_into().expect("16 channels");
                                for ch in 0..CB {
                                    lane[ch] = src[ch] as i16 - zp;
                                }
                            } else {
                                for ch in 0..CB {
                                    lane[ch] = if ch < cb { map.data[s + ch] as i16 - zp } else { 0 };
                                }
                            }
                        }
                        _ => *lane = [0; CB],
                    }
                }
            }
            // Along the width, then along the height.
            for row in t.iter_mut() {
                for ch in 0..CB {
                    let v = bt4(std::array::from_fn(|j| row[j][ch]));
                    for j in 0..4 {
                        row[j][ch] = v[j];
                    }
                }
            }
            for j in 0..4 {
                for ch in 0..CB {
                    let v = bt4(std::array::from_fn(|i| t[i][j][ch]));
                    for i in 0..4 {
                        t[i][j][ch] = v[i];
                    }
                }
            }
            for i in 0..4 {
                for j in 0..4 {
                    let o = (i * 4 + j) * c4 + c0;
                    dst[o..o + cb].copy_from_slice(&t[i][j][..cb]);
                }
            }
        }
    }
}

crate::simd::multiversion! {
    /// `Y = Aᵀ M A` of one tile (`[point][n16]` sums), divided by 4, through the epilogue, stored
    /// where the tile's outputs lie in the map (those past its edge are dropped).
    fn output_tile(
        src: &[i32],
        at: TileAt,
        d: usize,
        hw: (usize, usize),
        widths: (usize, usize),
        e: &Epilogue,
        out: SendPtr,
    ) {
        let ((oh, ow), (cout, n16)) = (hw, widths);
        let mut t = [[[0i32; CB]; 4]; 4];
        let mut y = [[[0i32; CB]; 2]; 4];
        for c0 in (0..cout).step_by(CB) {
            let cb = CB.min(cout - c0);
            // n16 is a multiple of CB, so every step reads whole vectors.
            for i in 0..4 {
                for j in 0..4 {
                    let s = (i * 4 + j) * n16 + c0;
                    t[i][j] = src[s..s + CB].try_into().expect("16 channels");
                }
            }
            for i in 0..4 {
                for ch in 0..CB {
                    let v = at4(std::array::from_fn(|j| t[i][j][ch]));
                    y[i][0][ch] = v[0];
                    y[i][1][ch] = v[1];
                }
            }
            for j in 0..2 {
                let ox = at.ox + d * j;
                let z: [[i32; CB]; 2] = {
                    let mut z = [[0i32; CB]; 2];
                    for ch in 0..CB {
                        let v = at4(std::array::from_fn(|i| y[i][j][ch]));
                        z[0][ch] = v[0];
                        z[1][ch] = v[1];
                    }
                    z
                };
                if ox >= ow {
                    continue;
                }
                for (i, zr) in z.iter().enumerate() {
                    let oy = at.oy + d * i;
                    if oy >= oh {
                        continue;
                    }
                    let base = ((at.b * oh + oy) * ow + ox) * cout + c0;
                    for ch in 0..cb {
                        // Exact: the sum is 4x the direct one (see the module's comment).
                        let s = zr[ch] >> 2;
                        let v = e.act.apply(s as f32 * e.multiplier[c0 + ch] + e.bias[c0 + ch]);
                        // SAFETY: (b, oy, ox) is inside the output (checked above), and this
                        // tile is the only one holding this pixel (`Int8Winograd::forward`).
                        unsafe { out.0.add(base + ch).write(v) };
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quant::lanes::Emulated;

    fn values(n: usize, seed: u64, max: i32) -> Vec<i16> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) as i64 % (2 * max as i64 + 1) - max as i64) as i16
            })
            .collect()
    }

    /// Every path this CPU runs gives the portable GEMM's values: row counts around each
    /// register tile's height, several column blocks, and a reduction long enough at the
    /// transforms' extremes (|V| = 1020, |U| = 567) that the sums wrap.
    #[test]
    fn point_gemms_equal_the_integer_definition() {
        crate::quant::tests::log_cpu();
        for (rows, k, n16, extreme) in [(29, 74, 48, false), (13, 8, 16, false), (3, 7600, 48, true)] {
            let (a, u) = if extreme {
                (vec![1020i16; rows * k], vec![567i16; k * n16])
            } else {
                (values(rows * k, 5 + rows as u64, 1020), values(k * n16, 9, 567))
            };
            let mut want = vec![0i32; rows * n16];
            // SAFETY: a holds rows x k, u k x n16, want rows x n16; k is even.
            unsafe { gemm_portable((a.as_ptr(), rows, k), &u, (k, n16), (want.as_mut_ptr(), n16)) };
            if extreme {
                let exact = 1020i64 * 567 * k as i64;
                assert!(exact > i32::MAX as i64 && want[0] == exact as i32, "the sums wrap");
            }
            for isa in Isa::available() {
                let mut got = vec![0i32; rows * n16];
                // SAFETY: as above; the path is one this CPU runs.
                unsafe { gemm_on(isa, (a.as_ptr(), rows, k), &u, (k, n16), (got.as_mut_ptr(), n16)) };
                assert!(got == want, "{isa:?}: {rows} x {k} x {n16}");
            }
            // The AVX-512 GEMMs' loops on any CPU, over emulated lanes.
            let mut got = vec![0i32; rows * n16];
            let gemm = ((a.as_ptr(), rows, k), &u[..], (k, n16), (got.as_mut_ptr(), n16));
            // SAFETY: as above; the emulation runs anywhere.
            unsafe {
                blocks::<ROWS_512>(gemm, |a, lda, u, cols, c, ldc, rows| {
                    panels_lanes16::<Emulated>(a, lda, u, cols, c, ldc, rows, Emulated::dpwssd)
                })
            };
            assert!(got == want, "emulated 512-bit: {rows} x {k} x {n16}");
        }
    }
}
