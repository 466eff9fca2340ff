//! Which instruction set the int8 kernels run on. Every path gives the same exact s32 sums; the
//! wider ones multiply more per instruction: AVX2 with `vpmaddubsw`/`vpmaddwd` on 256 bits,
//! AVX-VNNI (Alder Lake and later cores without AVX-512) with `vpdpbusd`/`vpdpwssd` on 256 bits,
//! AVX-512BW with the AVX2 sequence on 512 bits, AVX-512 VNNI (Cascade Lake, Ice Lake and
//! later, Zen 4 and later) with `vpdpbusd`/`vpdpwssd` on 512 bits.
//!
//! The widest path the CPU runs is taken unless [`Isa::choose`] picked another first (the CLI's
//! `MEMSEG_INT8_ISA`), so that the paths can be timed against each other on one machine.

use memseg_nn::simd::FloatIsa;
use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

/// An int8 kernel path, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain integer arithmetic: any CPU.
    Portable,
    Avx2,
    AvxVnni,
    Avx512Bw,
    Avx512Vnni,
}

/// The path every int8 kernel of this process runs, fixed at its first use.
static IN_USE: OnceLock<Isa> = OnceLock::new();

impl Isa {
    pub const ALL: [Isa; 5] = [Isa::Portable, Isa::Avx2, Isa::AvxVnni, Isa::Avx512Bw, Isa::Avx512Vnni];

    /// The name `MEMSEG_INT8_ISA` takes and the benchmark prints.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::AvxVnni => "avx-vnni",
            Isa::Avx512Bw => "avx512bw",
            Isa::Avx512Vnni => "avx512-vnni",
        }
    }

    /// Whether this CPU (and its operating system) runs the path.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Isa::Portable => true,
                // FMA for the epilogues' float steps (every AVX2 CPU has it).
                Isa::Avx2 => has!("avx2") && has!("fma"),
                Isa::AvxVnni => has!("avx2") && has!("fma") && has!("avxvnni"),
                Isa::Avx512Bw => has!("avx512f") && has!("avx512bw"),
                Isa::Avx512Vnni => has!("avx512f") && has!("avx512bw") && has!("avx512vnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Isa::Portable
        }
    }

    /// The widest path this CPU runs within the float loops' path ([`FloatIsa::in_use`]): a
    /// process whose float loops are capped at AVX2 (`MEMSEG_F32_ISA`) runs the int8 kernels
    /// as an AVX2 CPU would, on AVX-VNNI where the CPU has it.
    pub fn widest() -> Isa {
        Self::widest_up_to(match FloatIsa::in_use() {
            FloatIsa::Avx512 => Isa::Avx512Vnni,
            FloatIsa::Avx2 => Isa::AvxVnni,
            FloatIsa::Baseline => Isa::Portable,
        })
    }

    /// The widest path this CPU runs, whatever the float loops' path.
    pub fn cpu_widest() -> Isa {
        Self::widest_up_to(Isa::Avx512Vnni)
    }

    /// The widest path this CPU runs at most as wide as `cap`.
    fn widest_up_to(cap: Isa) -> Isa {
        Self::ALL
            .into_iter()
            .rev()
            .find(|isa| *isa <= cap && isa.supported())
            .unwrap_or(Isa::Portable)
    }

    /// Makes every int8 kernel of this process run `self`. Fails if the CPU lacks it, or if the
    /// kernels already run another path (the choice is made once, before the first int8
    /// convolution, and kept: the kernels ask for it per row and per GEMM).
    pub fn choose(self) -> Result<(), String> {
        if !self.supported() {
            let have: Vec<&str> = Self::ALL.into_iter().filter(|i| i.supported()).map(Isa::name).collect();
            return Err(format!("this CPU has no {self} int8 path (it has {})", have.join(", ")));
        }
        match *IN_USE.get_or_init(|| self) {
            chosen if chosen == self => Ok(()),
            chosen => Err(format!(
                "the int8 kernels already run {chosen}; {self} must be chosen before"
            )),
        }
    }

    /// The float and int8 paths `MEMSEG_F32_ISA` and `MEMSEG_INT8_ISA` name (unset or `auto`:
    /// the widest), the float one first, since the int8 default follows it.
    pub fn choose_paths_from_env() -> Result<(), String> {
        memseg_nn::simd::choose_from_env("MEMSEG_F32_ISA", FloatIsa::choose)?;
        memseg_nn::simd::choose_from_env("MEMSEG_INT8_ISA", Isa::choose)
    }

    /// The path the int8 kernels run: the one [`Isa::choose`] picked, else the widest.
    pub fn in_use() -> Isa {
        *IN_USE.get_or_init(Self::widest)
    }

    /// Output pixels per tile of the direct kernel on this path (at most
    /// [`super::kernel::MR`]): 8 on the 512-bit paths, 4 on the others.
    pub(crate) fn tile_rows(self) -> usize {
        match self {
            Isa::Avx512Bw | Isa::Avx512Vnni => 8,
            Isa::Portable | Isa::Avx2 | Isa::AvxVnni => 4,
        }
    }

    /// Whether the direct kernel's tiles take two blocks of output channels at once on this
    /// path (the 512-bit ones: 8 pixels x 32 channels in 16 of the 32 registers).
    pub(crate) fn pairs_blocks(self) -> bool {
        matches!(self, Isa::Avx512Bw | Isa::Avx512Vnni)
    }

    /// Whether int8 Winograd F(2x2) is faster than the direct kernel on this path (what
    /// [`crate::WinogradPolicy::Auto`] follows). Its point GEMMs multiply i16 pairs, 2.25x
    /// fewer products than the direct kernel's u8 x s8 ones but at most half as many per
    /// instruction, plus the transforms: that pays against AVX2's two-instruction u8 x s8
    /// sequence and not against the 512-bit or VNNI paths. Measured on a 2-core AMD EPYC (Zen
    /// 5), ResNet18-DeepLabv3 at 688x512: with Winograd 0.79x the direct kernel's time on AVX2,
    /// 1.2x on AVX-VNNI, 1.1x on AVX-512BW and 1.3x on AVX-512 VNNI (docs/benchmarks.md).
    pub fn winograd_pays(self) -> bool {
        matches!(self, Isa::Portable | Isa::Avx2)
    }

    /// Whether this path's int8 form of a stride-1 3x3 convolution is faster than f32
    /// Winograd F(4x4), which multiplies 4x fewer times than the direct kernel: not on AVX2,
    /// whose int8 products (two instructions per 32, or int8 Winograd F(2x2) on i16 pairs) do
    /// not make up for it. Measured on a 2-core AMD EPYC (Zen 5), ResNet18-DeepLabv3 at 688x512,
    /// the f32 layers on AVX2: its 64- and 128-channel layers took 1.32x and 1.19x f32 F(4x4)'s
    /// time in int8 on AVX2, 0.70x and 0.80x on AVX-VNNI, 0.78x and 0.98x on AVX-512BW (the f32
    /// layers there on AVX-512). Where it is not, the int8 engine keeps those layers f32.
    pub fn int8_beats_winograd_f4(self) -> bool {
        !matches!(self, Isa::Portable | Isa::Avx2)
    }

    /// Whether MobileNetV2's thin blocks (expand layers of [`super::MIN_FUSED_EXPAND`] to
    /// [`super::MIN_REDUCTION`] inputs) run in int8 on this path. Their epilogues take as many
    /// instructions as their products; VNNI's one-instruction multiply-accumulate leaves room
    /// for them. On a 2-core AMD EPYC (Zen 5), MobileNetV2-Upsampling at 688x512 with those
    /// blocks int8 took 0.84-0.91x the time with them f32 on AVX-512 VNNI, 0.98-1.08x on
    /// AVX-VNNI, 0.95-1.10x on AVX-512BW and 1.09-1.12x on AVX2 (its f32 layers running AVX-512
    /// in every case). With the f32 layers on AVX2 too, as on a CPU whose widest path is
    /// AVX-VNNI (`MEMSEG_F32_ISA=avx2`): 0.89-0.97x in seven of eight alternated pairs on
    /// AVX-VNNI, 1.12x in one; on AVX2 0.967-0.987x in four runs of the `int8_layers_bench`
    /// example (single rounds 0.83-1.08x), no clear gain, so they stay f32 there.
    pub fn thin_blocks_pay(self) -> bool {
        matches!(self, Isa::AvxVnni | Isa::Avx512Vnni)
    }

    /// Every path this CPU runs: the tests check each against the integer definition.
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Isa> {
        Self::ALL.into_iter().filter(|isa| isa.supported()).collect()
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Isa {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|isa| isa.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.into_iter().map(Isa::name).collect();
            format!("unknown int8 path {s:?} (expected one of {})", names.join(", "))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_path_is_the_widest_available() {
        let available = Isa::available();
        eprintln!("int8 paths on this CPU: {available:?}");
        assert_eq!(available.first(), Some(&Isa::Portable));
        if FloatIsa::in_use() == FloatIsa::widest() {
            assert_eq!(available.last(), Some(&Isa::widest()));
        }
        // A VNNI path implies the plain path of its width.
        assert!(!Isa::Avx512Vnni.supported() || Isa::Avx512Bw.supported());
        assert!(!Isa::AvxVnni.supported() || Isa::Avx2.supported());
    }

    #[test]
    fn names_parse_back() {
        for isa in Isa::ALL {
            assert_eq!(isa.name().parse::<Isa>(), Ok(isa));
        }
        let err = "avx512".parse::<Isa>().unwrap_err();
        assert!(err.contains("avx512-vnni"), "{err}");
    }

    #[test]
    fn a_path_the_cpu_lacks_cannot_be_chosen() {
        if let Some(missing) = Isa::ALL.into_iter().find(|isa| !isa.supported()) {
            let err = missing.choose().unwrap_err();
            assert!(err.contains(missing.name()), "{err}");
        }
        // The path in use can always be chosen again; another one no longer can.
        let in_use = Isa::in_use();
        assert_eq!(in_use.choose(), Ok(()));
        if let Some(other) = Isa::available().into_iter().find(|&isa| isa != in_use) {
            assert!(other.choose().unwrap_err().contains("already run"));
        }
    }
}
