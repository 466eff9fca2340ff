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
//! - Where the CPU has them: f32 FMA on 512 bits, and the int8 and i16 sequences of the
//!   AVX-512BW and AVX-512 VNNI paths (`vpdpbusd`, `vpdpwssd`), the VNNI int8 one also with 12
//!   chains instead of the tile's 8, which shows whether latency bounds the tile.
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
    pub unsafe fn f32_fma(steps: usize) -> f64 {
        let mut acc = [_mm256_setzero_ps(); 12];
        let (a, b) = (_mm256_set1_ps(1.000_000_1), _mm256_set1_ps(0.999_999_9));
        for _ in 0..steps {
            for s in &mut acc {
                *s = _mm256_fmadd_ps(a, b, *s);
            }
        }
        let sum = acc.iter().fold(_mm256_setzero_ps(), |t, &s| _mm256_add_ps(t, s));
        _mm256_cvtss_f32(sum) as f64
    }

    /// `steps` x 4 pixels x 2 x 32 u8 x s8 products.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn int8_madd(steps: usize) -> f64 {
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
        _mm256_cvtsi256_si32(sum) as f64
    }

    /// `steps` x 6 pixels x 2 x 16 i16 x i16 products.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn i16_madd(steps: usize) -> f64 {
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
        _mm256_cvtsi256_si32(sum) as f64
    }

    /// `steps` x 12 x 16 multiply-adds.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn f32_fma_512(steps: usize) -> f64 {
        let mut acc = [_mm512_setzero_ps(); 12];
        let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
        for _ in 0..steps {
            for s in &mut acc {
                *s = _mm512_fmadd_ps(a, b, *s);
            }
        }
        _mm512_reduce_add_ps(acc.iter().fold(_mm512_setzero_ps(), |t, &s| _mm512_add_ps(t, s))) as f64
    }

    /// `$name(steps)`: `steps` x `$p` pixels x 2 x 64 u8 x s8 products on 512 bits with
    /// `madd(acc, a, w)`, each pixel's four inputs broadcast from memory and its even and odd
    /// groups in two accumulators, as the int8 tiles do (4 pixels there). A macro, not a generic
    /// function taking the multiply-add: that form kept the accumulators on the stack.
    macro_rules! int8_512 {
        ($(#[$doc:meta])* $name:ident, $features:literal, $p:literal, |$acc:ident, $a:ident, $w:ident| $madd:expr) => {
            $(#[$doc])*
            #[target_feature(enable = $features)]
            pub unsafe fn $name(steps: usize) -> f64 {
                let inputs: Vec<i32> = (0..1024).map(|i| i * 7 + 0x0102_0304).collect();
                let (w0, w1) = (_mm512_set1_epi8(3), _mm512_set1_epi8(-2));
                let mut acc = [[_mm512_setzero_si512(); 2]; $p];
                for step in 0..steps {
                    let base = &inputs[(step * 8) & 1023..][..$p];
                    for (pixel, pair) in acc.iter_mut().enumerate() {
                        let $a = _mm512_set1_epi32(base[pixel]);
                        for (s, $w) in pair.iter_mut().zip([w0, w1]) {
                            let $acc = *s;
                            *s = $madd;
                        }
                    }
                }
                let sum = acc
                    .iter()
                    .flatten()
                    .fold(_mm512_setzero_si512(), |t, &s| _mm512_add_epi32(t, s));
                _mm512_reduce_add_epi32(sum) as f64
            }
        };
    }

    int8_512!(
        /// # Safety
        /// The CPU has AVX-512BW.
        int8_avx512_bw,
        "avx512f,avx512bw",
        4,
        |acc, a, w| _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_maddubs_epi16(a, w), _mm512_set1_epi16(1)))
    );
    int8_512!(
        /// # Safety
        /// The CPU has AVX-512 VNNI.
        int8_avx512_vnni,
        "avx512f,avx512bw,avx512vnni",
        4,
        |acc, a, w| _mm512_dpbusd_epi32(acc, a, w)
    );
    int8_512!(
        /// The VNNI sequence with 6 pixels (12 chains): above the tile's 4 where one
        /// instruction's latency, not its throughput, bounds 8 chains.
        ///
        /// # Safety
        /// The CPU has AVX-512 VNNI.
        int8_avx512_vnni_6,
        "avx512f,avx512bw,avx512vnni",
        6,
        |acc, a, w| _mm512_dpbusd_epi32(acc, a, w)
    );

    /// `steps` x 12 pixels x 32 i16 x i16 products with `vpdpwssd` on 512 bits, as the int8
    /// Winograd GEMM's 512-bit VNNI tile does.
    ///
    /// # Safety
    /// The CPU has AVX-512 VNNI.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn i16_avx512_vnni(steps: usize) -> f64 {
        let inputs: Vec<i32> = (0..1024).map(|i| i * 7 + 0x0102_0304).collect();
        let w = _mm512_set1_epi16(3);
        let mut acc = [_mm512_setzero_si512(); 12];
        for step in 0..steps {
            let base = &inputs[(step * 16) & 1023..][..12];
            for (pixel, acc) in acc.iter_mut().enumerate() {
                *acc = _mm512_dpwssd_epi32(*acc, _mm512_set1_epi32(base[pixel]), w);
            }
        }
        _mm512_reduce_add_epi32(acc.iter().fold(_mm512_setzero_si512(), |t, &s| _mm512_add_epi32(t, s))) as f64
    }
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::arch::is_x86_feature_detected as has;
    use std::time::Instant;
    if !(has!("avx2") && has!("fma")) {
        println!("this CPU has no AVX2 and FMA: the runtime's vector kernels do not run here");
        return;
    }
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(7, |s| s.parse().expect("ROUNDS: a number"));
    let steps = 20_000_000;
    type Probe = (&'static str, unsafe fn(usize) -> f64, usize);
    // (name, probe, multiply-adds per step), the ones this CPU runs; the first is f32 on 256 bits.
    let mut probes: Vec<Probe> = vec![
        ("f32 FMA 256-bit", probe::f32_fma, 12 * 8),
        ("int8 AVX2", probe::int8_madd, 4 * 2 * 32),
        ("i16 AVX2", probe::i16_madd, 6 * 2 * 16),
    ];
    if has!("avx512f") {
        probes.push(("f32 FMA 512-bit", probe::f32_fma_512, 12 * 16));
    }
    if has!("avx512f") && has!("avx512bw") {
        probes.push(("int8 AVX-512BW", probe::int8_avx512_bw, 4 * 2 * 64));
    }
    if has!("avx512f") && has!("avx512bw") && has!("avx512vnni") {
        probes.push(("int8 AVX-512 VNNI", probe::int8_avx512_vnni, 4 * 2 * 64));
        probes.push(("int8 AVX-512 VNNI, 12 chains", probe::int8_avx512_vnni_6, 6 * 2 * 64));
        probes.push(("i16 AVX-512 VNNI", probe::i16_avx512_vnni, 12 * 32));
    }
    println!(
        "int8 kernels' path here: {} (MEMSEG_INT8_ISA can pick a narrower one)",
        memseg_runtime::quant::Isa::widest()
    );
    // Per round, each probe's rate; the order rotates, so that a change of clock speed hits
    // every probe alike.
    let mut rates: Vec<Vec<f64>> = vec![Vec::new(); probes.len()];
    for round in 0..rounds {
        for i in 0..probes.len() {
            let kind = (round + i) % probes.len();
            let (_, run, per_step) = probes[kind];
            let t = Instant::now();
            // SAFETY: each probe was listed only where the CPU has its features.
            let sink = unsafe { run(steps) };
            std::hint::black_box(sink);
            rates[kind].push((steps * per_step) as f64 / t.elapsed().as_secs_f64() / 1e9);
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let f32_widest = probes
        .iter()
        .zip(&rates)
        .filter(|((name, _, _), _)| name.starts_with("f32"))
        .map(|(_, r)| median(r))
        .fold(0.0, f64::max);
    println!("one core, median of {rounds} rounds (ratio to the widest f32 FMA):");
    for ((name, _, _), r) in probes.iter().zip(&rates) {
        let m = median(r);
        println!("  {name:<30} {m:7.1} GMAC/s  {:.2}x", m / f32_widest);
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("the probe is written for x86-64 (AVX2); the runtime's other paths are scalar");
}
