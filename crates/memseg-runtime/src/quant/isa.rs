//! Which instruction set the int8 kernels run on. Every path gives the same exact s32 sums; the
//! wider ones multiply more per instruction: AVX2 with `vpmaddubsw`/`vpmaddwd` on 256 bits,
//! AVX-VNNI (Alder Lake and later cores without AVX-512) with `vpdpbusd`/`vpdpwssd` on 256 bits,
//! AVX-512BW with the AVX2 sequence on 512 bits, AVX-512 VNNI (Cascade Lake, Ice Lake and
//! later, Zen 4 and later) with `vpdpbusd`/`vpdpwssd` on 512 bits.

/// An int8 kernel path, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Isa {
    /// Plain integer arithmetic: any CPU.
    Portable,
    Avx2,
    AvxVnni,
    Avx512Bw,
    Avx512Vnni,
}

impl Isa {
    const ALL: [Isa; 5] = [Isa::Portable, Isa::Avx2, Isa::AvxVnni, Isa::Avx512Bw, Isa::Avx512Vnni];

    /// Whether this CPU (and its operating system) runs the path.
    pub(crate) fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Isa::Portable => true,
                Isa::Avx2 => has!("avx2"),
                Isa::AvxVnni => has!("avx2") && has!("avxvnni"),
                Isa::Avx512Bw => has!("avx512f") && has!("avx512bw"),
                Isa::Avx512Vnni => has!("avx512f") && has!("avx512bw") && has!("avx512vnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Isa::Portable
        }
    }

    /// The widest path this CPU runs, found once: the kernels ask for it per row and per GEMM.
    pub(crate) fn best() -> Isa {
        static BEST: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| {
            Self::ALL
                .into_iter()
                .rev()
                .find(|isa| isa.supported())
                .unwrap_or(Isa::Portable)
        })
    }

    /// Every path this CPU runs: the tests check each against the integer definition.
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Isa> {
        Self::ALL.into_iter().filter(|isa| isa.supported()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_path_is_the_widest_available() {
        let available = Isa::available();
        eprintln!("int8 paths on this CPU: {available:?}");
        assert_eq!(available.first(), Some(&Isa::Portable));
        assert_eq!(available.last(), Some(&Isa::best()));
        // A VNNI path implies the plain path of its width.
        assert!(!Isa::Avx512Vnni.supported() || Isa::Avx512Bw.supported());
        assert!(!Isa::AvxVnni.supported() || Isa::Avx2.supported());
    }
}
