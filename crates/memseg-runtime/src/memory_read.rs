//! The memory read with the items baked in: per pixel, the cosine similarity to each of the K
//! items, a softmax, and the weighted sum of the items added to the base (Eq. 1-3; the base is
//! the normalised query with the official code's option). On AVX-512 and AVX2 an explicit
//! kernel takes a tile of pixels through all three steps while it sits in L1, its products
//! accumulating in registers; the baseline runs the steps on the GEMM, a chunk at a time.
//! The int8 networks read in int8 ([`Int8Read`]).

use crate::conv::gemm_rows;
use crate::ops::transpose;
use crate::quant::kernel;
use crate::quant::{ActQuant, Int8Conv, Isa, quantize_run};
use crate::tensor::Feat;
use memseg_nn::simd::exp_nonpositive;

/// The memory read with the items baked in: G = base + gamma * softmax(unit(F) M^T) M, base =
/// unit(F) when the query is normalised (the official code), F otherwise.
#[derive(Clone, Debug)]
pub struct MemoryRead {
    /// K x D, row-major.
    pub items: Vec<f32>,
    /// D x K: the transposed items for the similarity product.
    pub items_t: Vec<f32>,
    /// D x [`score_stride`](Self::score_stride): `items_t` with each row padded with zeros to
    /// whole registers, for the explicit kernels' scores.
    items_t_padded: Vec<f32>,
    pub k: usize,
    pub d: usize,
    pub gamma: f32,
    pub normalize_query: bool,
    /// The int8 form, once quantised ([`MemoryRead::quantize`]).
    pub(crate) int8: Option<Box<Int8Read>>,
}

/// The read of an int8 network: its two products as int8 1x1 layers on the dense int8 kernel.
/// The scores take the unit query's codes at the fixed scale 1/127 (zero point 128: a unit
/// vector's components lie in [-1, 1], so no calibration is needed; [`query_code`]) against the items
/// quantised per item (±63). The weighted sum takes the codes of exp(score - max) at 1/127
/// (they lie in (0, 1], the largest exactly 1, so the codes use their whole range; the softmax
/// weights themselves sit near 1/K, a few codes each) against γ·items quantised per channel
/// at ±127 (codes below 128 keep the AVX2 kernel's pair sums exact), and is
/// divided by the sum of the quantised exponentials: a convex combination of the items. The
/// norms, the exponentials and the base stay f32. The QDQ export writes the same steps.
#[derive(Clone, Debug)]
pub(crate) struct Int8Read {
    pub(crate) scores: Int8Conv,
    pub(crate) weighted: Int8Conv,
    /// The scores' zero-point offsets and multipliers, padded with zeros to whole blocks of
    /// the kernel, so that a tile's epilogue can take all its lanes (those past K give 0).
    score_offsets: Vec<i32>,
    score_multipliers: Vec<f32>,
}

/// The unit query's quantisation in the int8 read.
pub(crate) const QUERY_QUANT: ActQuant = ActQuant::new(1.0 / 127.0, 128);
/// The quantisation of the exponentials in the int8 read: in (0, 1], so codes up to 127.
pub(crate) const WEIGHT_QUANT: ActQuant = ActQuant::new(1.0 / 127.0, 0);

/// Lanes of the softmax's registers: each pixel's K scores are stored padded to a multiple.
const LANES: usize = 16;

impl MemoryRead {
    pub fn new(items: Vec<f32>, k: usize, d: usize, gamma: f32, normalize_query: bool) -> Self {
        assert_eq!(items.len(), k * d, "memory items size");
        let items_t = transpose(&items, k, d);
        let stride = k.next_multiple_of(LANES);
        let mut items_t_padded = vec![0.0; d * stride];
        for (padded, row) in items_t_padded.chunks_exact_mut(stride).zip(items_t.chunks_exact(k)) {
            padded[..k].copy_from_slice(row);
        }
        Self {
            items,
            items_t,
            items_t_padded,
            k,
            d,
            gamma,
            normalize_query,
            int8: None,
        }
    }

    /// Switches the read to int8 ([`Int8Read`]): what the int8 networks run.
    pub fn quantize(&mut self) {
        let scaled: Vec<f32> = self.items.iter().map(|v| v * self.gamma).collect();
        let scores = Int8Conv::new(&self.items_t, 1, self.d, self.k, QUERY_QUANT, false);
        let padded = self.k.next_multiple_of(kernel::NR);
        let (_, offsets, multipliers) = scores.pointwise_parts();
        let (mut score_offsets, mut score_multipliers) = (offsets.to_vec(), multipliers.to_vec());
        score_offsets.resize(padded, 0);
        score_multipliers.resize(padded, 0.0);
        self.int8 = Some(Box::new(Int8Read {
            scores,
            // Exponentials at 7 bits (≤ 1, so codes ≤ 127) allow weights at 8.
            weighted: Int8Conv::with_weight_max(&scaled, (1, self.k, self.d), WEIGHT_QUANT, false, 127),
            score_offsets,
            score_multipliers,
        }));
    }

    /// The int8 read's two products (scores, weighted sum), once quantised.
    pub(crate) fn int8(&self) -> Option<(&Int8Conv, &Int8Conv)> {
        self.int8.as_ref().map(|q| (&q.scores, &q.weighted))
    }

    /// The read for every pixel, in place: G = F + γ·softmax(F̂·Mᵀ)·M (F̂ = F / ‖F‖, and G
    /// starts from F̂ instead of F with `normalize_query`). Rows are taken in per-thread chunks
    /// that run all steps while the chunk is in cache; F's buffer becomes G's, so the map is
    /// neither copied nor a second one allocated.
    pub fn forward(&self, mut f: Feat) -> Feat {
        assert_eq!(f.c, self.d, "memory dimension");
        // Whole tiles of the kernel's pixels per chunk, so that only the last chunk can end in
        // a part tile; four chunks a thread, as even as that allows (MobileNetV2's 1376 pixels
        // on two threads: 704 and 672 pixels; in multiples of 24 they were 768 and 608).
        let tile = match &self.int8 {
            Some(_) => Isa::in_use().tile_rows(),
            None => f32_tile_pixels(),
        };
        let chunk = f
            .pixels()
            .div_ceil(4 * rayon::current_num_threads().max(1))
            .clamp(24, 264)
            .next_multiple_of(tile);
        match &self.int8 {
            Some(q) => crate::pool::chunks_mut(&mut f.data, chunk * self.d, |_, x| {
                read_rows_int8(self, q, Isa::in_use(), x)
            }),
            None => crate::pool::chunks_mut(&mut f.data, chunk * self.d, |_, x| read_rows(self, x)),
        }
        f
    }

    /// The length of a pixel's row of scores: K padded to whole registers of [`LANES`].
    fn score_stride(&self) -> usize {
        self.k.next_multiple_of(LANES)
    }
}

impl MemoryRead {
    /// The item each pixel addresses most (argmax of its scores, Eq. 1-2), in (n, y, x) order.
    /// The cosine's 1/|f| is a positive factor of a pixel's every score, so the argmax of the
    /// plain products is the argmax of the cosines. Ties go to the lower index.
    pub fn nearest(&self, f: &Feat) -> Vec<u32> {
        assert_eq!(f.c, self.d, "memory dimension");
        let rows = f.pixels();
        let mut scores = vec![0.0f32; rows * self.k];
        gemm_rows(&f.data, rows, self.d, &self.items_t, self.k, &mut scores);
        scores
            .chunks_exact(self.k)
            .map(|s| {
                let mut best = 0;
                for (j, &v) in s.iter().enumerate() {
                    if v > s[best] {
                        best = j;
                    }
                }
                best as u32
            })
            .collect()
    }
}

/// Pixels a tile of the f32 read's explicit kernels takes: on AVX-512, and on AVX2.
const AVX512_TILE: usize = 8;
const AVX2_TILE: usize = 3;

/// Pixels a tile of the f32 read's kernel on the float path in use takes ([`read_rows`]).
fn f32_tile_pixels() -> usize {
    use memseg_nn::simd::FloatIsa;
    if FloatIsa::avx512() {
        AVX512_TILE
    } else if FloatIsa::avx2() {
        AVX2_TILE
    } else {
        1
    }
}

/// The read of a chunk of pixels (whole rows of `m.d` values), in place, on the float path in
/// use.
fn read_rows(m: &MemoryRead, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use memseg_nn::simd::FloatIsa;
        if FloatIsa::avx512() {
            // SAFETY: the float path in use, which the CPU has, is AVX-512 (with AVX2 and FMA).
            return unsafe { x86::read_rows_avx512(m, x) };
        }
        if FloatIsa::avx2() {
            // SAFETY: the float path in use, which the CPU has, has AVX2 and FMA.
            return unsafe { x86::read_rows_avx2(m, x) };
        }
    }
    read_rows_on_gemm(m, x)
}

/// The explicit kernels: P pixels at a time, each step on registers of `V`.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{AVX2_TILE, AVX512_TILE, MemoryRead, inv_norm, sum_of_squares};
    use crate::quant::kernel::{SumVector, TileEpilogue};
    use crate::simd::{Vector, exp_nonpositive};
    use std::arch::x86_64::{__m256, __m512};

    /// The int8 read's weighted sums of one tile's pixels onto their base, on the kernel's
    /// registers: `v = v · scale + (sum · multiplier) · inv_sum` per value, the operations of
    /// [`super::read_tile_int8`]'s loop in its order (the same bits). `x` is the tile's first
    /// pixel (`d` values a pixel), the run's channels start at `c0`, `multipliers` from there.
    pub(super) struct WeightedOnto<'a> {
        pub(super) x: *mut f32,
        pub(super) d: usize,
        pub(super) c0: usize,
        pub(super) scale: &'a [f32],
        pub(super) inv_sums: &'a [f32],
        pub(super) multipliers: &'a [f32],
    }

    impl TileEpilogue for WeightedOnto<'_> {
        #[inline(always)]
        unsafe fn apply<S: SumVector>(&self, r: usize, ch: usize, sums: S) {
            // SAFETY: the caller's contract: pixel r of the tile and channels c0 + ch ..
            // + LANES lie inside x's pixels and the run's multipliers.
            unsafe {
                let read = S::Float::mul(sums.as_float(), S::Float::load(self.multipliers.as_ptr().add(ch)));
                let read = S::Float::mul(read, S::Float::splat(self.inv_sums[r]));
                let p = self.x.add(r * self.d + self.c0 + ch);
                S::Float::fmadd(S::Float::load(p), S::Float::splat(self.scale[r]), read).store(p);
            }
        }
    }

    /// The int8 read's scores of one tile's pixels into their rows (`stride` floats a pixel,
    /// from lane `c0`), on the kernel's registers: `(sum - offset) · multiplier`, the operations
    /// of [`super::read_tile_int8`]'s loop through the sums (the same bits); `offsets` and
    /// `multipliers` from `c0`, padded to whole blocks.
    pub(super) struct ScoresInto<'a> {
        pub(super) out: *mut f32,
        pub(super) stride: usize,
        pub(super) c0: usize,
        pub(super) offsets: &'a [i32],
        pub(super) multipliers: &'a [f32],
    }

    impl TileEpilogue for ScoresInto<'_> {
        #[inline(always)]
        unsafe fn apply<S: SumVector>(&self, r: usize, ch: usize, sums: S) {
            // SAFETY: the caller's contract: pixel r's row holds lanes c0 + ch .. + LANES, and
            // the padded operands hold them too.
            unsafe {
                let v = sums.minus_as_float(self.offsets.as_ptr().add(ch));
                let v = S::Float::mul(v, S::Float::load(self.multipliers.as_ptr().add(ch)));
                v.store(self.out.add(r * self.stride + self.c0 + ch));
            }
        }
    }

    /// Tiles of 8 pixels; scores in pairs of registers (32 items), sums in 32 channels: 16
    /// accumulators of the 32 registers.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn read_rows_avx512(m: &MemoryRead, x: &mut [f32]) {
        read_tiles::<__m512, AVX512_TILE, 2, 2>(m, x)
    }

    /// Tiles of 3 pixels; scores in threes of registers (24 items), sums in 24 channels: 9
    /// accumulators of the 16 registers. Tiles of 4 (12 accumulators, with the 3 item
    /// registers and the broadcast all 16) spilled and took 2.1x as long (this kernel timed on
    /// a Zen 5 with the AVX-512 one switched off, docs/history/runtime.md).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn read_rows_avx2(m: &MemoryRead, x: &mut [f32]) {
        read_tiles::<__m256, AVX2_TILE, 3, 3>(m, x)
    }

    /// `rows` rows of scores (stride `stride`, `k` used) in place: exp(score - max), the
    /// lanes past `k` 0 (the int8 read's exponentials).
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn exps_avx512(scores: &mut [f32], (stride, k): (usize, usize), rows: usize) {
        // SAFETY: the caller's contract: `rows` rows of `stride` floats, whole registers.
        unsafe { exp_rows::<__m512>(scores, (stride, k), rows) }
    }

    /// The unit query's codes of each of `rows` pixels ([`super::query_code`]), and its
    /// 1 / ‖x‖ into `inv_norms`.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn query_codes_avx512(x: &[f32], d: usize, codes: (&mut [u8], usize), inv_norms: &mut [f32]) {
        // SAFETY: the CPU has the features; the caller checked the sizes.
        unsafe { query_codes::<__m512>(x, d, codes, inv_norms) }
    }

    /// [`query_codes_avx512`] on AVX2.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn query_codes_avx2(x: &[f32], d: usize, codes: (&mut [u8], usize), inv_norms: &mut [f32]) {
        // SAFETY: as above.
        unsafe { query_codes::<__m256>(x, d, codes, inv_norms) }
    }

    /// # Safety
    /// The CPU has `V`'s instructions and FMA; `x` holds the pixels of `d` values, `codes`
    /// (pixel stride `.1` ≥ d) and `inv_norms` one row each.
    #[inline(always)]
    unsafe fn query_codes<V: Vector>(x: &[f32], d: usize, (codes, step): (&mut [u8], usize), inv_norms: &mut [f32]) {
        // SAFETY: the caller's contract; every access lies inside a pixel's d values and its
        // codes.
        unsafe {
            match inv_norms.len() {
                8 => inv_norms.copy_from_slice(&super::inv_norms_tile::<8>(x, d)),
                4 => inv_norms.copy_from_slice(&super::inv_norms_tile::<4>(x, d)),
                _ => {
                    for (px, inv) in x.chunks_exact(d).zip(inv_norms.iter_mut()) {
                        *inv = super::inv_norm(super::sum_of_squares(px));
                    }
                }
            }
            for (r, (px, &inv)) in x.chunks_exact(d).zip(inv_norms.iter()).enumerate() {
                let factor = inv * 127.0;
                let dst = &mut codes[r * step..r * step + d];
                let done = crate::quant::scaled_codes_vector::<V>(dst, px, factor, super::QUERY_QUANT.zero_point);
                for (c, &v) in dst.iter_mut().zip(px).skip(done) {
                    *c = super::query_code(v, factor);
                }
            }
        }
    }

    /// [`exps_avx512`] on AVX2.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn exps_avx2(scores: &mut [f32], (stride, k): (usize, usize), rows: usize) {
        // SAFETY: as for exps_avx512.
        unsafe { exp_rows::<__m256>(scores, (stride, k), rows) }
    }

    /// What the last register of a row of `k` scores adds, `lanes` wide: 0 on the lanes below
    /// k, -inf past it.
    #[inline(always)]
    fn last_register_penalty(k: usize, lanes: usize) -> [f32; 16] {
        let last = (k.div_ceil(lanes) - 1) * lanes;
        let mut penalty = [0.0f32; 16];
        for (l, p) in penalty.iter_mut().enumerate().take(lanes) {
            *p = if last + l < k { 0.0 } else { f32::NEG_INFINITY };
        }
        penalty
    }

    /// [`exps_avx512`]'s rows on `V`: the lanes past `k` are masked in the registers by
    /// adding -inf (a score is finite, so it stays itself where 0 is added), never stored
    /// first: scalar stores just before a vector load of the same row stall its forwarding,
    /// and took more time than the exponentials.
    ///
    /// # Safety
    /// The CPU has `V`'s instructions and FMA; `rows` rows of `stride` floats (a multiple of
    /// `V::LANES`, at least `k`) lie in `scores`.
    #[inline(always)]
    unsafe fn exp_rows<V: Vector>(scores: &mut [f32], (stride, k): (usize, usize), rows: usize) {
        let registers = k.div_ceil(V::LANES);
        // SAFETY: the caller's contract; `registers` whole registers lie in each row.
        unsafe {
            let penalty = V::load(last_register_penalty(k, V::LANES).as_ptr());
            for r in 0..rows {
                let row = scores.as_mut_ptr().add(r * stride);
                let masked = |i: usize| {
                    let v = V::load(row.add(i * V::LANES));
                    if i == registers - 1 { V::add(v, penalty) } else { v }
                };
                let mut max = masked(0);
                for i in 1..registers {
                    max = V::max(max, masked(i));
                }
                let max = V::splat(max.reduce_max());
                for i in 0..registers {
                    exp_nonpositive(V::sub(masked(i), max)).store(row.add(i * V::LANES));
                }
            }
        }
    }

    /// Every whole tile of `P` pixels in place, then the last part tile through a zero-padded
    /// copy (a pixel of zeros reads as zeros and is not written back). `NV`: score registers
    /// per pass over a tile; `CB`: channel registers per pass of the weighted sum.
    #[inline(always)]
    fn read_tiles<V: Vector, const P: usize, const NV: usize, const CB: usize>(m: &MemoryRead, x: &mut [f32]) {
        let d = m.d;
        let rows = x.len() / d;
        let mut scores = vec![0.0f32; P * m.score_stride()];
        let whole = rows / P * P;
        for tile in x[..whole * d].chunks_exact_mut(P * d) {
            // SAFETY: the caller's target features; the tile holds P pixels of d values.
            unsafe { read_tile::<V, P, NV, CB>(m, tile.as_mut_ptr(), &mut scores) };
        }
        if whole < rows {
            let part = &mut x[whole * d..];
            let mut tile = vec![0.0f32; P * d];
            tile[..part.len()].copy_from_slice(part);
            // SAFETY: as above, on the padded copy.
            unsafe { read_tile::<V, P, NV, CB>(m, tile.as_mut_ptr(), &mut scores) };
            part.copy_from_slice(&tile[..part.len()]);
        }
    }

    /// One tile of `P` pixels at `x`: norms, every score (before any pixel is overwritten),
    /// the softmax per pixel, then the weighted sums onto the base.
    ///
    /// # Safety
    /// The CPU has `V`'s instructions and FMA; `x` holds P pixels of `m.d` values; `scores`
    /// holds P rows of `m.score_stride()`.
    #[inline(always)]
    unsafe fn read_tile<V: Vector, const P: usize, const NV: usize, const CB: usize>(
        m: &MemoryRead,
        x: *mut f32,
        scores: &mut [f32],
    ) {
        let (d, k, stride, lanes) = (m.d, m.k, m.score_stride(), V::LANES);
        // SAFETY: the caller's contract; every offset below stays inside x, scores, items
        // (k x d) and items_t_padded (d x stride, stride ≥ every register's last lane).
        unsafe {
            let mut inv_norms = [0.0f32; P];
            for (p, inv) in inv_norms.iter_mut().enumerate() {
                let px = std::slice::from_raw_parts(x.add(p * d), d);
                *inv = inv_norm(sum_of_squares(px));
            }
            let registers = k.div_ceil(lanes);
            let mut r = 0;
            while r < registers {
                let (items, out) = (
                    m.items_t_padded.as_ptr().add(r * lanes),
                    scores.as_mut_ptr().add(r * lanes),
                );
                if r + NV <= registers {
                    scores_block::<V, P, NV>(x, d, items, stride, out);
                    r += NV;
                } else {
                    scores_block::<V, P, 1>(x, d, items, stride, out);
                    r += 1;
                }
            }
            softmax_tile::<V, P>(scores.as_mut_ptr(), (stride, k), &inv_norms, m.gamma);
            let base = if m.normalize_query { inv_norms } else { [1.0; P] };
            let (w, items) = (scores.as_ptr(), m.items.as_ptr());
            let mut c0 = 0;
            while c0 + CB * lanes <= d {
                weighted_block::<V, P, CB>((x, d, c0), (w, stride, k), items, &base);
                c0 += CB * lanes;
            }
            while c0 + lanes <= d {
                weighted_block::<V, P, 1>((x, d, c0), (w, stride, k), items, &base);
                c0 += lanes;
            }
            for c in c0..d {
                for (p, &s) in base.iter().enumerate() {
                    let out = x.add(p * d + c);
                    let mut acc = 0.0;
                    for j in 0..k {
                        acc += *w.add(p * stride + j) * *items.add(j * d + c);
                    }
                    *out = (*out).mul_add(s, acc);
                }
            }
        }
    }

    /// Each of `P` rows of scores (stride `stride`, `k` used) in place: γ·softmax(row · scale),
    /// on registers, the lanes past `k` made -inf so they weigh 0. The rows are independent,
    /// so one's chain of dependent steps overlaps the next's.
    ///
    /// # Safety
    /// As [`read_tile`].
    #[inline(always)]
    unsafe fn softmax_tile<V: Vector, const P: usize>(
        scores: *mut f32,
        (stride, k): (usize, usize),
        scales: &[f32; P],
        gamma: f32,
    ) {
        let registers = k.div_ceil(V::LANES);
        // SAFETY: the caller's contract; `registers` whole registers fit in a row.
        unsafe {
            // The lanes past k become -inf in the registers (see `exp_rows`).
            let penalty = V::load(last_register_penalty(k, V::LANES).as_ptr());
            for (p, &scale) in scales.iter().enumerate() {
                let row = scores.add(p * stride);
                let scale = V::splat(scale);
                let mut max = V::splat(f32::NEG_INFINITY);
                for r in 0..registers {
                    let mut s = V::mul(V::load(row.add(r * V::LANES)), scale);
                    if r == registers - 1 {
                        s = V::add(s, penalty);
                    }
                    s.store(row.add(r * V::LANES));
                    max = V::max(max, s);
                }
                let max = V::splat(max.reduce_max());
                let mut sum = V::zero();
                for r in 0..registers {
                    let e = exp_nonpositive(V::sub(V::load(row.add(r * V::LANES)), max));
                    e.store(row.add(r * V::LANES));
                    sum = V::add(sum, e);
                }
                let norm = V::splat(gamma / sum.reduce_add());
                for r in 0..registers {
                    V::mul(V::load(row.add(r * V::LANES)), norm).store(row.add(r * V::LANES));
                }
            }
        }
    }

    /// The raw scores x · item of `P` pixels against `NV` registers of items: the items' rows
    /// at `items` (stride `stride`), into the same columns of `out` (P rows of `stride`).
    ///
    /// # Safety
    /// As [`read_tile`].
    #[inline(always)]
    unsafe fn scores_block<V: Vector, const P: usize, const NV: usize>(
        x: *const f32,
        d: usize,
        items: *const f32,
        stride: usize,
        out: *mut f32,
    ) {
        // SAFETY: the caller's contract.
        unsafe {
            let mut acc = [[V::zero(); NV]; P];
            for j in 0..d {
                let mut b = [V::zero(); NV];
                for (v, b) in b.iter_mut().enumerate() {
                    *b = V::load(items.add(j * stride + v * V::LANES));
                }
                for (p, acc) in acc.iter_mut().enumerate() {
                    let a = V::splat(*x.add(p * d + j));
                    for (acc, &b) in acc.iter_mut().zip(&b) {
                        *acc = V::fmadd(a, b, *acc);
                    }
                }
            }
            for (p, acc) in acc.iter().enumerate() {
                for (v, a) in acc.iter().enumerate() {
                    a.store(out.add(p * stride + v * V::LANES));
                }
            }
        }
    }

    /// Channels c0..c0 + CB·LANES of `P` pixels: base · scale + Σ_j w_j · item_j, in place.
    ///
    /// # Safety
    /// As [`read_tile`]; the weights' rows (stride `stride`) hold `k` weights.
    #[inline(always)]
    unsafe fn weighted_block<V: Vector, const P: usize, const CB: usize>(
        (x, d, c0): (*mut f32, usize, usize),
        (w, stride, k): (*const f32, usize, usize),
        items: *const f32,
        base: &[f32; P],
    ) {
        // SAFETY: the caller's contract.
        unsafe {
            let mut acc = [[V::zero(); CB]; P];
            for j in 0..k {
                let mut b = [V::zero(); CB];
                for (v, b) in b.iter_mut().enumerate() {
                    *b = V::load(items.add(j * d + c0 + v * V::LANES));
                }
                for (p, acc) in acc.iter_mut().enumerate() {
                    let a = V::splat(*w.add(p * stride + j));
                    for (acc, &b) in acc.iter_mut().zip(&b) {
                        *acc = V::fmadd(a, b, *acc);
                    }
                }
            }
            for (p, acc) in acc.iter().enumerate() {
                let s = V::splat(base[p]);
                for (v, &a) in acc.iter().enumerate() {
                    let out = x.add(p * d + c0 + v * V::LANES);
                    V::fmadd(V::load(out), s, a).store(out);
                }
            }
        }
    }
}

crate::simd::multiversion! {
    /// The read of a chunk of pixels, in place, on the GEMM (the baseline path). Cosine similarity = (x · item) / ‖x‖ (the
    /// items are unit vectors), so each pixel's K scores are scaled rather than its d values;
    /// γ is folded into the softmax weights, and the weighted sum accumulates onto the base.
    /// Every score is taken before the first pixel is overwritten.
    ///
    /// Plain loops only: a closure handed to an iterator adaptor is compiled as a function of
    /// its own, without this body's instruction set, and ran several times slower.
    fn read_rows_on_gemm(m: &MemoryRead, x: &mut [f32]) {
        let (d, k) = (m.d, m.k);
        let kp = m.score_stride();
        let rows = x.len() / d;
        let mut inv_norms = vec![0.0f32; rows];
        for r in 0..rows {
            inv_norms[r] = inv_norm(sum_of_squares(&x[r * d..(r + 1) * d]));
        }
        let mut weights = vec![0.0f32; rows * kp];
        // SAFETY: x is rows x d, items_t d x k, weights rows x kp (k used).
        unsafe {
            crate::conv::gemm_strided(
                (rows, k, d),
                (weights.as_mut_ptr(), kp, false),
                (x.as_ptr(), d),
                (m.items_t.as_ptr(), k),
                false,
            );
        }
        for r in 0..rows {
            softmax_scaled(&mut weights[r * kp..(r + 1) * kp], k, inv_norms[r], m.gamma);
        }
        if m.normalize_query {
            for r in 0..rows {
                let s = inv_norms[r];
                for v in x[r * d..(r + 1) * d].iter_mut() {
                    *v *= s;
                }
            }
        }
        // SAFETY: weights is rows x kp (k used), items k x d, x rows x d; the scores that
        // needed x are all taken, so x is the accumulated destination now.
        unsafe {
            crate::conv::gemm_strided(
                (rows, d, k),
                (x.as_mut_ptr(), d, true),
                (weights.as_ptr(), kp),
                (m.items.as_ptr(), d),
                false,
            );
        }
    }
}

/// The int8 read of a chunk of pixels, in place ([`Int8Read`]), a tile of pixels at a time
/// (the int8 kernel's tile: 8 on the 512-bit paths, 4 on the others) so that its codes, scores
/// and sums stay in L1: the unit queries' codes, the scores on the kernel's tile, the
/// exponentials and their codes, then per block of channels the weighted sum on the tile and
/// base · scale + sum / Σ exponentials, on the int8 kernels' path `isa` (the one in use; the
/// portable one takes every tile through [`kernel::Sums`] and plain loops).
fn read_rows_int8(m: &MemoryRead, q: &Int8Read, isa: Isa, x: &mut [f32]) {
    let (d, k, p) = (m.d, m.k, isa.tile_rows());
    let mut bufs = TileBuffers {
        query: vec![QUERY_QUANT.zero_point; p * d.next_multiple_of(4)],
        exps: vec![WEIGHT_QUANT.zero_point; p * k.next_multiple_of(4)],
        scores: vec![0.0; p * m.score_stride()],
        sums: [[0; 2 * kernel::NR]; kernel::MR],
    };
    for tile in x.chunks_mut(p * d) {
        read_tile_int8(m, q, isa, tile, &mut bufs);
    }
}

/// A tile's working buffers.
struct TileBuffers {
    /// Per pixel, the unit query's codes (d rounded up to four).
    query: Vec<u8>,
    /// Per pixel, the exponentials' codes (k rounded up to four).
    exps: Vec<u8>,
    /// Per pixel, its scores, then its exponentials (score_stride floats).
    scores: Vec<f32>,
    sums: kernel::Sums,
}

crate::simd::multiversion! {
    /// One tile of [`read_rows_int8`] (`x`: up to the tile's pixels). Plain loops (see
    /// [`read_rows_on_gemm`]) around the int8 kernel's tiles.
    fn read_tile_int8(m: &MemoryRead, q: &Int8Read, isa: Isa, x: &mut [f32], b: &mut TileBuffers) {
        let (d, k) = (m.d, m.k);
        let (d4, k4) = (d.next_multiple_of(4), k.next_multiple_of(4));
        let rows = x.len() / d;
        let mut inv_norms = [0.0f32; kernel::MR];
        query_codes(x, d, (&mut b.query, d4), &mut inv_norms[..rows]);
        let tile = |a, step, weights, blocks| pointwise_tile(a, (step, rows), weights, blocks);
        // The scores: (sum - offset) · multiplier, in one or two blocks of items at a time.
        let (packed, offsets, multipliers) = q.scores.pointwise_parts();
        let per = if isa.pairs_blocks() { 2 } else { 1 };
        let mut inv_sums = [0.0f32; kernel::MR];
        let (scores, stride) = (&mut b.scores, m.score_stride());
        for (blocks, c0, lanes) in block_runs(k, per) {
            let t = tile(&b.query, d4, packed, blocks.clone());
            // On the registers where the scores' rows hold the run's whole blocks.
            #[cfg(target_arch = "x86_64")]
            if c0 + blocks.len() * kernel::NR <= stride {
                let into = x86::ScoresInto {
                    out: scores.as_mut_ptr(),
                    stride,
                    c0,
                    offsets: &q.score_offsets[c0..],
                    multipliers: &q.score_multipliers[c0..],
                };
                if kernel::dot_tile_into(isa, &t, &into) {
                    continue;
                }
            }
            kernel::dot_tile(isa, &t, &mut b.sums);
            let (offsets, multipliers) = (&offsets[c0..c0 + lanes], &multipliers[c0..c0 + lanes]);
            for r in 0..rows {
                let dst = &mut scores[r * stride + c0..r * stride + c0 + lanes];
                for (((d, &s), &o), &m) in dst.iter_mut().zip(&b.sums[r]).zip(offsets).zip(multipliers) {
                    *d = (s - o) as f32 * m;
                }
            }
        }
        exps(scores, (stride, k), rows);
        for r in 0..rows {
            let row = &scores[r * stride..(r + 1) * stride];
            let codes = &mut b.exps[r * k4..r * k4 + k];
            quantize_run(codes, &row[..k], WEIGHT_QUANT);
            let sum: u32 = codes.iter().map(|&c| c as u32).sum();
            inv_sums[r] = 1.0 / (sum as f32 * WEIGHT_QUANT.scale);
        }
        // The weighted sums onto the base, a block (or pair) of channels at a time: on the
        // registers where the run's channels are whole vectors, through the sums elsewhere.
        let (packed, _, multipliers) = q.weighted.pointwise_parts();
        let scale = if m.normalize_query { inv_norms } else { [1.0f32; kernel::MR] };
        for (blocks, c0, lanes) in block_runs(d, per) {
            let t = tile(&b.exps, k4, packed, blocks.clone());
            #[cfg(target_arch = "x86_64")]
            if lanes == blocks.len() * kernel::NR {
                let onto = x86::WeightedOnto {
                    x: x.as_mut_ptr(),
                    d,
                    c0,
                    scale: &scale,
                    inv_sums: &inv_sums,
                    multipliers: &multipliers[c0..c0 + lanes],
                };
                if kernel::dot_tile_into(isa, &t, &onto) {
                    continue;
                }
            }
            kernel::dot_tile(isa, &t, &mut b.sums);
            for r in 0..rows {
                let (s, inv_sum) = (scale[r], inv_sums[r]);
                let dst = &mut x[r * d + c0..r * d + c0 + lanes];
                for ((v, &sum), &m) in dst.iter_mut().zip(&b.sums[r]).zip(&multipliers[c0..c0 + lanes]) {
                    let read = sum as f32 * m;
                    *v = v.mul_add(s, read * inv_sum);
                }
            }
        }
    }
}

/// The kernel's channel blocks over `len` outputs, `per` at a time (1, or 2 where the tiles
/// pair them): each run's blocks, its first output and how many outputs it covers.
fn block_runs(len: usize, per: usize) -> impl Iterator<Item = (std::ops::Range<usize>, usize, usize)> {
    let blocks = len.div_ceil(kernel::NR);
    (0..blocks).step_by(per).map(move |b| {
        let end = (b + per).min(blocks);
        let c0 = b * kernel::NR;
        (b..end, c0, ((end - b) * kernel::NR).min(len - c0))
    })
}

/// A unit query's code: `clamp(round_half_even(v · factor) + 128, 0, 255)` with factor = 127 /
/// ‖x‖ (QuantizeLinear at scale 1/127 and zero point 128 of v / ‖x‖, one multiply instead of a
/// division and a multiply: the two can differ only where a value falls within an ulp of a
/// rounding tie).
#[inline(always)]
fn query_code(v: f32, factor: f32) -> u8 {
    ((v * factor).round_ties_even() + QUERY_QUANT.zero_point as f32).clamp(0.0, 255.0) as u8
}

/// Each pixel's unit query codes ([`query_code`]; pixel stride `.1` in `codes`) and its 1 / ‖x‖
/// into `inv_norms`, on the float path in use.
fn query_codes(x: &[f32], d: usize, (codes, step): (&mut [u8], usize), inv_norms: &mut [f32]) {
    let rows = inv_norms.len();
    assert!(
        x.len() == rows * d && step >= d && codes.len() >= rows * step,
        "query code rows"
    );
    #[cfg(target_arch = "x86_64")]
    {
        use memseg_nn::simd::FloatIsa;
        if FloatIsa::avx512() {
            // SAFETY: the float path in use, which the CPU has, is AVX-512 (with AVX2
            // and FMA); the sizes were checked.
            return unsafe { x86::query_codes_avx512(x, d, (codes, step), inv_norms) };
        }
        if FloatIsa::avx2() {
            // SAFETY: as above.
            return unsafe { x86::query_codes_avx2(x, d, (codes, step), inv_norms) };
        }
    }
    for (r, (px, inv)) in x.chunks_exact(d).zip(inv_norms.iter_mut()).enumerate() {
        *inv = inv_norm(sum_of_squares(px));
        let factor = *inv * 127.0;
        for (c, &v) in codes[r * step..r * step + d].iter_mut().zip(px) {
            *c = query_code(v, factor);
        }
    }
}

/// `rows` rows of scores in place: exp(score - max) over each row's `k`, on the float path in use.
fn exps(scores: &mut [f32], (stride, k): (usize, usize), rows: usize) {
    assert!(
        scores.len() >= rows * stride && stride.is_multiple_of(LANES) && k <= stride,
        "exponential rows"
    );
    #[cfg(target_arch = "x86_64")]
    {
        use memseg_nn::simd::FloatIsa;
        if FloatIsa::avx512() {
            // SAFETY: the float path in use, which the CPU has, is AVX-512 (with AVX2
            // and FMA); the rows were checked.
            return unsafe { x86::exps_avx512(scores, (stride, k), rows) };
        }
        if FloatIsa::avx2() {
            // SAFETY: as above.
            return unsafe { x86::exps_avx2(scores, (stride, k), rows) };
        }
    }
    for row in scores.chunks_exact_mut(stride).take(rows) {
        shifted_exp(row, k, 1.0);
    }
}

/// The int8 kernel's tile of a 1x1 product: `rows` pixels of codes `step` bytes apart, the
/// channel blocks `blocks` of `weights`.
fn pointwise_tile<'a>(
    a: &'a [u8],
    (step, rows): (usize, usize),
    weights: &'a kernel::PackedWeights,
    blocks: std::ops::Range<usize>,
) -> kernel::Tile<'a> {
    const ONE_TAP: [kernel::Tap; 1] = [kernel::Tap { input: 0, weights: 0 }];
    kernel::Tile {
        a,
        row_step: step,
        rows,
        taps: &ONE_TAP,
        weights: &weights.data[blocks.start * weights.block_len..],
        groups: weights.groups,
        blocks: blocks.len(),
        block_len: weights.block_len,
    }
}

/// 1 / ‖x‖ (the norm at least 1e-12) of each of the P pixels of `d` values at `x`: each
/// pixel's [`sum_of_squares`], in the same order, the P pixels' partial sums interleaved so that
/// their chains of adds overlap (one pixel at a time, those chains were a quarter of the int8
/// read's time).
#[inline(always)]
fn inv_norms_tile<const P: usize>(x: &[f32], d: usize) -> [f32; P] {
    assert!(x.len() >= P * d, "norm tile");
    let mut acc = [[0.0f32; 16]; P];
    let whole = d / 16;
    for c in 0..whole {
        for (p, acc) in acc.iter_mut().enumerate() {
            let v: &[f32; 16] = x[p * d + c * 16..p * d + c * 16 + 16].try_into().expect("16 values");
            for l in 0..16 {
                acc[l] += v[l] * v[l];
            }
        }
    }
    let mut inv = [0.0f32; P];
    for (p, (inv, acc)) in inv.iter_mut().zip(&acc).enumerate() {
        let tail: f32 = x[p * d + whole * 16..(p + 1) * d].iter().map(|x| x * x).sum();
        *inv = inv_norm(acc.iter().sum::<f32>() + tail);
    }
    inv
}

/// 1 / ‖x‖ from Σ x², the norm taken as at least 1e-12 (so a zero query gives zeros, not NaN).
#[inline(always)]
fn inv_norm(sum_of_squares: f32) -> f32 {
    1.0 / sum_of_squares.sqrt().max(1e-12)
}

/// Σ v², in 16 interleaved partial sums: a single running sum is a chain of dependent adds
/// that cannot vectorise, and took most of the memory read's time. (64 partial sums timed
/// slower: 0.36-0.39 against 0.30-0.34 ms for the f32 read on one thread, alternated.)
#[inline(always)]
fn sum_of_squares(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let chunks = v.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().map(|x| x * x).sum();
    for c in chunks {
        for l in 0..16 {
            acc[l] += c[l] * c[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `row[..k] = gamma · softmax(row[..k] · scale)` and `row[k..] = 0`, on whole registers of
/// 16 lanes (`row.len()` is a multiple of 16): a libm `exp` per score cost as much as both
/// products together.
#[inline(always)]
fn softmax_scaled(row: &mut [f32], k: usize, scale: f32, gamma: f32) {
    let norm = gamma / shifted_exp(row, k, scale);
    for v in row.iter_mut() {
        *v *= norm;
    }
}

/// `row[..k] = exp(row[..k] · scale - max)` and `row[k..] = 0` (as [`softmax_scaled`], before
/// the normalisation); returns the sum.
#[inline(always)]
fn shifted_exp(row: &mut [f32], k: usize, scale: f32) -> f32 {
    let mut max = [f32::NEG_INFINITY; 16];
    for (b, block) in row.chunks_exact_mut(16).enumerate() {
        for l in 0..16 {
            // Padding lanes become -inf, so they never win the maximum and weigh 0 below.
            block[l] = if b * 16 + l < k {
                block[l] * scale
            } else {
                f32::NEG_INFINITY
            };
            max[l] = max[l].max(block[l]);
        }
    }
    let max = lanes_max(max);
    let mut sum = [0.0f32; 16];
    for block in row.chunks_exact_mut(16) {
        for l in 0..16 {
            block[l] = exp_nonpositive(block[l] - max);
            sum[l] += block[l];
        }
    }
    lanes_sum(sum)
}

/// The largest of 16 lanes, as a tree (the same order in every build).
#[inline(always)]
fn lanes_max(mut v: [f32; 16]) -> f32 {
    let mut width = 8;
    while width > 0 {
        for l in 0..width {
            v[l] = v[l].max(v[l + width]);
        }
        width /= 2;
    }
    v[0]
}

/// The sum of 16 lanes, as a tree (the same order in every build).
#[inline(always)]
fn lanes_sum(mut v: [f32; 16]) -> f32 {
    let mut width = 8;
    while width > 0 {
        for l in 0..width {
            v[l] += v[l + width];
        }
        width /= 2;
    }
    v[0]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (items, pixels, features): K below one register of scores, across two and (40) more
    /// than one pass of registers on either path; channels in whole passes, single registers
    /// and a scalar tail; one chunk of pixels and several, each ending in a part tile or not.
    const SHAPES: [(usize, usize, usize); 5] = [(5, 37, 23), (24, 40, 70), (19, 320, 37), (40, 50, 9), (24, 64, 64)];

    /// K items of d values and a row of `px` pixels, in patterns.
    fn case(k: usize, d: usize, px: usize) -> (Vec<f32>, crate::tensor::Feat) {
        let items = (0..k * d).map(|i| ((i * 7 % 13) as f32 - 6.0) / 9.0).collect();
        let f = crate::tensor::Feat {
            n: 1,
            h: 1,
            w: px,
            c: d,
            data: (0..px * d).map(|i| ((i * 11 % 17) as f32 - 8.0) / 5.0).collect(),
        };
        (items, f)
    }

    #[test]
    fn memory_read_matches_its_definition() {
        // G = F + γ·softmax(F̂·Mᵀ)·M per pixel, in float64, for both query conventions, on
        // every shape of SHAPES.
        for (k, d, px) in SHAPES {
            let (items, f) = case(k, d, px);
            for normalize_query in [false, true] {
                let read = MemoryRead::new(items.clone(), k, d, 0.3, normalize_query).forward(f.clone());
                let mut want = Vec::new();
                for x in f.data.chunks(d) {
                    let norm = x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt().max(1e-12);
                    let unit: Vec<f64> = x.iter().map(|&v| v as f64 / norm).collect();
                    let s: Vec<f64> = items
                        .chunks(d)
                        .map(|m| m.iter().zip(&unit).map(|(&a, b)| a as f64 * b).sum())
                        .collect();
                    let top = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|v| (v - top).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for c in 0..d {
                        let r: f64 = (0..k).map(|j| e[j] / z * items[j * d + c] as f64).sum();
                        let base = if normalize_query { unit[c] } else { x[c] as f64 };
                        want.push(base + 0.3 * r);
                    }
                }
                let c = memseg_nn::compare::agreement(&read.data, &want);
                assert!(c.relative < 1e-6, "k {k}, normalize_query {normalize_query}: {c:?}");
            }
        }
    }

    /// The int8 read: the f64 read on its quantised operands (the unit query's codes, the
    /// items per item and γ·items per channel, the exponentials' codes), and within
    /// quantisation error of the f32 read. The read's part (G minus the base) is compared,
    /// the base being the same f32 on both sides. Shapes as above, unit items as networks
    /// have.
    #[test]
    fn int8_read_is_the_read_on_quantised_operands() {
        crate::quant::tests::log_cpu();
        for (k, d, px) in SHAPES {
            let (mut items, f) = case(k, d, px);
            for m in items.chunks_mut(d) {
                let n = m.iter().map(|v| v * v).sum::<f32>().sqrt();
                m.iter_mut().for_each(|v| *v /= n);
            }
            for normalize_query in [false, true] {
                let case = format!("k {k}, d {d}, normalize_query {normalize_query}");
                let mut m = MemoryRead::new(items.clone(), k, d, 0.3, normalize_query);
                let exact = m.forward(f.clone());
                m.quantize();
                let got = m.forward(f.clone());
                let (sq, wq) = m.int8().unwrap();
                let (s_items, w_items) = (sq.weights_oihw(k, d, 1), wq.weights_oihw(d, k, 1));
                let (mut want, mut got_read, mut exact_read) = (Vec::new(), Vec::new(), Vec::new());
                for (p, x) in f.data.chunks(d).enumerate() {
                    let inv = inv_norm(sum_of_squares(x));
                    let codes: Vec<f64> = x.iter().map(|&v| query_code(v, inv * 127.0) as f64 - 128.0).collect();
                    let s: Vec<f64> = (0..k)
                        .map(|j| {
                            let dot: f64 = (0..d).map(|i| codes[i] * s_items[j * d + i] as f64).sum();
                            dot * sq.weight_scale[j] as f64 / 127.0
                        })
                        .collect();
                    let top = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let w: Vec<f64> = s
                        .iter()
                        .map(|v| WEIGHT_QUANT.quantize((v - top).exp() as f32) as f64)
                        .collect();
                    let z: f64 = w.iter().sum();
                    let base = if normalize_query { inv } else { 1.0 };
                    for c in 0..d {
                        let r: f64 = (0..k).map(|j| w[j] * w_items[c * k + j] as f64).sum();
                        want.push(r * wq.weight_scale[c] as f64 / z);
                        let b = x[c] * base;
                        got_read.push(got.data[p * d + c] - b);
                        exact_read.push((exact.data[p * d + c] - b) as f64);
                    }
                }
                let a = memseg_nn::compare::agreement(&got_read, &want);
                let e = memseg_nn::compare::agreement(&got_read, &exact_read);
                let exact_g: Vec<f64> = exact.data.iter().map(|&v| v as f64).collect();
                let g = memseg_nn::compare::agreement(&got.data, &exact_g);
                eprintln!("{case}: read part against its definition {a:?}, against the f32 read {e:?}; G {g:?}");
                assert!(a.relative < 1e-3, "{case}: {a:?}");
                // The quantisation's own error: a weighted sum of items that largely cancel
                // (these items are shifts of one pattern) is small, its error not.
                assert!(e.relative < 0.05, "{case}: int8 against f32 {e:?}");
                assert!(g.relative < 2e-3, "{case}: G, int8 against f32 {g:?}");
            }
        }
    }

    /// The weighted sums' epilogue on the kernel's registers (runs of whole channel vectors)
    /// gives the bits of the loop through the sums (the portable path's tiles, the same
    /// exponentials): channel counts of whole vectors (64, 320) and not (37, 40, 50), both
    /// query modes.
    #[test]
    fn int8_read_on_registers_is_the_read_through_sums() {
        for (k, d, px) in SHAPES {
            let (items, f) = case(k, d, px);
            for normalize_query in [false, true] {
                let mut m = MemoryRead::new(items.clone(), k, d, 0.3, normalize_query);
                m.quantize();
                let got = m.forward(f.clone());
                let mut want = f.data.clone();
                read_rows_int8(&m, m.int8.as_ref().unwrap(), Isa::Portable, &mut want);
                let differing = crate::quant::tests::bits_differing(&got.data, &want);
                assert_eq!(
                    differing,
                    0,
                    "k {k}, d {d}, normalize_query {normalize_query}, {:?}: values whose bits differ",
                    Isa::in_use()
                );
            }
        }
    }
}
