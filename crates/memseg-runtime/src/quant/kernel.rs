//! The u8 x s8 → s32 dot products of the int8 convolutions: a tile of up to [`MR`] output pixels
//! of one output row by one block of [`NR`] output channels, its reduction running over the
//! taps (implicit GEMM: each tap is an offset into the padded u8 input, no im2col copy) and,
//! within a tap, over the input channels four at a time.
//!
//! The AVX2 and AVX-512BW paths multiply with `vpmaddubsw`, which adds two u8 x s8 products into
//! a saturating s16: weights are quantised to [-63, 63] ([`super::WEIGHT_MAX`]) so that
//! 2 x 255 x 63 = 32130 never saturates. The VNNI paths (`vpdpbusd`) add four products straight
//! into the s32 accumulator. Every path ([`Isa`]) gives the same exact s32 sums.

use super::ActQuant;
use super::isa::Isa;
use super::lanes::Lanes16;
use crate::conv::Act;

/// Most output pixels per tile: the 512-bit paths' tiles ([`Isa::tile_rows`]). Each pixel's
/// 16 channels take two registers (even and odd input groups), so 8 pixels fill 16 of the 32
/// 512-bit registers, and every weight vector loaded serves 8 pixels instead of 4 (on a Zen 5,
/// ResNet18-DeepLabv3's int8 network took about 0.9x the time it took with 4). The 256-bit
/// paths, with 16 registers, keep 4.
pub(crate) const MR: usize = 8;
/// Output channels per weight block.
pub(crate) const NR: usize = 16;

/// A tile's s32 sums, `[pixel][channel]`, over one block of output channels (the first [`NR`]
/// lanes) or two ([`Isa::pairs_blocks`]).
pub(crate) type Sums = [[i32; 2 * NR]; MR];

/// Weights of one convolution packed for the tiles: per block of [`NR`] output channels, per
/// tap, per group of four input channels, `NR x 4` bytes (channel-major, its four inputs
/// contiguous). Missing channels (past `cout`, past `cin` up to the multiple of four) are zero.
#[derive(Clone, Debug)]
pub(crate) struct PackedWeights {
    pub(crate) data: Vec<i8>,
    /// Bytes of one channel block: taps x groups x NR x 4.
    pub(crate) block_len: usize,
    pub(crate) groups: usize,
}

impl PackedWeights {
    /// From quantised weights `q[co][tap][ci]` of `cout` channels, `taps` taps, `cin` inputs.
    pub(crate) fn new(q: &[i8], cout: usize, taps: usize, cin: usize) -> Self {
        let groups = cin.div_ceil(4);
        let block_len = taps * groups * NR * 4;
        let blocks = cout.div_ceil(NR);
        let mut data = vec![0i8; blocks * block_len];
        for co in 0..cout {
            let (blk, lane) = (co / NR, co % NR);
            for t in 0..taps {
                for ci in 0..cin {
                    let (g, q4) = (ci / 4, ci % 4);
                    data[blk * block_len + ((t * groups + g) * NR + lane) * 4 + q4] = q[(co * taps + t) * cin + ci];
                }
            }
        }
        Self {
            data,
            block_len,
            groups,
        }
    }
}

/// One tap of the implicit GEMM: its byte offset into the padded u8 input (from the pixel's
/// own start) and where its weights begin in a channel block of [`PackedWeights`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Tap {
    pub(crate) input: usize,
    pub(crate) weights: usize,
}

/// The taps of a convolution on the padded u8 input (`c4` bytes per pixel, `wp` pixels per
/// row) and the groups of four inputs read at each.
///
/// Without dilation, the `k` taps of a kernel row are `c4` bytes apart, i.e. back to back, and
/// the packed weights hold them in that order too (tap-major, then group): they become one tap
/// of `k` times the groups. The tile loops then run `k` times longer and restart `k` times
/// less often, which matters most where a tap holds few groups (the 3-channel stems: one).
#[derive(Debug, PartialEq)]
pub(crate) struct Taps {
    pub(crate) taps: Vec<Tap>,
    pub(crate) groups: usize,
    k: usize,
}

impl Taps {
    pub(crate) fn new(k: usize, dilation: usize, wp: usize, c4: usize) -> Self {
        let groups = c4 / 4;
        let (positions, groups) = if dilation == 1 {
            ((0..k).map(|ky| ky * wp * c4).collect::<Vec<_>>(), k * groups)
        } else {
            let at = |t: usize| ((t / k) * dilation * wp + (t % k) * dilation) * c4;
            ((0..k * k).map(at).collect(), groups)
        };
        let taps = positions
            .into_iter()
            .enumerate()
            .map(|(i, input)| Tap {
                input,
                weights: i * groups * NR * 4,
            })
            .collect();
        Self { taps, groups, k }
    }

    /// Whether a kernel row's taps are one merged tap (no dilation), so that columns cannot
    /// be left out one by one.
    pub(crate) fn merged(&self) -> bool {
        self.taps.len() == self.k
    }

    /// The taps of the kernel rows in `rows` and the kernel columns in `cols` (bit `i`: row or
    /// column `i`; merged taps need every column), and the kernel positions (`ky·k + kx`) they
    /// cover: the taps that read the input rather than its padding, for outputs whose other
    /// taps fall in the padding.
    pub(crate) fn subset(&self, rows: u64, cols: u64) -> (Vec<Tap>, Vec<usize>) {
        let k = self.k;
        let all = (1u64 << k) - 1;
        assert!(!self.merged() || cols & all == all, "merged taps keep every column");
        let mut taps = Vec::new();
        let mut positions = Vec::new();
        for ky in (0..k).filter(|ky| rows >> ky & 1 == 1) {
            if self.merged() {
                taps.push(self.taps[ky]);
                positions.extend((0..k).map(|kx| ky * k + kx));
            } else {
                for kx in (0..k).filter(|kx| cols >> kx & 1 == 1) {
                    taps.push(self.taps[ky * k + kx]);
                    positions.push(ky * k + kx);
                }
            }
        }
        (taps, positions)
    }
}

/// One tile's inputs: `rows` pixels starting at `a`, `row_step` bytes apart, each reading its
/// taps ([`Tap`]) from its own start; the weights of one channel block.
pub(crate) struct Tile<'a> {
    pub(crate) a: &'a [u8],
    pub(crate) row_step: usize,
    pub(crate) rows: usize,
    pub(crate) taps: &'a [Tap],
    /// The tile's blocks of weights, from the first one's start.
    pub(crate) weights: &'a [i8],
    pub(crate) groups: usize,
    /// Blocks of output channels: 1, or 2 on the paths that pair them.
    pub(crate) blocks: usize,
    /// Bytes from one block's weights to the next's ([`PackedWeights::block_len`]).
    pub(crate) block_len: usize,
}

/// Where an output row of an int8 convolution goes, from its first pixel: f32 values, or the
/// u8 codes of the next int8 layer's input quantisation (the value, then
/// [`ActQuant::quantize`]), `pixel` elements from one pixel to the next.
#[derive(Clone, Copy, Debug)]
pub(crate) enum RowOut {
    F32 {
        ptr: *mut f32,
        pixel: usize,
    },
    Codes {
        ptr: *mut u8,
        pixel: usize,
        quant: ActQuant,
    },
}

// SAFETY: a RowOut is a destination that the tasks of one convolution share; each task writes
// only its own pixels and channels of it (the contract of every kernel taking one).
unsafe impl Send for RowOut {}
// SAFETY: as for Send.
unsafe impl Sync for RowOut {}

/// A [`RowOut`] whose kind is fixed at compile time (`CODES`: u8 codes, else f32), so that an
/// epilogue stores each vector without a branch on it: the kernels' epilogues instantiated per
/// kind ([`epilogue_kinds`]).
#[derive(Clone, Copy)]
pub(crate) struct OutAs<const CODES: bool> {
    ptr: *mut u8,
    pixel: usize,
    inv_scale: f32,
    zero_point: f32,
}

impl<const CODES: bool> OutAs<CODES> {
    #[inline(always)]
    pub(crate) fn new(out: RowOut) -> Self {
        debug_assert_eq!(CODES, matches!(out, RowOut::Codes { .. }), "the destination's kind");
        match out {
            RowOut::F32 { ptr, pixel } => Self {
                ptr: ptr.cast::<u8>(),
                pixel,
                inv_scale: 1.0,
                zero_point: 0.0,
            },
            RowOut::Codes { ptr, pixel, quant } => Self {
                ptr,
                pixel,
                inv_scale: quant.inv_scale(),
                zero_point: quant.zero_point as f32,
            },
        }
    }

    /// Writes the lanes of `y` to channels `ch..ch + LANES` of pixel `px` (as codes: the bytes
    /// of [`ActQuant::quantize`], by [`crate::simd::Vector::store_codes`]).
    ///
    /// # Safety
    /// The CPU has the vector's instructions; those channels of that pixel lie inside the
    /// destination and nothing else accesses them.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) unsafe fn store_vector<F: crate::simd::Vector>(self, px: usize, ch: usize, y: F) {
        let at = px * self.pixel + ch;
        // SAFETY: the caller's contract.
        unsafe {
            if CODES {
                y.store_codes(self.ptr.add(at), F::splat(self.inv_scale), F::splat(self.zero_point));
            } else {
                y.store(self.ptr.cast::<f32>().add(at));
            }
        }
    }
}

/// The activation an epilogue's `ACT` parameter names (0 none, 1 ReLU, 2 ReLU6).
#[inline(always)]
pub(crate) const fn act_of(code: u8) -> Act {
    match code {
        0 => Act::None,
        1 => Act::Relu,
        _ => Act::Relu6,
    }
}

/// Runs `$body!(ACT, CODES)` for the activation `$act` and the destination `$out` (a
/// [`RowOut`]): one instantiation per kind of epilogue, chosen once per row instead of per
/// vector.
macro_rules! epilogue_kinds {
    ($act:expr, $out:expr, $body:ident) => {
        match ($act, matches!($out, $crate::quant::kernel::RowOut::Codes { .. })) {
            ($crate::conv::Act::None, false) => $body!(0, false),
            ($crate::conv::Act::Relu, false) => $body!(1, false),
            ($crate::conv::Act::Relu6, false) => $body!(2, false),
            ($crate::conv::Act::None, true) => $body!(0, true),
            ($crate::conv::Act::Relu, true) => $body!(1, true),
            ($crate::conv::Act::Relu6, true) => $body!(2, true),
        }
    };
}
pub(crate) use epilogue_kinds;

impl RowOut {
    /// The destination `pixels` pixels further on.
    ///
    /// # Safety
    /// Those pixels lie inside the destination's allocation.
    pub(crate) unsafe fn skip(self, pixels: usize) -> Self {
        // SAFETY: the caller's contract.
        unsafe {
            match self {
                RowOut::F32 { ptr, pixel } => RowOut::F32 {
                    ptr: ptr.add(pixels * pixel),
                    pixel,
                },
                RowOut::Codes { ptr, pixel, quant } => RowOut::Codes {
                    ptr: ptr.add(pixels * pixel),
                    pixel,
                    quant,
                },
            }
        }
    }

    /// Writes `values` to channels `c0..c0 + values.len()` of pixel `px` (as codes: the bytes of
    /// [`ActQuant::quantize`], by the vector quantisation).
    ///
    /// # Safety
    /// Those channels of that pixel lie inside the destination and nothing else accesses them.
    #[inline(always)]
    pub(crate) unsafe fn write(self, px: usize, c0: usize, values: &[f32]) {
        // SAFETY: the caller's contract.
        unsafe {
            match self {
                RowOut::F32 { ptr, pixel } => {
                    std::ptr::copy_nonoverlapping(values.as_ptr(), ptr.add(px * pixel + c0), values.len())
                }
                RowOut::Codes { ptr, pixel, quant } => {
                    let dst = std::slice::from_raw_parts_mut(ptr.add(px * pixel + c0), values.len());
                    super::quantize_run(dst, values, quant);
                }
            }
        }
    }
}

/// One task of an int8 convolution: output pixels `0..ow` of one output row, channel blocks
/// `blocks`, the values `(sum - offset) * multiplier + bias`, then the activation, written to
/// a [`RowOut`] (from the row's first pixel).
pub(crate) struct RowJob<'a> {
    /// The padded input from the row's first tap position on.
    pub(crate) a: &'a [u8],
    /// Bytes between consecutive output pixels' inputs (stride x padded channels).
    pub(crate) pixel_step: usize,
    pub(crate) ow: usize,
    pub(crate) taps: &'a [Tap],
    /// Groups of four inputs read at each tap: the weights' own, or a multiple of it where
    /// consecutive taps lie back to back in the input (see [`Taps`]).
    pub(crate) groups: usize,
    pub(crate) weights: &'a PackedWeights,
    pub(crate) blocks: std::ops::Range<usize>,
    pub(crate) cout: usize,
    /// Per output channel: the zero point's share of the sum over `taps`.
    pub(crate) offset: &'a [i32],
    pub(crate) multiplier: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) act: Act,
}

/// Runs `job` into `out` on the widest path the CPU has.
///
/// # Safety
/// `out` holds `ow` pixels of `cout` channels whose channels of `job.blocks` nothing else
/// accesses during the call (other tasks may write the row's other blocks).
pub(crate) unsafe fn run_row(job: &RowJob, out: RowOut) {
    // SAFETY: the caller's contract; the path in use runs on this CPU.
    unsafe { run_row_on(Isa::in_use(), job, out) }
}

/// [`run_row`] on the path `isa`.
///
/// # Safety
/// As for [`run_row`].
unsafe fn run_row_on(isa: Isa, job: &RowJob, out: RowOut) {
    assert!(
        isa == Isa::in_use() || isa.supported(),
        "int8 path {isa:?} on a CPU without it"
    );
    let reach = (job.ow - 1) * job.pixel_step + taps_reach(job.taps, job.groups).0;
    assert!(job.ow >= 1 && reach <= job.a.len(), "int8 row input bounds");
    assert!(job.blocks.end <= job.cout.div_ceil(NR), "int8 row channel blocks");
    assert!(
        job.blocks.end * job.weights.block_len <= job.weights.data.len()
            && job.weights.block_len >= taps_reach(job.taps, job.groups).1,
        "int8 row weight bounds"
    );
    // SAFETY: the CPU runs the path `isa` (checked above); the reads were checked above, the
    // writes are the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => x86::row_avx512_vnni(job, out),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Bw => x86::row_avx512_bw(job, out),
            #[cfg(target_arch = "x86_64")]
            Isa::AvxVnni => x86::row_avx_vnni(job, out),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => x86::row_avx2(job, out),
            _ => row_body(job, out, (Isa::Portable, dot_tile_scalar), quantize_scalar, |_, _| {
                false
            }),
        }
    }
}

/// The input bytes a pixel's taps reach from its start, and the weight bytes of a channel
/// block they reach, for `groups` groups of four at each.
fn taps_reach(taps: &[Tap], groups: usize) -> (usize, usize) {
    let input = taps.iter().map(|t| t.input + groups * 4).max().unwrap_or(0);
    let weights = taps.iter().map(|t| t.weights + groups * NR * 4).max().unwrap_or(0);
    (input, weights)
}

/// The epilogue of one tile on the paths that run it on the accumulators while they are still
/// in registers ([`TileEpilogue`]): the tile's first pixel and channel in the row's output,
/// the operands of its channels (from its first on), and the destination (the activation is
/// the epilogue's own, fixed at compile time).
pub(crate) struct Finish<'a> {
    out: RowOut,
    ox: usize,
    c0: usize,
    offset: &'a [i32],
    multiplier: &'a [f32],
    bias: &'a [f32],
}

/// The row's loop, with `dot` for the tiles' sums: inlined into each path, so that the
/// epilogue is compiled for that path's instruction set too. `isa` gives the pixels per tile
/// and whether the tiles take two blocks of channels at once (an odd last block alone).
/// `fused` runs a tile whose channels are all inside the output with its epilogue on the
/// registers, and says whether it did; the other tiles go through [`Sums`].
///
/// # Safety
/// As for [`run_row`].
#[inline(always)]
unsafe fn row_body(
    job: &RowJob,
    out: RowOut,
    (isa, dot): (Isa, impl Fn(&Tile, &mut Sums)),
    quantize: impl Fn(&mut [u8], &[f32], ActQuant),
    fused: impl Fn(&Tile, &Finish) -> bool,
) {
    let (tile_rows, pairs) = (isa.tile_rows(), isa.pairs_blocks());
    let mut acc = [[0i32; 2 * NR]; MR];
    let block_len = job.weights.block_len;
    let mut blk = job.blocks.start;
    while blk < job.blocks.end {
        let blocks = if pairs && blk + 1 < job.blocks.end { 2 } else { 1 };
        let weights = &job.weights.data[blk * block_len..][..blocks * block_len];
        let (c0, lanes) = (blk * NR, (blocks * NR).min(job.cout - blk * NR));
        let (offset, multiplier, bias) = (
            &job.offset[c0..c0 + lanes],
            &job.multiplier[c0..c0 + lanes],
            &job.bias[c0..c0 + lanes],
        );
        for ox in (0..job.ow).step_by(tile_rows) {
            let rows = tile_rows.min(job.ow - ox);
            let tile = Tile {
                a: &job.a[ox * job.pixel_step..],
                row_step: job.pixel_step,
                rows,
                taps: job.taps,
                weights,
                groups: job.groups,
                blocks,
                block_len,
            };
            let finish = Finish {
                out,
                ox,
                c0,
                offset,
                multiplier,
                bias,
            };
            if lanes == blocks * NR && fused(&tile, &finish) {
                continue;
            }
            dot(&tile, &mut acc);
            let mut values = [0.0f32; 2 * NR];
            for (r, sums) in acc.iter().enumerate().take(rows) {
                // f32 straight into the destination; codes through the buffer.
                let vals = match out {
                    // SAFETY: pixel ox + r < ow, channels c0..c0 + lanes of this task's blocks.
                    RowOut::F32 { ptr, pixel } => unsafe {
                        std::slice::from_raw_parts_mut(ptr.add((ox + r) * pixel + c0), lanes)
                    },
                    RowOut::Codes { .. } => &mut values[..lanes],
                };
                match job.act {
                    Act::None => epilogue(vals, sums, (offset, multiplier, bias), |v| v),
                    Act::Relu => epilogue(vals, sums, (offset, multiplier, bias), |v| Act::Relu.apply(v)),
                    Act::Relu6 => epilogue(vals, sums, (offset, multiplier, bias), |v| Act::Relu6.apply(v)),
                }
                if let RowOut::Codes { ptr, pixel, quant } = out {
                    // SAFETY: as above.
                    let dst = unsafe { std::slice::from_raw_parts_mut(ptr.add((ox + r) * pixel + c0), lanes) };
                    quantize(dst, &values[..lanes], quant);
                }
            }
        }
        blk += blocks;
    }
}

/// `dst[i] = q.quantize(src[i])` one at a time (the portable path's epilogue, and the vector
/// paths' tails).
fn quantize_scalar(dst: &mut [u8], src: &[f32], q: ActQuant) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = q.quantize(v);
    }
}

/// `values[i] = act((sums[i] - offset[i]) · multiplier[i] + bias[i])`, with the activation a
/// constant of each instantiation (so that the loop vectorises).
#[inline(always)]
fn epilogue(
    values: &mut [f32],
    sums: &[i32],
    (offset, multiplier, bias): (&[i32], &[f32], &[f32]),
    act: impl Fn(f32) -> f32,
) {
    for ((((d, &s), &o), &m), &b) in values.iter_mut().zip(sums).zip(offset).zip(multiplier).zip(bias) {
        *d = act((s - o) as f32 * m + b);
    }
}

/// The tile's s32 sums, `[pixel][channel]`, on the path `isa` (which this CPU must support):
/// the tests' entry to each path, and the int8 memory read's products.
pub(crate) fn dot_tile(isa: Isa, t: &Tile, out: &mut Sums) {
    check_tile(isa, t);
    // SAFETY: the CPU runs `isa` and the bounds hold (both checked just above).
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Vnni => x86::dot_avx512_vnni(t, out),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512Bw => x86::dot_avx512_bw(t, out),
            #[cfg(target_arch = "x86_64")]
            Isa::AvxVnni => x86::dot_avx_vnni(t, out),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => x86::dot_avx2(t, out),
            _ => dot_tile_scalar(t, out),
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::SumVector;

/// An epilogue that the vector paths run on a tile's sums while they are still in registers
/// ([`dot_tile_into`], and the convolutions' own, `FinishAs`).
#[cfg(target_arch = "x86_64")]
pub(crate) trait TileEpilogue {
    /// Pixel `r`'s sums of the tile's channels `ch..ch + LANES` (counted from the tile's first).
    ///
    /// # Safety
    /// The CPU has `S`'s instructions; what the implementation touches for those channels of
    /// that pixel lies inside its buffers and is not accessed by anything else meanwhile.
    unsafe fn apply<S: SumVector>(&self, r: usize, ch: usize, sums: S);
}

/// The tile's sums (all its channels inside its weights' blocks) through `epilogue` on the
/// registers, on the path `isa` (which this CPU must support); `false`, with nothing done, on
/// the portable path, where the caller goes through [`dot_tile`].
#[cfg(target_arch = "x86_64")]
pub(crate) fn dot_tile_into(isa: Isa, t: &Tile, epilogue: &impl TileEpilogue) -> bool {
    check_tile(isa, t);
    // SAFETY: the CPU runs `isa` and the bounds hold (both checked just above); the
    // epilogue's accesses are its own contract.
    unsafe {
        match isa {
            Isa::Avx512Vnni => x86::into_avx512_vnni(t, epilogue),
            Isa::Avx512Bw => x86::into_avx512_bw(t, epilogue),
            Isa::AvxVnni => x86::into_avx_vnni(t, epilogue),
            Isa::Avx2 => x86::into_avx2(t, epilogue),
            Isa::Portable => return false,
        }
    }
    true
}

/// Panics unless `t`'s reads lie in its buffers and `isa` runs on this CPU and takes its shape.
fn check_tile(isa: Isa, t: &Tile) {
    let (input, weights) = taps_reach(t.taps, t.groups);
    let reach = (t.rows - 1) * t.row_step + input;
    assert!(
        t.rows >= 1 && t.rows <= isa.tile_rows() && reach <= t.a.len(),
        "int8 tile input bounds"
    );
    assert!(
        t.blocks == 1 || (t.blocks == 2 && isa.pairs_blocks()),
        "int8 tile blocks on {isa:?}"
    );
    assert!(
        t.weights.len() >= (t.blocks - 1) * t.block_len + weights,
        "int8 tile weight bounds"
    );
    // The path in use was checked when chosen; asking the CPU again per tile showed in the
    // memory read's profile.
    assert!(
        isa == Isa::in_use() || isa.supported(),
        "int8 path {isa:?} on a CPU without it"
    );
}

/// The definition, in plain integer arithmetic (the baseline path, and the tests' reference).
pub(crate) fn dot_tile_scalar(t: &Tile, out: &mut Sums) {
    for (r, acc) in out.iter_mut().enumerate().take(t.rows) {
        *acc = [0; 2 * NR];
        for (b, acc) in acc.chunks_exact_mut(NR).take(t.blocks).enumerate() {
            for tap in t.taps {
                let a = &t.a[r * t.row_step + tap.input..];
                for g in 0..t.groups {
                    let w = &t.weights[b * t.block_len + tap.weights + g * NR * 4..][..NR * 4];
                    let a4 = &a[g * 4..g * 4 + 4];
                    for (lane, s) in acc.iter_mut().enumerate() {
                        for q in 0..4 {
                            *s += a4[q] as i32 * w[lane * 4 + q] as i32;
                        }
                    }
                }
            }
        }
    }
}

/// The 512-bit tiles' body, over any [`Lanes16`] (the intrinsics, or the tests' emulation):
/// the whole block of 16 channels in one vector (a group's weights are 16 channels x 4 bytes),
/// `madd(acc, four u8 in every lane, weights)`. Each finished accumulator goes to
/// `fin(pixel, first channel of the tile's, sums)`: into [`Sums`], or straight through an
/// epilogue ([`TileEpilogue`]) while still in a register.
///
/// # Safety
/// The CPU runs `V`'s and `madd`'s instructions, and the tile's reads are in bounds.
#[inline(always)]
unsafe fn tile_lanes16<V: Lanes16>(t: &Tile, fin: &mut impl FnMut(usize, usize, V), madd: impl Fn(V, V, V) -> V) {
    // SAFETY: the caller's contract.
    unsafe {
        if t.blocks == 2 {
            return match t.rows {
                8 => tile_lanes16_pair::<V, 8>(t, fin, &madd),
                7 => tile_lanes16_pair::<V, 7>(t, fin, &madd),
                6 => tile_lanes16_pair::<V, 6>(t, fin, &madd),
                5 => tile_lanes16_pair::<V, 5>(t, fin, &madd),
                4 => tile_lanes16_pair::<V, 4>(t, fin, &madd),
                3 => tile_lanes16_pair::<V, 3>(t, fin, &madd),
                2 => tile_lanes16_pair::<V, 2>(t, fin, &madd),
                _ => tile_lanes16_pair::<V, 1>(t, fin, &madd),
            };
        }
        match t.rows {
            8 => tile_lanes16_rows::<V, 8>(t, fin, &madd),
            7 => tile_lanes16_rows::<V, 7>(t, fin, &madd),
            6 => tile_lanes16_rows::<V, 6>(t, fin, &madd),
            5 => tile_lanes16_rows::<V, 5>(t, fin, &madd),
            4 => tile_lanes16_rows::<V, 4>(t, fin, &madd),
            3 => tile_lanes16_rows::<V, 3>(t, fin, &madd),
            2 => tile_lanes16_rows::<V, 2>(t, fin, &madd),
            _ => tile_lanes16_rows::<V, 1>(t, fin, &madd),
        }
    }
}

/// R pixels. Even and odd groups go to separate accumulators: twice the independent chains.
///
/// # Safety
/// As [`tile_lanes16`].
#[inline(always)]
unsafe fn tile_lanes16_rows<V: Lanes16, const R: usize>(
    t: &Tile,
    fin: &mut impl FnMut(usize, usize, V),
    madd: &impl Fn(V, V, V) -> V,
) {
    // SAFETY: the caller's contract: the CPU runs V's instructions.
    let mut acc = [[unsafe { V::zero() }; 2]; R];
    let a = t.a.as_ptr();
    for tap in t.taps {
        // SAFETY: every read of the loop lies within the bounds run_row (or dot_tile) checked.
        unsafe {
            let base = a.add(tap.input);
            let mut w = t.weights.as_ptr().add(tap.weights) as *const u8;
            let splat = |r: usize, g: usize| V::splat(base.add(r * t.row_step + g * 4));
            let mut g = 0;
            while g + 2 <= t.groups {
                let (w0, w1) = (V::load(w), V::load(w.add(64)));
                w = w.add(128);
                for (r, acc) in acc.iter_mut().enumerate() {
                    acc[0] = madd(acc[0], splat(r, g), w0);
                    acc[1] = madd(acc[1], splat(r, g + 1), w1);
                }
                g += 2;
            }
            if g < t.groups {
                let w0 = V::load(w);
                for (r, acc) in acc.iter_mut().enumerate() {
                    acc[0] = madd(acc[0], splat(r, g), w0);
                }
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        // SAFETY: the CPU runs V's instructions.
        fin(r, 0, unsafe { acc[0].add(acc[1]) });
    }
}

/// R pixels of two blocks (32 channels): each group's four inputs of a pixel broadcast once for
/// both blocks' weights, so a group of R pixels takes R + 2 loads for 2R multiply-accumulates
/// (the single block's tile: R + 1 for R), one accumulator per pixel and block.
///
/// # Safety
/// As [`tile_lanes16`]; the tile holds two blocks of weights.
#[inline(always)]
unsafe fn tile_lanes16_pair<V: Lanes16, const R: usize>(
    t: &Tile,
    fin: &mut impl FnMut(usize, usize, V),
    madd: &impl Fn(V, V, V) -> V,
) {
    // SAFETY: the caller's contract: the CPU runs V's instructions.
    let mut acc = [[unsafe { V::zero() }; 2]; R];
    let a = t.a.as_ptr();
    for tap in t.taps {
        // SAFETY: every read of the loop lies within the bounds run_row (or dot_tile) checked.
        unsafe {
            let base = a.add(tap.input);
            let w = t.weights.as_ptr().add(tap.weights) as *const u8;
            for g in 0..t.groups {
                let (w0, w1) = (V::load(w.add(g * 64)), V::load(w.add(t.block_len + g * 64)));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = V::splat(base.add(r * t.row_step + g * 4));
                    acc[0] = madd(acc[0], x, w0);
                    acc[1] = madd(acc[1], x, w1);
                }
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        fin(r, 0, acc[0]);
        fin(r, NR, acc[1]);
    }
}

/// The SIMD tiles: one body per register width, instantiated per instruction set with its
/// multiply-accumulate `madd(acc, four u8 broadcast, weights)` (inlined, so each instantiation
/// is compiled for its own target features).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Finish, Isa, OutAs, RowJob, RowOut, Sums, Tile, TileEpilogue, row_body, tile_lanes16};
    use crate::simd::Vector;
    use std::arch::x86_64::*;

    /// A register of s32 sums and the float vector of the same lanes.
    pub(crate) trait SumVector: Copy {
        type Float: Vector;
        /// The lanes as f32.
        ///
        /// # Safety
        /// The CPU has the vectors' instructions.
        unsafe fn as_float(self) -> Self::Float;
        /// `(self - offset) as f32` lane by lane (the subtraction exact in s32).
        ///
        /// # Safety
        /// The CPU has the vectors' instructions; `offset` holds LANES i32.
        unsafe fn minus_as_float(self, offset: *const i32) -> Self::Float;
        /// # Safety
        /// As above; `p` holds LANES writable i32.
        unsafe fn store_sums(self, p: *mut i32);
    }

    impl SumVector for __m512i {
        type Float = __m512;
        #[inline(always)]
        unsafe fn as_float(self) -> __m512 {
            // SAFETY: the caller's contract.
            unsafe { _mm512_cvtepi32_ps(self) }
        }
        #[inline(always)]
        unsafe fn minus_as_float(self, offset: *const i32) -> __m512 {
            // SAFETY: the caller's contract.
            unsafe { _mm512_cvtepi32_ps(_mm512_sub_epi32(self, _mm512_loadu_si512(offset.cast()))) }
        }
        #[inline(always)]
        unsafe fn store_sums(self, p: *mut i32) {
            // SAFETY: the caller's contract.
            unsafe { _mm512_storeu_si512(p.cast(), self) }
        }
    }

    impl SumVector for __m256i {
        type Float = __m256;
        #[inline(always)]
        unsafe fn as_float(self) -> __m256 {
            // SAFETY: the caller's contract.
            unsafe { _mm256_cvtepi32_ps(self) }
        }
        #[inline(always)]
        unsafe fn minus_as_float(self, offset: *const i32) -> __m256 {
            // SAFETY: the caller's contract.
            unsafe { _mm256_cvtepi32_ps(_mm256_sub_epi32(self, _mm256_loadu_si256(offset.cast()))) }
        }
        #[inline(always)]
        unsafe fn store_sums(self, p: *mut i32) {
            // SAFETY: the caller's contract.
            unsafe { _mm256_storeu_si256(p.cast(), self) }
        }
    }

    /// The convolutions' epilogue of a tile's [`Finish`] on the sums of pixel `r`, channels
    /// `ch..ch + LANES`: `(sums - offset) · multiplier + bias` (multiply and add rounded apart,
    /// as the scalar epilogue does), the activation, then f32 or codes (the bytes of
    /// [`crate::simd::Vector::store_codes`]); the same values as the epilogue through [`Sums`].
    /// The activation (`ACT`: 0 none, 1 ReLU, 2 ReLU6) and the kind of destination (`CODES`:
    /// u8 codes, else f32) are fixed at compile time, so there is no branch and no reload per
    /// vector: on the thin layers (reductions of 16 to 32) the epilogue takes more instructions
    /// than the products.
    pub(super) struct FinishAs<'a, const ACT: u8, const CODES: bool> {
        fin: &'a Finish<'a>,
        out: OutAs<CODES>,
    }

    impl<'a, const ACT: u8, const CODES: bool> FinishAs<'a, ACT, CODES> {
        #[inline(always)]
        pub(super) fn new(fin: &'a Finish<'a>) -> Self {
            Self {
                fin,
                out: OutAs::new(fin.out),
            }
        }
    }

    impl<const ACT: u8, const CODES: bool> TileEpilogue for FinishAs<'_, ACT, CODES> {
        #[inline(always)]
        unsafe fn apply<S: SumVector>(&self, r: usize, ch: usize, sums: S) {
            type F<S> = <S as SumVector>::Float;
            let f = self.fin;
            // SAFETY: the caller's contract: the channels lie inside the operands and the
            // destination.
            unsafe {
                let v = sums.minus_as_float(f.offset.as_ptr().add(ch));
                let v = F::<S>::mul(v, F::<S>::load(f.multiplier.as_ptr().add(ch)));
                let y = F::<S>::add(v, F::<S>::load(f.bias.as_ptr().add(ch))).activate(super::act_of(ACT));
                self.out.store_vector(f.ox + r, f.c0 + ch, y);
            }
        }
    }

    /// One path: `$row` (a row job) and `$dot` (a tile), compiled for `$features`, running
    /// `$tile` with the multiply-accumulate `madd(acc, four u8 in every lane, weights)` on
    /// `$sums` registers.
    macro_rules! int8_path {
        ($row:ident, $dot:ident, $into:ident, $features:literal, $isa:expr, $tile:expr, $madd:expr, $sums:ty) => {
            /// # Safety
            /// The CPU has the features named, and the row's reads and writes are in bounds
            /// (`run_row`'s contract).
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $row(job: &RowJob, out: RowOut) {
                type Float = <$sums as SumVector>::Float;
                // SAFETY: every tile of the row lies within the bounds run_row checked; a
                // fused tile's channels lie inside the output (row_body's condition).
                unsafe {
                    // One instantiation per activation and destination kind (FinishAs).
                    macro_rules! row_as {
                        ($act_code:literal, $codes:literal) => {
                            row_body(
                                job,
                                out,
                                ($isa, |t, acc| $dot(t, acc)),
                                |d, s, q| {
                                    let done = crate::quant::quantize_run_vector::<Float>(d, s, q);
                                    super::quantize_scalar(&mut d[done..], &s[done..], q);
                                },
                                |t, f| {
                                    let e = FinishAs::<$act_code, $codes>::new(f);
                                    $tile(t, &mut |r, ch, sums: $sums| e.apply(r, ch, sums), $madd);
                                    true
                                },
                            )
                        };
                    }
                    super::epilogue_kinds!(job.act, out, row_as)
                };
            }

            /// # Safety
            /// The CPU has the features named, the tile's reads are in bounds, and the
            /// epilogue's contract holds for each of the tile's pixels and channels.
            #[inline]
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $into(t: &Tile, epilogue: &impl TileEpilogue) {
                // SAFETY: the caller's contract (and the epilogue's own).
                unsafe { $tile(t, &mut |r, ch, sums: $sums| epilogue.apply(r, ch, sums), $madd) }
            }

            /// # Safety
            /// The CPU has the features named, and the tile's reads are in bounds.
            #[inline]
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $dot(t: &Tile, out: &mut Sums) {
                // SAFETY: the caller's contract: out holds 2 x NR i32 per pixel.
                unsafe {
                    $tile(
                        t,
                        &mut |r, ch, sums: $sums| sums.store_sums(out[r].as_mut_ptr().add(ch)),
                        $madd,
                    )
                }
            }
        };
    }

    int8_path!(
        row_avx2,
        dot_avx2,
        into_avx2,
        "avx2,fma",
        Isa::Avx2,
        tile256,
        |acc, a, w| { _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(a, w), _mm256_set1_epi16(1))) },
        __m256i
    );
    int8_path!(
        row_avx_vnni,
        dot_avx_vnni,
        into_avx_vnni,
        "avx2,fma,avxvnni",
        Isa::AvxVnni,
        tile256,
        |acc, a, w| { _mm256_dpbusd_avx_epi32(acc, a, w) },
        __m256i
    );
    int8_path!(
        row_avx512_bw,
        dot_avx512_bw,
        into_avx512_bw,
        "avx512f,avx512bw",
        Isa::Avx512Bw,
        tile_lanes16::<__m512i>,
        |acc, a, w| { _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_maddubs_epi16(a, w), _mm512_set1_epi16(1))) },
        __m512i
    );
    int8_path!(
        row_avx512_vnni,
        dot_avx512_vnni,
        into_avx512_vnni,
        "avx512f,avx512bw,avx512vnni",
        Isa::Avx512Vnni,
        tile_lanes16::<__m512i>,
        |acc, a, w| { _mm512_dpbusd_epi32(acc, a, w) },
        __m512i
    );

    /// # Safety
    /// The CPU runs `madd`'s instructions, and the tile's reads are in bounds.
    #[inline(always)]
    unsafe fn tile256(
        t: &Tile,
        fin: &mut impl FnMut(usize, usize, __m256i),
        madd: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
    ) {
        debug_assert!(
            t.rows <= 4 && t.blocks == 1,
            "256-bit int8 tiles of at most 4 pixels, one block"
        );
        // SAFETY: the caller's contract.
        unsafe {
            match t.rows {
                4 => tile256_rows::<4>(t, fin, &madd),
                3 => tile256_rows::<3>(t, fin, &madd),
                2 => tile256_rows::<2>(t, fin, &madd),
                _ => tile256_rows::<1>(t, fin, &madd),
            }
        }
    }

    /// R pixels, each the two halves of the block (8 channels a vector).
    ///
    /// # Safety
    /// As [`tile256`].
    #[inline(always)]
    unsafe fn tile256_rows<const R: usize>(
        t: &Tile,
        fin: &mut impl FnMut(usize, usize, __m256i),
        madd: &impl Fn(__m256i, __m256i, __m256i) -> __m256i,
    ) {
        // SAFETY: the caller's contract: the CPU has AVX2.
        let mut acc = [[unsafe { _mm256_setzero_si256() }; 2]; R];
        let a = t.a.as_ptr();
        for tap in t.taps {
            // SAFETY: every read of the loop lies within the bounds run_row (or dot_tile) checked.
            unsafe {
                let base = a.add(tap.input);
                let mut w = t.weights.as_ptr().add(tap.weights);
                for g in 0..t.groups {
                    let w0 = _mm256_loadu_si256(w.cast());
                    let w1 = _mm256_loadu_si256(w.add(32).cast());
                    w = w.add(64);
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let a4 = (base.add(r * t.row_step + g * 4) as *const i32).read_unaligned();
                        let av = _mm256_set1_epi32(a4);
                        acc[0] = madd(acc[0], av, w0);
                        acc[1] = madd(acc[1], av, w1);
                    }
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            fin(r, 0, acc[0]);
            fin(r, 8, acc[1]);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::quant::lanes::Emulated;

    /// `n` pseudo-random bytes from `seed`.
    pub(crate) fn bytes(n: usize, seed: u64) -> Vec<u8> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 56) as u8
            })
            .collect()
    }

    /// Every row count, taps at irregular offsets, extreme values (255 x ±63, where a
    /// saturating s16 pair would show): every path this CPU runs equals the integer definition.
    #[test]
    fn tiles_equal_the_integer_definition() {
        crate::quant::tests::log_cpu();
        let paths = Isa::available();
        // Odd and even group counts: the 512-bit tiles take groups two at a time.
        // Taps as packed (their weights back to back), and a subset of six packed ones (the
        // taps of a kernel with some in the padding), whose weights are not.
        for (groups, inputs, packed_as) in [
            (7, vec![0usize, 5, 40, 93], vec![0usize, 1, 2, 3]),
            (8, vec![0, 3, 44, 90], vec![0, 1, 2, 3]),
            (1, vec![0, 4, 8, 12], vec![0, 1, 2, 3]),
            (3, vec![7, 0, 61], vec![5, 1, 2]),
        ] {
            let taps: Vec<Tap> = inputs
                .iter()
                .zip(&packed_as)
                .map(|(&input, &i)| Tap {
                    input,
                    weights: i * groups * NR * 4,
                })
                .collect();
            let packed_taps = packed_as.iter().max().unwrap() + 1;
            tiles_on_paths(&paths, groups, &taps, packed_taps);
        }
    }

    /// One block and two (where a path pairs them, and on the emulated lanes).
    fn tiles_on_paths(paths: &[Isa], groups: usize, taps: &[Tap], packed_taps: usize) {
        let q: Vec<i8> = bytes(2 * NR * packed_taps * groups * 4, 3)
            .into_iter()
            .map(|b| (b as i32 % 127 - 63) as i8)
            .collect();
        let packed = PackedWeights::new(&q, 2 * NR, packed_taps, groups * 4);
        for (a, label) in [(bytes(400, 11), "random"), (vec![255u8; 400], "all 255")] {
            for w in [
                packed.data.clone(),
                vec![63i8; packed.data.len()],
                vec![-63i8; packed.data.len()],
            ] {
                for (rows, blocks) in (1..=MR).flat_map(|r| [(r, 1), (r, 2)]) {
                    let tile = Tile {
                        a: &a,
                        row_step: 9,
                        rows,
                        taps,
                        weights: &w,
                        groups,
                        blocks,
                        block_len: packed.block_len,
                    };
                    let lanes = blocks * NR;
                    let mut want = [[0; 2 * NR]; MR];
                    dot_tile_scalar(&tile, &mut want);
                    let runs = |isa: &&Isa| rows <= isa.tile_rows() && (blocks == 1 || isa.pairs_blocks());
                    for &isa in paths.iter().filter(runs) {
                        let mut got = [[0; 2 * NR]; MR];
                        dot_tile(isa, &tile, &mut got);
                        let (got, want) = (&got[..rows], &want[..rows]);
                        for (g, w) in got.iter().zip(want) {
                            assert_eq!(g[..lanes], w[..lanes], "{isa:?}: {label}, {rows} rows, {blocks} blocks");
                        }
                    }
                    // The AVX-512 tiles' loops on any CPU, over emulated lanes.
                    let mut got = [[0; 2 * NR]; MR];
                    // SAFETY: the emulation runs anywhere; the tile's reads are in bounds.
                    unsafe {
                        tile_lanes16::<Emulated>(
                            &tile,
                            &mut |r, ch, sums: Emulated| sums.store(got[r].as_mut_ptr().add(ch)),
                            Emulated::dpbusd,
                        )
                    };
                    for (g, w) in got[..rows].iter().zip(&want[..rows]) {
                        assert_eq!(
                            g[..lanes],
                            w[..lanes],
                            "emulated 512-bit: {label}, {rows} rows, {blocks} blocks"
                        );
                    }
                }
            }
        }
    }

    /// The epilogue on the registers (the vector paths' tiles whose channels all lie inside
    /// the output) writes the bits and bytes the scalar epilogue through [`Sums`] writes: rows
    /// of whole tiles and a part tile, channel counts whose last block is whole (16, 48: a pair
    /// and a single block on the 512-bit paths) and part (40, which falls back), f32 and codes,
    /// every activation, values past the ends of the codes' range, on every path the CPU runs.
    #[test]
    fn register_epilogue_equals_the_scalar_one() {
        crate::quant::tests::log_cpu();
        let (cin, ow) = (24, 11);
        let groups = cin / 4;
        let input = bytes(ow * cin, 5);
        let taps = [Tap { input: 0, weights: 0 }];
        for cout in [16, 48, 40] {
            let q: Vec<i8> = bytes(cout * cin, 9)
                .into_iter()
                .map(|b| (b as i32 % 127 - 63) as i8)
                .collect();
            let weights = PackedWeights::new(&q, cout, 1, cin);
            let offset: Vec<i32> = (0..cout as i32).map(|c| c * 37 - 500).collect();
            let multiplier: Vec<f32> = (0..cout).map(|c| 1e-4 * (1 + c % 7) as f32).collect();
            let bias: Vec<f32> = (0..cout).map(|c| (c as f32 - 20.0) * 0.05).collect();
            for (act, isa) in [Act::None, Act::Relu, Act::Relu6]
                .into_iter()
                .flat_map(|act| Isa::available().into_iter().map(move |isa| (act, isa)))
            {
                let job = RowJob {
                    a: &input,
                    pixel_step: cin,
                    ow,
                    taps: &taps,
                    groups,
                    weights: &weights,
                    blocks: 0..cout.div_ceil(NR),
                    cout,
                    offset: &offset,
                    multiplier: &multiplier,
                    bias: &bias,
                    act,
                };
                let case = format!("{cout} channels, {act:?}, {isa:?}");
                let (mut got, mut want) = (vec![0.0f32; ow * cout], vec![0.0f32; ow * cout]);
                let f32_out = |v: &mut Vec<f32>| RowOut::F32 {
                    ptr: v.as_mut_ptr(),
                    pixel: cout,
                };
                // SAFETY: both destinations hold the row's ow x cout values.
                unsafe {
                    run_row_on(isa, &job, f32_out(&mut got));
                    row_body(
                        &job,
                        f32_out(&mut want),
                        (Isa::Portable, dot_tile_scalar),
                        quantize_scalar,
                        |_, _| false,
                    );
                }
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{case}: f32");
                let quant = ActQuant::from_range(-0.5, 0.75);
                let (mut got, mut want) = (vec![0u8; ow * cout], vec![0u8; ow * cout]);
                let codes_out = |v: &mut Vec<u8>| RowOut::Codes {
                    ptr: v.as_mut_ptr(),
                    pixel: cout,
                    quant,
                };
                // SAFETY: as above, in bytes.
                unsafe {
                    run_row_on(isa, &job, codes_out(&mut got));
                    row_body(
                        &job,
                        codes_out(&mut want),
                        (Isa::Portable, dot_tile_scalar),
                        quantize_scalar,
                        |_, _| false,
                    );
                }
                assert_eq!(got, want, "{case}: codes");
                // Values past the range's top, and (without an activation) past its bottom.
                assert!(
                    want.contains(&255) && (!matches!(act, Act::None) || want.contains(&0)),
                    "{case}: the ends of the range"
                );
            }
        }
    }

    /// Merged or not, the taps read the same bytes in the order the packed weights hold them:
    /// tap-major, then group.
    #[test]
    fn merged_taps_read_what_the_weights_expect() {
        for (k, d, wp, c4) in [(3, 1, 11, 16), (7, 1, 20, 4), (1, 1, 5, 8), (3, 2, 11, 8)] {
            let taps = Taps::new(k, d, wp, c4);
            let read: Vec<usize> = taps
                .taps
                .iter()
                .flat_map(|t| (0..taps.groups).map(move |g| t.input + g * 4))
                .collect();
            let want: Vec<usize> = (0..k * k)
                .flat_map(|t| (0..c4 / 4).map(move |g| ((t / k) * d * wp + (t % k) * d) * c4 + g * 4))
                .collect();
            assert_eq!(read, want, "k{k} d{d}");
            let merged = d == 1;
            assert_eq!(taps.taps.len(), if merged { k } else { k * k }, "k{k} d{d}");
            // Each tap's weights follow the previous tap's.
            for (i, t) in taps.taps.iter().enumerate() {
                assert_eq!(t.weights, i * taps.groups * NR * 4, "k{k} d{d}");
            }
        }
    }

    /// A subset keeps the taps of the rows and columns asked for, with their own inputs and
    /// weights, and names the kernel positions they cover (a merged tap: its whole row).
    #[test]
    fn tap_subsets_keep_the_rows_and_columns_asked_for() {
        let dilated = Taps::new(3, 2, 11, 8);
        let (taps, positions) = dilated.subset(0b110, 0b011);
        assert_eq!(positions, vec![3, 4, 6, 7]);
        let want: Vec<Tap> = positions.iter().map(|&p| dilated.taps[p]).collect();
        assert_eq!(taps, want);
        assert_eq!(dilated.subset(0b111, 0b111).0, dilated.taps);
        assert!(dilated.subset(0, 0b111).0.is_empty());
        let merged = Taps::new(7, 1, 20, 4);
        let (taps, positions) = merged.subset(0b1111000, 0b1111111);
        assert_eq!(taps, merged.taps[3..].to_vec());
        assert_eq!(positions, (21..49).collect::<Vec<_>>());
    }

    #[test]
    fn packing_places_each_weight_once() {
        // 18 channels (two blocks, the second partial), 2 taps, 5 inputs (two groups).
        let (cout, taps, cin) = (18, 2, 5);
        let q: Vec<i8> = (0..cout * taps * cin).map(|i| (i % 120) as i8 - 60).collect();
        let p = PackedWeights::new(&q, cout, taps, cin);
        assert_eq!((p.groups, p.block_len), (2, 2 * 2 * NR * 4));
        for co in 0..cout {
            for t in 0..taps {
                for ci in 0..cin {
                    let at = (co / NR) * p.block_len + ((t * 2 + ci / 4) * NR + co % NR) * 4 + ci % 4;
                    assert_eq!(p.data[at], q[(co * taps + t) * cin + ci]);
                }
            }
        }
        let nonzero = p.data.iter().filter(|&&v| v != 0).count();
        assert_eq!(nonzero, q.iter().filter(|&&v| v != 0).count());
    }
}
