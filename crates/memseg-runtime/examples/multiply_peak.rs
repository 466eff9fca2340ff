//! The multiply throughput one core of this CPU reaches, f32 against int8, with the instruction
//! sequences the runtime's kernels use: `cargo run --release -p memseg-runtime --example
//! multiply_peak [ROUNDS]`.
//!
//! - f32: 12 independent 8-wide FMA chains (the GEMM micro-kernels' register tile).
//! - int8 (AVX2): per 32 products `vpmaddubsw` (u8 x s8 into s16 pairs), `vpmaddwd` against ones
//!   (into s32) and `vpaddd`, 4 pixels x 16 channels with each pixel's four inputs broadcast
//!   from memory, as the int8 convolution's tile does.
//! - i16 (AVX2): per 16 products `vpmaddwd` (i16 pairs into s32) and `vpaddd`, 6 pixels x 16
//!   channels with each pixel's pair broadcast from memory, as the int8 Winograd GEMM's tile
//!   does.
//!
//! Their ratios bound what the int8 engine can gain over f32 on this CPU: the int8 against f32
//! where both run direct, the i16 against f32 where both run Winograd F(2x2).

#[cfg(target_arch = "x86_64")]
mod probe {
    use std::arch::x86_64::*;

    /// `steps` x 12 x 8 multiply-adds.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn f32_fma(steps: usize) -> f32 {
        let mut acc = [_mm256_setzero_ps(); 12];
        let (a, b) = (_mm256_set1_ps(1.000_000_1), _mm256_set1_ps(0.999_999_9));
        for _ in 0..steps {
            for s in &mut acc {
                *s = _mm256_fmadd_ps(a, b, *s);
            }
        }
        let sum = acc.iter().fold(_mm256_setzero_ps(), |t, &s| _mm256_add_ps(t, s));
        _mm256_cvtss_f32(sum)
    }

    /// `steps` x 4 pixels x 2 x 32 u8 x s8 products.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn int8_madd(steps: usize) -> i32 {
        let inputs: Vec<i32> = (0..1024).map(|i| i * 7 + 0x0102_0304).collect();
        let (w0, w1, ones) = (_mm256_set1_epi8(3), _mm256_set1_epi8(-2), _mm256_set1_epi16(1));
        let mut acc = [[_mm256_setzero_si256(); 2]; 4];
        for step in 0..steps {
            let base = &inputs[(step * 4) & 1023..][..4];
            for (pixel, acc) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_epi32(base[pixel]);
                acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(_mm256_maddubs_epi16(a, w0), ones));
                acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(_mm256_maddubs_epi16(a, w1), ones));
            }
        }
        let sum = acc
            .iter()
            .flatten()
            .fold(_mm256_setzero_si256(), |t, &s| _mm256_add_epi32(t, s));
        _mm256_cvtsi256_si32(sum)
    }

    /// `steps` x 6 pixels x 2 x 16 i16 x i16 products.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn i16_madd(steps: usize) -> i32 {
        let inputs: Vec<i32> = (0..1024).map(|i| i * 7 + 0x0102_0304).collect();
        let (w0, w1) = (_mm256_set1_epi16(3), _mm256_set1_epi16(-2));
        let mut acc = [[_mm256_setzero_si256(); 2]; 6];
        for step in 0..steps {
            let base = &inputs[(step * 8) & 1023..][..6];
            for (pixel, acc) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_epi32(base[pixel]);
                acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(a, w0));
                acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(a, w1));
            }
        }
        let sum = acc
            .iter()
            .flatten()
            .fold(_mm256_setzero_si256(), |t, &s| _mm256_add_epi32(t, s));
        _mm256_cvtsi256_si32(sum)
    }
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::time::Instant;
    if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
        println!("this CPU has no AVX2 and FMA: the runtime's vector kernels do not run here");
        return;
    }
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(7, |s| s.parse().expect("ROUNDS: a number"));
    let steps = 20_000_000;
    // Per round: the f32, int8 and i16 rates, and the two ratios to f32.
    let mut rows: Vec<[f64; 5]> = Vec::new();
    for round in 0..rounds {
        let rate = |kind: usize| {
            let t = Instant::now();
            // SAFETY: AVX2 and FMA were checked above.
            let (sink, macs) = unsafe {
                match kind {
                    0 => (probe::f32_fma(steps) as f64, steps * 12 * 8),
                    1 => (probe::int8_madd(steps) as f64, steps * 4 * 2 * 32),
                    _ => (probe::i16_madd(steps) as f64, steps * 6 * 2 * 16),
                }
            };
            std::hint::black_box(sink);
            macs as f64 / t.elapsed().as_secs_f64() / 1e9
        };
        // Rotate the order, so that a change of clock speed hits every side alike.
        let mut r = [0.0; 3];
        for i in 0..3 {
            let kind = (round + i) % 3;
            r[kind] = rate(kind);
        }
        let [f, q, w] = r;
        println!(
            "round {round}: f32 {f:.1} GMAC/s, int8 {q:.1} GMAC/s ({:.2}x), i16 {w:.1} GMAC/s ({:.2}x)",
            q / f,
            w / f
        );
        rows.push([f, q, w, q / f, w / f]);
    }
    let median = |col: usize| {
        let mut v: Vec<f64> = rows.iter().map(|r| r[col]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "one core, median of {rounds} rounds: f32 {:.1} GMAC/s, int8 {:.1} GMAC/s ({:.2}x f32), i16 {:.1} GMAC/s ({:.2}x f32)",
        median(0),
        median(1),
        median(3),
        median(2),
        median(4)
    );
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("the probe is written for x86-64 (AVX2); the runtime's other paths are scalar");
}
