//! Winograd minimal filtering F(m x m, 3 x 3) (Lavin & Gray, 2016) for stride-1 3x3
//! convolutions, dilated ones included: a dilated convolution is an ordinary one on each of the
//! d x d interleaved sub-grids of the map, so a tile's taps are simply `d` pixels apart.
//!
//! Per block of output tiles: the input transform `V = Bᵀ d B` (tile by tile, channels in
//! vector-wide runs), one GEMM per transform point, `M_ξν = V_ξν · U_ξν` with `U = G g Gᵀ`
//! computed once at compile time, and the output transform `Y = Aᵀ M A` fused with the bias and
//! the activation. F(4x4) needs 36 multiplies per 16 outputs instead of 144 (4x fewer), F(2x2)
//! 16 per 4 instead of 36 (2.25x fewer); their weights take 36/9 = 4x and 16/9 = 1.78x the
//! memory of the plain ones.

// The transforms index several small arrays by the same (point, channel) pair; index loops keep
// that visible, and the vectoriser handles them.
#![allow(clippy::needless_range_loop)]

use crate::conv::{Act, PanelView, Panels, packs_panels};
use crate::tensor::{Feat, SendPtr};

/// Output tile side: 2 (α = 4 input points) or 4 (α = 6).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tile {
    F2,
    F4,
}

impl Tile {
    pub fn m(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
        }
    }

    pub fn alpha(self) -> usize {
        self.m() + 2
    }

    /// G (α x 3): the kernel transform's rows.
    fn g(self) -> &'static [[f64; 3]] {
        const F2: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
        const F4: [[f64; 3]; 6] = [
            [1.0 / 4.0, 0.0, 0.0],
            [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
            [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
            [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
            [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
            [0.0, 0.0, 1.0],
        ];
        match self {
            Tile::F2 => &F2,
            Tile::F4 => &F4,
        }
    }
}

/// `Bᵀ d` along one axis (F(2,3)).
#[inline(always)]
fn bt4(d: [f32; 4]) -> [f32; 4] {
    [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]]
}

/// `Aᵀ m` along one axis (F(2,3)).
#[inline(always)]
fn at4(m: [f32; 4]) -> [f32; 2] {
    [m[0] + m[1] + m[2], m[1] - m[2] - m[3]]
}

/// `Bᵀ d` along one axis (F(4,3)).
#[inline(always)]
fn bt6(d: [f32; 6]) -> [f32; 6] {
    let (a, b) = (d[4] - 4.0 * d[2], d[3] - 4.0 * d[1]);
    let (c, e) = (d[4] - d[2], 2.0 * (d[3] - d[1]));
    [
        4.0 * d[0] - 5.0 * d[2] + d[4],
        a + b,
        a - b,
        c + e,
        c - e,
        4.0 * d[1] - 5.0 * d[3] + d[5],
    ]
}

/// `Aᵀ m` along one axis (F(4,3)).
#[inline(always)]
fn at6(m: [f32; 6]) -> [f32; 4] {
    let (s12, d12) = (m[1] + m[2], m[1] - m[2]);
    let (s34, d34) = (m[3] + m[4], m[3] - m[4]);
    [
        m[0] + s12 + s34,
        d12 + 2.0 * d34,
        s12 + 4.0 * s34,
        d12 + 8.0 * d34 + m[5],
    ]
}

/// Layers whose transformed weights take at most this many values (F(4x4) at 128 x 128
/// channels: 2.4 MB) run tile blocks per thread ([`Winograd::forward`]).
const NARROW_WEIGHTS: usize = 36 * 128 * 128;

/// Channels per inner block: one AVX-512 vector (the loops over it vectorise).
const CB: usize = 16;

/// A 3x3 convolution's weights in the Winograd domain.
#[derive(Clone, Debug)]
pub struct Winograd {
    pub tile: Tile,
    cin: usize,
    cout: usize,
    /// `[ξ·α + ν][cin][cout]`: the right-hand side of the GEMM of each transform point, each
    /// point's cin x cout block in the panel layout ([`Panels::index`]) where `packed`.
    u: Vec<f32>,
    /// Whether this CPU runs the fused GEMM kernel, which then reads each point's block as
    /// panels without packing it again on every call.
    packed: bool,
}

/// Where one tile sits: image, and the output position of its first element.
#[derive(Clone, Copy)]
pub(crate) struct TileAt {
    pub(crate) b: usize,
    pub(crate) oy: usize,
    pub(crate) ox: usize,
}

/// The origins of the `m x m` tiles covering an `oh x ow` output at dilation `d`: per sub-grid
/// phase, tiles of m x m sub-grid points.
pub(crate) fn tile_origins(n: usize, (oh, ow): (usize, usize), d: usize, m: usize) -> Vec<TileAt> {
    let starts = |len: usize| -> Vec<usize> {
        (0..d.min(len))
            .flat_map(|phase| {
                let points = (len - phase).div_ceil(d);
                (0..points.div_ceil(m)).map(move |t| phase + d * m * t)
            })
            .collect()
    };
    let (ys, xs) = (starts(oh), starts(ow));
    let mut out = Vec::with_capacity(n * ys.len() * xs.len());
    for b in 0..n {
        for &oy in &ys {
            for &ox in &xs {
                out.push(TileAt { b, oy, ox });
            }
        }
    }
    out
}

impl Winograd {
    /// From weights packed `[tap][cin][cout]` (tap = ky·3 + kx), BatchNorm already folded.
    pub fn new(weight: &[f32], cin: usize, cout: usize, tile: Tile) -> Self {
        assert_eq!(weight.len(), 9 * cin * cout, "3x3 weights");
        let (a, g) = (tile.alpha(), tile.g());
        let packed = packs_panels(cout);
        let mut u = vec![0.0f32; a * a * cin * cout];
        // U[p][i] for weight element i = ci·cout + co, at its place in either layout.
        crate::pool::chunks_mut(&mut u, cin * cout, |p, dst| {
            let (xi, nu) = (p / a, p % a);
            for i in 0..cin * cout {
                let mut s = 0.0f64;
                for ky in 0..3 {
                    for kx in 0..3 {
                        s += g[xi][ky] * g[nu][kx] * weight[(ky * 3 + kx) * cin * cout + i] as f64;
                    }
                }
                let at = if packed {
                    Panels::index(cin, cout, i / cout, i % cout)
                } else {
                    i
                };
                dst[at] = s as f32;
            }
        });
        Self {
            tile,
            cin,
            cout,
            u,
            packed,
        }
    }

    /// The convolution (stride 1, dilation `d`, padding `pad`) with `bias` and `act` applied.
    pub fn forward(&self, x: &Feat, d: usize, pad: usize, bias: &[f32], act: Act) -> Feat {
        assert_eq!(x.c, self.cin, "winograd input channels");
        let (oh, ow) = (x.h + 2 * pad - 2 * d, x.w + 2 * pad - 2 * d);
        let tiles = tile_origins(x.n, (oh, ow), d, self.tile.m());
        let (a, cin, cout) = (self.tile.alpha(), self.cin, self.cout);
        let points = a * a;
        let mut out: Vec<f32> = Vec::with_capacity(x.n * oh * ow * cout);
        let out_ptr = SendPtr(out.as_mut_ptr());
        let hw = (oh, ow);
        if points * cin * cout <= NARROW_WEIGHTS {
            // Narrow layers: each thread takes small blocks of tiles through all three steps,
            // so V, M and the transformed weights stay in its L2 cache.
            let block = ((1usize << 18) / (points * (cin + cout))).max(8);
            crate::pool::for_each_init(
                tiles.len().div_ceil(block),
                || (vec![0.0f32; block * points * cin], vec![0.0f32; block * points * cout]),
                |(v, mm), i| {
                    let chunk = &tiles[i * block..((i + 1) * block).min(tiles.len())];
                    let (v, mm) = (
                        &mut v[..chunk.len() * points * cin],
                        &mut mm[..chunk.len() * points * cout],
                    );
                    for (dst, at) in v.chunks_exact_mut(points * cin).zip(chunk) {
                        self.input_tile(x, *at, d, pad, dst);
                    }
                    for p in 0..points {
                        // SAFETY: this thread's own buffers, sized for chunk.len() tiles.
                        unsafe { self.point_gemm(chunk.len(), p, v.as_ptr(), mm.as_mut_ptr()) };
                    }
                    let o = &out_ptr;
                    for (src, at) in mm.chunks_exact(points * cout).zip(chunk) {
                        self.output_tile(src, *at, d, hw, bias, act, o.0);
                    }
                },
            );
        } else {
            // Wide layers: large blocks, each step parallel on its own, the GEMMs split by
            // transform point (so each point's weights are read once per block).
            let block = ((1usize << 21) / (points * cin.max(cout))).max(16);
            // Equal blocks: 352 tiles at 256 per block left a last GEMM of 96 rows.
            let block = tiles.len().div_ceil(tiles.len().div_ceil(block).max(1)).max(1);
            let mut v = vec![0.0f32; block.min(tiles.len()) * points * cin];
            let mut mm = vec![0.0f32; block.min(tiles.len()) * points * cout];
            for chunk in tiles.chunks(block) {
                let t = chunk.len();
                let v = &mut v[..t * points * cin];
                let mm = &mut mm[..t * points * cout];
                crate::profile::timed(
                    || format!("  winograd input transform c{cin}"),
                    || crate::pool::chunks_mut(v, points * cin, |i, dst| self.input_tile(x, chunk[i], d, pad, dst)),
                );
                let (vp, mp) = (SendPtr(v.as_mut_ptr()), SendPtr(mm.as_mut_ptr()));
                crate::profile::timed(
                    || format!("  winograd GEMMs c{cin}"),
                    || {
                        crate::pool::for_each(points, |p| {
                            let (vp, mp) = (&vp, &mp);
                            // SAFETY: point p reads the p-th cin-run of every tile's V and
                            // writes the p-th cout-run of every tile's M: the tasks touch
                            // disjoint elements.
                            unsafe { self.point_gemm(t, p, vp.0, mp.0) };
                        })
                    },
                );
                crate::profile::timed(
                    || format!("  winograd output transform c{cin}"),
                    || {
                        crate::pool::for_each(t, |i| {
                            let o = &out_ptr;
                            let src = &mm[i * points * cout..(i + 1) * points * cout];
                            self.output_tile(src, chunk[i], d, hw, bias, act, o.0);
                        })
                    },
                );
            }
        }
        // SAFETY: the tiles cover every output pixel (`tiles`), and each pixel's cout values
        // were written by the output transform of exactly one tile.
        unsafe { out.set_len(x.n * oh * ow * cout) };
        Feat::new(x.n, oh, ow, cout, out)
    }

    /// `M_p = V_p · U_p` for transform point `p` over `t` tiles.
    ///
    /// # Safety
    /// `v` and `m` hold t tiles of points·cin and points·cout values, and nothing else accesses
    /// the p-th runs of `m` during the call.
    unsafe fn point_gemm(&self, t: usize, p: usize, v: *const f32, m: *mut f32) {
        let points = self.tile.alpha() * self.tile.alpha();
        let (cin, cout) = (self.cin, self.cout);
        if self.packed {
            let u = PanelView::new(&self.u[p * cin * cout..(p + 1) * cin * cout], cin, cout);
            // SAFETY: the caller's contract: t rows of cin (of cout) values, points·cin (points·cout)
            // apart, from the p-th run on.
            unsafe {
                crate::conv::gemm_panels_strided((v.add(p * cin), t, points * cin), u, (m.add(p * cout), points * cout))
            };
            return;
        }
        // SAFETY: the caller's contract; U holds points cin x cout matrices.
        unsafe {
            crate::conv::gemm_strided(
                (t, cout, cin),
                (m.add(p * cout), points * cout, false),
                (v.add(p * cin), points * cin),
                (self.u.as_ptr().add(p * cin * cout), cout),
                false,
            );
        }
    }

    fn input_tile(&self, x: &Feat, at: TileAt, d: usize, pad: usize, dst: &mut [f32]) {
        match self.tile {
            Tile::F2 => input_tile_f2(x, at, d, pad, dst),
            Tile::F4 => input_tile_f4(x, at, d, pad, dst),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn output_tile(
        &self,
        src: &[f32],
        at: TileAt,
        d: usize,
        hw: (usize, usize),
        bias: &[f32],
        act: Act,
        out: *mut f32,
    ) {
        match self.tile {
            Tile::F2 => output_tile_f2(src, at, d, hw, bias, act, SendPtr(out)),
            Tile::F4 => output_tile_f4(src, at, d, hw, bias, act, SendPtr(out)),
        }
    }
}

crate::simd::multiversion! {
    fn input_tile_f2(x: &Feat, at: TileAt, d: usize, pad: usize, dst: &mut [f32]) {
        input_tile::<4>(x, at, d, pad, dst, bt4)
    }
}

crate::simd::multiversion! {
    fn input_tile_f4(x: &Feat, at: TileAt, d: usize, pad: usize, dst: &mut [f32]) {
        input_tile::<6>(x, at, d, pad, dst, bt6)
    }
}

crate::simd::multiversion! {
    fn output_tile_f2(src: &[f32], at: TileAt, d: usize, hw: (usize, usize), bias: &[f32], act: Act, out: SendPtr) {
        output_tile::<4, 2>(src, at, d, hw, bias, act, out.0, at4)
    }
}

crate::simd::multiversion! {
    fn output_tile_f4(src: &[f32], at: TileAt, d: usize, hw: (usize, usize), bias: &[f32], act: Act, out: SendPtr) {
        output_tile::<6, 4>(src, at, d, hw, bias, act, out.0, at6)
    }
}

/// The first `cb` values of `src` into `lane`, the rest zero. A whole vector is a fixed-size
/// copy, one load; a run of `cb` values would compile to a `memcpy` call.
#[inline(always)]
fn load_lanes(lane: &mut [f32; CB], src: &[f32], cb: usize) {
    if cb == CB {
        *lane = src[..CB].try_into().expect("16 lanes");
    } else {
        lane[..cb].copy_from_slice(&src[..cb]);
        lane[cb..].fill(0.0);
    }
}

/// The first `cb` lanes into `dst` (see [`load_lanes`]).
#[inline(always)]
fn store_lanes(dst: &mut [f32], lane: &[f32; CB], cb: usize) {
    if cb == CB {
        dst[..CB].copy_from_slice(lane);
    } else {
        dst[..cb].copy_from_slice(&lane[..cb]);
    }
}

/// `V = Bᵀ d B` of one tile, written `[ξ·α + ν][cin]`.
#[inline(always)]
fn input_tile<const A: usize>(
    x: &Feat,
    at: TileAt,
    d: usize,
    pad: usize,
    dst: &mut [f32],
    bt: impl Fn([f32; A]) -> [f32; A] + Copy,
) {
    let c = x.c;
    let coord = |o: usize, i: usize, len: usize| -> Option<usize> {
        let v = (o + d * i) as isize - pad as isize;
        (v >= 0 && (v as usize) < len).then_some(v as usize)
    };
    let rows: [Option<usize>; A] = std::array::from_fn(|i| coord(at.oy, i, x.h));
    let cols: [Option<usize>; A] = std::array::from_fn(|j| coord(at.ox, j, x.w));
    let mut t = [[[0.0f32; CB]; A]; A];
    for c0 in (0..c).step_by(CB) {
        let cb = CB.min(c - c0);
        for (i, r) in rows.iter().enumerate() {
            for (j, col) in cols.iter().enumerate() {
                let lane = &mut t[i][j];
                match (r, col) {
                    (Some(r), Some(col)) => {
                        let s = ((at.b * x.h + r) * x.w + col) * c + c0;
                        load_lanes(lane, &x.data[s..], cb);
                    }
                    _ => lane.fill(0.0),
                }
            }
        }
        // Along the width, then along the height.
        for row in t.iter_mut() {
            for ch in 0..CB {
                let v = bt(std::array::from_fn(|j| row[j][ch]));
                for j in 0..A {
                    row[j][ch] = v[j];
                }
            }
        }
        for j in 0..A {
            for ch in 0..CB {
                let v = bt(std::array::from_fn(|i| t[i][j][ch]));
                for i in 0..A {
                    t[i][j][ch] = v[i];
                }
            }
        }
        for i in 0..A {
            for j in 0..A {
                let o = (i * A + j) * c + c0;
                store_lanes(&mut dst[o..], &t[i][j], cb);
            }
        }
    }
}

/// `Y = Aᵀ M A` of one tile plus bias and activation, stored where the tile's outputs lie in
/// the map (those past its edge are dropped).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn output_tile<const A: usize, const M: usize>(
    src: &[f32],
    at: TileAt,
    d: usize,
    (oh, ow): (usize, usize),
    bias: &[f32],
    act: Act,
    out: *mut f32,
    atr: impl Fn([f32; A]) -> [f32; M] + Copy,
) {
    let c = bias.len();
    let mut t = [[[0.0f32; CB]; A]; A];
    let mut y = [[[0.0f32; CB]; M]; A];
    let mut z = [[[0.0f32; CB]; M]; M];
    for c0 in (0..c).step_by(CB) {
        let cb = CB.min(c - c0);
        for i in 0..A {
            for j in 0..A {
                let s = (i * A + j) * c + c0;
                load_lanes(&mut t[i][j], &src[s..], cb);
            }
        }
        for i in 0..A {
            for ch in 0..CB {
                let v = atr(std::array::from_fn(|j| t[i][j][ch]));
                for j in 0..M {
                    y[i][j][ch] = v[j];
                }
            }
        }
        for j in 0..M {
            for ch in 0..CB {
                let v = atr(std::array::from_fn(|i| y[i][j][ch]));
                for i in 0..M {
                    z[i][j][ch] = v[i];
                }
            }
        }
        for (i, zr) in z.iter().enumerate() {
            let oy = at.oy + d * i;
            if oy >= oh {
                break;
            }
            for (j, zv) in zr.iter().enumerate() {
                let ox = at.ox + d * j;
                if ox >= ow {
                    break;
                }
                let base = ((at.b * oh + oy) * ow + ox) * c + c0;
                for ch in 0..cb {
                    let v = act.apply(zv[ch] + bias[c0 + ch]);
                    // SAFETY: (b, oy, ox) is inside the output (checked above), and this tile
                    // is the only one holding this pixel (see `Winograd::forward`).
                    unsafe { out.add(base + ch).write(v) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{conv3x3, direct_f64, lcg};

    /// Winograd against the im2col path of the same convolution, per tile size, dilation and
    /// padding, on maps whose sides are not multiples of the tile (so tiles overhang).
    #[test]
    fn matches_im2col_per_dilation_padding_and_tile() {
        for &(cin, cout, h, w, d, pad, act) in &[
            (32, 48, 13, 11, 1, 1, Act::Relu),
            (40, 32, 9, 17, 2, 2, Act::None),
            (32, 32, 21, 10, 3, 3, Act::Relu6),
            (48, 40, 12, 12, 1, 0, Act::None),
            (33, 35, 7, 6, 2, 1, Act::Relu),
            // Wide enough for the point-parallel path (the ones above run per-thread blocks).
            (136, 144, 9, 7, 2, 2, Act::Relu),
        ] {
            let (mut plain, w_oihw, bias) = conv3x3((cin, cout), (d, pad), act, (7 + cin as u64, 3));
            plain.winograd = None;
            let x = Feat {
                n: 2,
                h,
                w,
                c: cin,
                data: lcg(2 * h * w * cin, 11),
            };
            let want = plain.forward(&x);
            let exact = direct_f64(&x, (&w_oihw, &bias), (cout, 3), (1, d, pad), act);
            let c = memseg_nn::compare::agreement(&want.data, &exact);
            assert!(c.relative < 1e-6, "im2col: {c:?}");
            for tile in [Tile::F2, Tile::F4] {
                let wino = Winograd::new(&plain.dense_weight(), cin, cout, tile);
                let got = wino.forward(&x, d, pad, &plain.bias, act);
                assert_eq!((got.n, got.h, got.w, got.c), (want.n, want.h, want.w, want.c));
                let c = memseg_nn::compare::agreement(&got.data, &exact);
                eprintln!("{tile:?} cin {cin} cout {cout} {h}x{w} d{d}: {c:?}");
                // F(4x4)'s transforms multiply by up to 8 and 1/24, so its rounding error is
                // several times F(2x2)'s (measured: up to 2.2e-6 against 3.8e-7).
                let tol = if tile == Tile::F4 { 4e-6 } else { 1e-6 };
                assert!(
                    c.relative < tol,
                    "{tile:?} cin {cin} cout {cout} {h}x{w} d{d} pad {pad}: {c:?}"
                );
            }
        }
    }

    #[test]
    fn tiles_cover_each_sub_grid() {
        assert_eq!(tile_origins(2, (8, 8), 1, 4).len(), 2 * 4);
        // 43 rows at dilation 2: phases of 22 and 21 points, 6 tiles of 4 each; 32 columns:
        // phases of 16, 4 tiles each.
        assert_eq!(tile_origins(1, (43, 32), 2, 4).len(), 12 * 8);
        // A map shorter than the dilation: one tile per phase.
        assert_eq!(tile_origins(1, (3, 2), 6, 4).len(), 3 * 2);
    }
}
