//! Run-time instruction-set dispatch for the runtime's own loops: memseg-nn's
//! [`multiversion!`](memseg_nn::multiversion), which compiles one body for AVX-512, AVX2+FMA and
//! the baseline and picks the widest the CPU has at each call.

pub(crate) use memseg_nn::multiversion;

/// The float vectors the explicit kernels run on: 8 (AVX2) or 16 (AVX-512) lanes. Every
/// method is `inline(always)`, so a generic kernel body is compiled with the instruction set
/// of the `target_feature` function that calls it.
#[cfg(target_arch = "x86_64")]
pub(crate) trait Vector: Copy {
    const LANES: usize;
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn zero() -> Self;
    /// Every lane `v`.
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn splat(v: f32) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds LANES floats.
    unsafe fn load(p: *const f32) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds LANES writable floats.
    unsafe fn store(self, p: *mut f32);
    /// `a · b + c`.
    ///
    /// # Safety
    /// The CPU has the vector's instructions and FMA.
    unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn add(a: Self, b: Self) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn sub(a: Self, b: Self) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn mul(a: Self, b: Self) -> Self;
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn max(a: Self, b: Self) -> Self;
    /// The sum of the lanes.
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn reduce_add(self) -> f32;
    /// The largest lane.
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn reduce_max(self) -> f32;
    /// 2ⁿ from `n + 1.5·2²³` (n an integer in f32, |n| < 2²²), built in the exponent bits.
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn pow2_of_rounded(shifted: Self) -> Self;
    /// `self` where `x ≥ limit`, 0 where `x < limit` (or `x` is -inf).
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn zero_where_below(self, x: Self, limit: f32) -> Self;
    /// `act(self)` into LANES floats at `p`.
    ///
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds LANES writable floats.
    unsafe fn store_act(self, p: *mut f32, act: crate::conv::Act);
    /// `act(self)`.
    ///
    /// # Safety
    /// The CPU has the vector's instructions.
    unsafe fn activate(self, act: crate::conv::Act) -> Self;
    /// LANES u8 codes at `p`, as floats.
    ///
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds LANES readable bytes.
    unsafe fn load_codes(p: *const u8) -> Self;
    /// The lanes' u8 codes `clamp(round_half_even(v · inv_scale) + zero_point, 0, 255)` (NaN
    /// gives 0) into LANES bytes at `p`: [`crate::quant::ActQuant::quantize`]'s steps.
    ///
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds LANES writable bytes.
    unsafe fn store_codes(self, p: *mut u8, inv_scale: Self, zero_point: Self);
    /// [`Vector::store_codes`] of lanes already divided by the scale:
    /// `clamp(round_half_even(v) + zero_point, 0, 255)`.
    ///
    /// # Safety
    /// As for [`Vector::store_codes`].
    unsafe fn store_rounded_codes(self, p: *mut u8, zero_point: Self);
    /// [`Vector::store_rounded_codes`] of four vectors into the 4·LANES bytes at `p`, in
    /// order: the same bytes, packed together where that takes fewer instructions.
    ///
    /// # Safety
    /// The CPU has the vector's instructions; `p` holds 4·LANES writable bytes.
    unsafe fn store_rounded_codes_4(v: [Self; 4], p: *mut u8, zero_point: Self);
}

/// One impl per vector type: the intrinsics named for each method.
#[cfg(target_arch = "x86_64")]
macro_rules! impl_vector {
    (
        $ty:ty, $lanes:expr, $zero:ident, $splat:ident, $load:ident, $store:ident, $fmadd:ident, $act:ident,
        [$add:ident, $sub:ident, $mul:ident, $max:ident],
        { $($own:item)* }
    ) => {
        impl Vector for $ty {
            const LANES: usize = $lanes;
            #[inline(always)]
            unsafe fn zero() -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$zero() }
            }
            #[inline(always)]
            unsafe fn splat(v: f32) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$splat(v) }
            }
            #[inline(always)]
            unsafe fn load(p: *const f32) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$load(p) }
            }
            #[inline(always)]
            unsafe fn store(self, p: *mut f32) {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$store(p, self) }
            }
            #[inline(always)]
            unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$fmadd(a, b, c) }
            }
            #[inline(always)]
            unsafe fn add(a: Self, b: Self) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$add(a, b) }
            }
            #[inline(always)]
            unsafe fn sub(a: Self, b: Self) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$sub(a, b) }
            }
            #[inline(always)]
            unsafe fn mul(a: Self, b: Self) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$mul(a, b) }
            }
            #[inline(always)]
            unsafe fn max(a: Self, b: Self) -> Self {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$max(a, b) }
            }
            $($own)*
            #[inline(always)]
            unsafe fn store_act(self, p: *mut f32, act: crate::conv::Act) {
                // SAFETY: the caller's contract.
                unsafe { std::arch::x86_64::$store(p, act.$act(self)) }
            }
            #[inline(always)]
            unsafe fn activate(self, act: crate::conv::Act) -> Self {
                // SAFETY: the caller's contract.
                unsafe { act.$act(self) }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

#[cfg(target_arch = "x86_64")]
impl_vector!(
    __m256,
    8,
    _mm256_setzero_ps,
    _mm256_set1_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_fmadd_ps,
    apply_avx2,
    [_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps, _mm256_max_ps],
    {
        #[inline(always)]
        unsafe fn reduce_add(self) -> f32 {
            // SAFETY: the caller's contract.
            unsafe {
                let q = _mm_add_ps(_mm256_castps256_ps128(self), _mm256_extractf128_ps::<1>(self));
                let q = _mm_add_ps(q, _mm_movehl_ps(q, q));
                _mm_cvtss_f32(_mm_add_ss(q, _mm_movehdup_ps(q)))
            }
        }
        #[inline(always)]
        unsafe fn reduce_max(self) -> f32 {
            // SAFETY: the caller's contract.
            unsafe {
                let q = _mm_max_ps(_mm256_castps256_ps128(self), _mm256_extractf128_ps::<1>(self));
                let q = _mm_max_ps(q, _mm_movehl_ps(q, q));
                _mm_cvtss_f32(_mm_max_ss(q, _mm_movehdup_ps(q)))
            }
        }
        #[inline(always)]
        unsafe fn pow2_of_rounded(shifted: Self) -> Self {
            // SAFETY: the caller's contract.
            unsafe {
                let n = _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_set1_epi32(ROUND.to_bits() as i32));
                _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n, _mm256_set1_epi32(127))))
            }
        }
        #[inline(always)]
        unsafe fn zero_where_below(self, x: Self, limit: f32) -> Self {
            // SAFETY: the caller's contract.
            unsafe { _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(limit)), self) }
        }
        #[inline(always)]
        unsafe fn load_codes(p: *const u8) -> Self {
            // SAFETY: the caller's contract (8 bytes).
            unsafe { _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(p as *const __m128i))) }
        }
        #[inline(always)]
        unsafe fn store_codes(self, p: *mut u8, inv_scale: Self, zero_point: Self) {
            // SAFETY: the caller's contract (8 bytes).
            unsafe { _mm256_mul_ps(self, inv_scale).store_rounded_codes(p, zero_point) }
        }
        #[inline(always)]
        unsafe fn store_rounded_codes(self, p: *mut u8, zero_point: Self) {
            // SAFETY: the caller's contract (8 bytes).
            unsafe {
                let v = self;
                let v = _mm256_add_ps(
                    _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v),
                    zero_point,
                );
                // max(v, 0) gives 0 for NaN (the second operand), as `NaN as u8` does.
                let v = _mm256_min_ps(_mm256_max_ps(v, _mm256_setzero_ps()), _mm256_set1_ps(255.0));
                let i = _mm256_cvtps_epi32(v);
                // 8 x i32 in 0..=255 → 8 bytes: pack to i16 within lanes, then to u8, then
                // gather the two lanes' four bytes.
                let w = _mm256_packus_epi32(i, i);
                let b = _mm256_packus_epi16(w, w);
                let b = _mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 0, 4, 0, 4, 0, 4));
                (p as *mut i64).write_unaligned(_mm256_extract_epi64::<0>(b));
            }
        }
        #[inline(always)]
        unsafe fn store_rounded_codes_4(v: [Self; 4], p: *mut u8, zero_point: Self) {
            // SAFETY: the caller's contract (32 bytes).
            unsafe {
                // min(255, x) keeps a NaN (its second operand) and takes a value past 255 to
                // 255; the conversion gives i32::MIN for a NaN or a value below i32's range,
                // which the unsigned packs saturate to 0, as they do every negative value, and
                // they keep 0..=255 exactly: the bytes of `store_rounded_codes`, without its
                // max and its per-vector packs.
                let top = _mm256_set1_ps(255.0);
                // No closure: it would not inherit the caller's target features.
                let mut i = [_mm256_setzero_si256(); 4];
                for (i, x) in i.iter_mut().zip(v) {
                    let x = _mm256_add_ps(
                        _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x),
                        zero_point,
                    );
                    *i = _mm256_cvtps_epi32(_mm256_min_ps(top, x));
                }
                // Per 128-bit lane, the packs leave four codes of each vector in turn: the
                // permute puts each vector's two quarters together.
                let b = _mm256_packus_epi16(_mm256_packus_epi32(i[0], i[1]), _mm256_packus_epi32(i[2], i[3]));
                let b = _mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
                _mm256_storeu_si256(p as *mut __m256i, b);
            }
        }
    }
);
#[cfg(target_arch = "x86_64")]
impl_vector!(
    __m512,
    16,
    _mm512_setzero_ps,
    _mm512_set1_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_fmadd_ps,
    apply_avx512,
    [_mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps, _mm512_max_ps],
    {
        #[inline(always)]
        unsafe fn reduce_add(self) -> f32 {
            // SAFETY: the caller's contract.
            unsafe { _mm512_reduce_add_ps(self) }
        }
        #[inline(always)]
        unsafe fn reduce_max(self) -> f32 {
            // SAFETY: the caller's contract.
            unsafe { _mm512_reduce_max_ps(self) }
        }
        #[inline(always)]
        unsafe fn pow2_of_rounded(shifted: Self) -> Self {
            // SAFETY: the caller's contract.
            unsafe {
                let n = _mm512_sub_epi32(_mm512_castps_si512(shifted), _mm512_set1_epi32(ROUND.to_bits() as i32));
                _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n, _mm512_set1_epi32(127))))
            }
        }
        #[inline(always)]
        unsafe fn zero_where_below(self, x: Self, limit: f32) -> Self {
            // SAFETY: the caller's contract.
            unsafe { _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(limit)), self) }
        }
        #[inline(always)]
        unsafe fn load_codes(p: *const u8) -> Self {
            // SAFETY: the caller's contract (16 bytes).
            unsafe { _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(_mm_loadu_si128(p as *const __m128i))) }
        }
        #[inline(always)]
        unsafe fn store_codes(self, p: *mut u8, inv_scale: Self, zero_point: Self) {
            // SAFETY: the caller's contract (16 bytes).
            unsafe { _mm512_mul_ps(self, inv_scale).store_rounded_codes(p, zero_point) }
        }
        #[inline(always)]
        unsafe fn store_rounded_codes(self, p: *mut u8, zero_point: Self) {
            // SAFETY: the caller's contract (16 bytes).
            unsafe {
                let v = self;
                let v = _mm512_add_ps(
                    _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v),
                    zero_point,
                );
                // max(v, 0) gives 0 for NaN (the second operand), as `NaN as u8` does.
                let v = _mm512_min_ps(_mm512_max_ps(v, _mm512_setzero_ps()), _mm512_set1_ps(255.0));
                _mm_storeu_si128(p as *mut __m128i, _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(v)));
            }
        }
        #[inline(always)]
        unsafe fn store_rounded_codes_4(v: [Self; 4], p: *mut u8, zero_point: Self) {
            // SAFETY: the caller's contract (64 bytes); each store is one vector's own
            // (`vpmovdb` already packs a vector in one instruction).
            unsafe {
                for (k, x) in v.into_iter().enumerate() {
                    x.store_rounded_codes(p.add(16 * k), zero_point);
                }
            }
        }
    }
);

#[cfg(target_arch = "x86_64")]
use memseg_nn::simd::exp_consts::{LN2_HI, LN2_LO, MIN, ROUND, TAYLOR};

/// eˣ for x ≤ 0 (-inf gives 0) on every lane: [`memseg_nn::simd::exp_nonpositive`]'s steps and
/// constants on registers, so that its polynomial's relative error (under 2e-7) holds here too.
///
/// # Safety
/// The CPU has `V`'s instructions and FMA.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn exp_nonpositive<V: Vector>(x: V) -> V {
    // SAFETY: the caller's contract.
    unsafe {
        let clamped = V::max(x, V::splat(MIN));
        let shifted = V::add(V::mul(clamped, V::splat(std::f32::consts::LOG2_E)), V::splat(ROUND));
        let n = V::sub(shifted, V::splat(ROUND));
        let r = V::sub(
            V::sub(clamped, V::mul(n, V::splat(LN2_HI))),
            V::mul(n, V::splat(LN2_LO)),
        );
        let mut p = V::splat(TAYLOR[0]);
        for &c in &TAYLOR[1..] {
            p = V::fmadd(p, r, V::splat(c));
        }
        V::mul(p, V::pow2_of_rounded(shifted)).zero_where_below(x, MIN)
    }
}
