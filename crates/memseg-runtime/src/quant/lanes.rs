//! The 512-bit vector of sixteen 32-bit lanes that the AVX-512 int8 kernels are written over:
//! `__m512i` with its intrinsics, or [`Emulated`], plain arrays with the same lane semantics.
//! The tests run the AVX-512 kernels' loops on [`Emulated`] on any CPU, so that only the
//! one-instruction mappings below depend on an AVX-512 machine to be checked.

/// Sixteen 32-bit lanes.
pub(crate) trait Lanes16: Copy {
    /// # Safety
    /// The CPU has AVX-512F (for `__m512i`).
    unsafe fn zero() -> Self;
    /// The 64 bytes at `p`, unaligned.
    ///
    /// # Safety
    /// As [`Lanes16::zero`], and `p` is readable for 64 bytes.
    unsafe fn load(p: *const u8) -> Self;
    /// The 4 bytes at `p` in every lane.
    ///
    /// # Safety
    /// As [`Lanes16::zero`], and `p` is readable for 4 bytes.
    unsafe fn splat(p: *const u8) -> Self;
    /// Lane by lane, wrapping.
    ///
    /// # Safety
    /// As [`Lanes16::zero`].
    unsafe fn add(self, other: Self) -> Self;
    /// The lanes as 16 i32 at `p`, unaligned.
    ///
    /// # Safety
    /// As [`Lanes16::zero`], and `p` is writable for 16 i32.
    unsafe fn store(self, p: *mut i32);
}

#[cfg(target_arch = "x86_64")]
impl Lanes16 for std::arch::x86_64::__m512i {
    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm512_setzero_si512() }
    }
    #[inline(always)]
    unsafe fn load(p: *const u8) -> Self {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm512_loadu_si512(p.cast()) }
    }
    #[inline(always)]
    unsafe fn splat(p: *const u8) -> Self {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm512_set1_epi32((p as *const i32).read_unaligned()) }
    }
    #[inline(always)]
    unsafe fn add(self, other: Self) -> Self {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm512_add_epi32(self, other) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut i32) {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm512_storeu_si512(p.cast(), self) }
    }
}

/// Sixteen lanes in memory, each the little-endian bytes a 512-bit register would hold.
#[cfg(test)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Emulated(pub(crate) [u32; 16]);

#[cfg(test)]
impl Emulated {
    /// `vpdpbusd`: per lane, the accumulator plus four u8 (of `a`) x s8 (of `b`) products.
    pub(crate) fn dpbusd(self, a: Self, b: Self) -> Self {
        Self(std::array::from_fn(|i| {
            let (x, y) = (a.0[i].to_le_bytes(), b.0[i].to_le_bytes());
            let dot: i32 = (0..4).map(|j| x[j] as i32 * y[j] as i8 as i32).sum();
            self.0[i].wrapping_add(dot as u32)
        }))
    }

    /// `vpdpwssd`: per lane, the accumulator plus two s16 x s16 products, wrapping.
    pub(crate) fn dpwssd(self, a: Self, b: Self) -> Self {
        let halves = |v: u32| [v as u16 as i16 as i32, (v >> 16) as u16 as i16 as i32];
        Self(std::array::from_fn(|i| {
            let (x, y) = (halves(a.0[i]), halves(b.0[i]));
            let dot = (x[0] * y[0]).wrapping_add(x[1] * y[1]);
            self.0[i].wrapping_add(dot as u32)
        }))
    }
}

#[cfg(test)]
impl Lanes16 for Emulated {
    unsafe fn zero() -> Self {
        Self([0; 16])
    }
    unsafe fn load(p: *const u8) -> Self {
        // SAFETY: the caller's contract: 64 readable bytes.
        let bytes: [u8; 64] = unsafe { (p as *const [u8; 64]).read_unaligned() };
        Self(std::array::from_fn(|i| {
            u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"))
        }))
    }
    unsafe fn splat(p: *const u8) -> Self {
        // SAFETY: the caller's contract: 4 readable bytes.
        Self([unsafe { (p as *const u32).read_unaligned() }; 16])
    }
    unsafe fn add(self, other: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i].wrapping_add(other.0[i])))
    }
    unsafe fn store(self, p: *mut i32) {
        for (i, v) in self.0.iter().enumerate() {
            // SAFETY: the caller's contract: 16 writable i32.
            unsafe { p.add(i).write_unaligned(*v as i32) };
        }
    }
}
