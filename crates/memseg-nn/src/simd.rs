//! Run-time instruction-set dispatch for memseg's own loops (the GEMMs dispatch themselves): the
//! training kernels here and the inference runtime (`memseg-runtime`) use it.
//!
//! Rust's default x86-64 target allows only SSE2, so a plain loop is compiled 4 floats wide.
//! [`multiversion!`] compiles one body three times (AVX-512, AVX2+FMA, the default) and picks
//! the path [`FloatIsa::in_use`] names at each call: the widest the CPU has, unless
//! [`FloatIsa::choose`] capped it first (the CLI's `MEMSEG_F32_ISA`, which lets an AVX-512
//! machine run what an AVX2-only robot computer runs). Other architectures get the default build
//! only. The bodies do the same operations in the same order in every version, so the results
//! do not depend on the path taken.

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

/// A float vector path, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum FloatIsa {
    /// What the target allows without detection (SSE2 on x86-64).
    Baseline,
    /// AVX2 with FMA: 8 floats per register.
    Avx2,
    /// AVX-512F (with AVX2 and FMA): 16 floats per register.
    Avx512,
}

/// The float path of this process, fixed at its first use.
static FLOAT_IN_USE: OnceLock<FloatIsa> = OnceLock::new();

impl FloatIsa {
    pub const ALL: [FloatIsa; 3] = [FloatIsa::Baseline, FloatIsa::Avx2, FloatIsa::Avx512];

    /// The name `MEMSEG_F32_ISA` takes and the benchmark prints.
    pub fn name(self) -> &'static str {
        match self {
            FloatIsa::Baseline => "baseline",
            FloatIsa::Avx2 => "avx2",
            FloatIsa::Avx512 => "avx512",
        }
    }

    /// Whether this CPU (and its operating system) runs the path.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                FloatIsa::Baseline => true,
                FloatIsa::Avx2 => has!("avx2") && has!("fma"),
                FloatIsa::Avx512 => has!("avx512f") && has!("avx2") && has!("fma"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == FloatIsa::Baseline
        }
    }

    /// The widest path this CPU runs.
    pub fn widest() -> FloatIsa {
        Self::ALL
            .into_iter()
            .rev()
            .find(|isa| isa.supported())
            .unwrap_or(FloatIsa::Baseline)
    }

    /// Makes every float loop of this process run `self` at most. Fails if the CPU lacks it, or
    /// if the loops already run another path (the choice is made once, before the first
    /// dispatched loop, and kept).
    pub fn choose(self) -> Result<(), String> {
        if !self.supported() {
            let have: Vec<&str> = Self::ALL
                .into_iter()
                .filter(|i| i.supported())
                .map(FloatIsa::name)
                .collect();
            return Err(format!(
                "this CPU has no {self} float path (it has {})",
                have.join(", ")
            ));
        }
        match *FLOAT_IN_USE.get_or_init(|| self) {
            chosen if chosen == self => Ok(()),
            chosen => Err(format!(
                "the float loops already run {chosen}; {self} must be chosen before"
            )),
        }
    }

    /// The path the float loops run: the one [`FloatIsa::choose`] picked, else the widest.
    #[inline]
    pub fn in_use() -> FloatIsa {
        *FLOAT_IN_USE.get_or_init(Self::widest)
    }

    /// Whether the loops run AVX-512 (and so AVX2 and FMA).
    #[inline]
    pub fn avx512() -> bool {
        Self::in_use() == FloatIsa::Avx512
    }

    /// Whether the loops run AVX2 and FMA at least.
    #[inline]
    pub fn avx2() -> bool {
        Self::in_use() >= FloatIsa::Avx2
    }
}

/// Chooses the path `var` names (see [`FloatIsa::choose`]): unset or `auto` keeps the default
/// (the widest), any other value must name a path the CPU has. The CLI's and the examples'
/// reading of `MEMSEG_F32_ISA` and `MEMSEG_INT8_ISA`.
pub fn choose_from_env<T: FromStr<Err = String>>(var: &str, choose: fn(T) -> Result<(), String>) -> Result<(), String> {
    match std::env::var(var) {
        Err(_) => Ok(()),
        Ok(v) if v == "auto" => Ok(()),
        Ok(v) => {
            let isa: T = v.parse().map_err(|e| format!("{var}: {e}"))?;
            choose(isa).map_err(|e| format!("{var}={v}: {e}"))
        }
    }
}

impl fmt::Display for FloatIsa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FloatIsa {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|isa| isa.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.into_iter().map(FloatIsa::name).collect();
            format!("unknown float path {s:?} (expected one of {})", names.join(", "))
        })
    }
}

/// Defines `fn $name(args) [-> type]` whose body is compiled for AVX-512, AVX2+FMA and the baseline, and
/// dispatched on [`FloatIsa::in_use`].
#[macro_export]
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                match $crate::simd::FloatIsa::in_use() {
                    // SAFETY: the path in use is one the CPU has (FloatIsa::choose checks).
                    $crate::simd::FloatIsa::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::simd::FloatIsa::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::simd::FloatIsa::Baseline => {}
                }
            }
            body($($arg),*)
        }
    };
}

/// The constants of [`exp_nonpositive`], which the runtime's vector form shares.
pub mod exp_consts {
    /// ln 2 split in two, so that `x - n·ln 2` keeps its low bits: `x - n·HI - n·LO`.
    pub const LN2_HI: f32 = 0.693_145_75;
    pub const LN2_LO: f32 = 1.428_606_8e-6;
    /// Adding and subtracting 1.5·2²³ rounds to the nearest integer without a rounding
    /// instruction.
    pub const ROUND: f32 = 12_582_912.0;
    /// Below this eˣ is under f32's smallest normal: the result is 0.
    pub const MIN: f32 = -87.3;
    /// eʳ's Taylor coefficients from degree 6 down, for Horner's scheme.
    pub const TAYLOR: [f32; 7] = [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];
}

/// eˣ for x ≤ 0 (-inf gives 0), branch-free so that 16 lanes run as one register: x = n·ln 2 +
/// r with |r| ≤ ln2/2, eʳ by its degree-6 Taylor polynomial (relative error under 2e-7 there),
/// 2ⁿ built in the exponent bits; below -87.3 (where eˣ is under f32's smallest normal) the
/// result is 0.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    use exp_consts::*;
    let underflow = x < MIN;
    let x = x.max(MIN);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = TAYLOR[0];
    for c in &TAYLOR[1..] {
        p = p * r + c;
    }
    // `shifted`'s low mantissa bits hold n in two's complement (|n| < 2²²): 2ⁿ's exponent field
    // comes from integer arithmetic, without a (saturating, slow) float-to-int conversion.
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let two_n = f32::from_bits(n_bits.wrapping_add(127) << 23);
    if underflow { 0.0 } else { p * two_n }
}

#[cfg(test)]
mod tests {
    // Every unit test of memseg-nn (the fused cross entropy, the depthwise layout, the exp)
    // again on the AVX2 and the SSE2 path of the multiversioned loops (under qemu-x86_64).
    memseg_test_support::every_simd_path!();

    #[test]
    fn exp_nonpositive_is_exp_to_float_precision() {
        // Every 1/1000 from -87 to 0, and the ends: relative error within 4 ulp-ish (5e-7) of
        // e^x, exactly 1 at 0, and 0 below the normal range and at -inf.
        let mut worst = 0.0f64;
        for i in 0..=87_000 {
            let x = -(i as f32) / 1000.0;
            let want = (x as f64).exp();
            let got = super::exp_nonpositive(x) as f64;
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 5e-7, "worst relative error {worst:e}");
        assert_eq!(super::exp_nonpositive(0.0), 1.0);
        assert_eq!(super::exp_nonpositive(-87.5), 0.0);
        assert_eq!(super::exp_nonpositive(f32::NEG_INFINITY), 0.0);
    }
}
