//! Feature maps in NHWC order: the channels of one pixel are contiguous, so 1x1 convolutions are
//! plain matrix products, im2col copies runs of channels, and per-channel epilogues vectorise.

#[derive(Clone, Debug, PartialEq)]
pub struct Feat {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

/// A raw pointer into one output buffer, handed to parallel tasks that each write their own
/// disjoint part of it (see the call sites).
pub(crate) struct SendPtr<T = f32>(pub(crate) *mut T);
// SAFETY: used only to hand disjoint parts of one buffer to parallel tasks.
unsafe impl<T> Send for SendPtr<T> {}
// SAFETY: as for Send: every task writes only its own part.
unsafe impl<T> Sync for SendPtr<T> {}

impl Feat {
    /// An `n x h x w x c` map over `data`.
    pub fn new(n: usize, h: usize, w: usize, c: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), n * h * w * c, "feature map size");
        Self { n, h, w, c, data }
    }

    pub fn zeros(n: usize, h: usize, w: usize, c: usize) -> Self {
        Self {
            n,
            h,
            w,
            c,
            data: vec![0.0; n * h * w * c],
        }
    }

    /// Number of pixels (rows of the N*H*W x C matrix).
    pub fn pixels(&self) -> usize {
        self.n * self.h * self.w
    }

    /// From NCHW values (Burn's and PyTorch's layout).
    pub fn from_nchw(n: usize, c: usize, h: usize, w: usize, src: &[f32]) -> Self {
        assert_eq!(src.len(), n * c * h * w, "NCHW buffer size");
        let mut data = vec![0.0; src.len()];
        for b in 0..n {
            for ch in 0..c {
                let plane = &src[(b * c + ch) * h * w..(b * c + ch + 1) * h * w];
                for (p, &v) in plane.iter().enumerate() {
                    data[(b * h * w + p) * c + ch] = v;
                }
            }
        }
        Self { n, h, w, c, data }
    }

    /// To NCHW values.
    pub fn to_nchw(&self) -> Vec<f32> {
        let (hw, c) = (self.h * self.w, self.c);
        let mut out = vec![0.0; self.data.len()];
        for b in 0..self.n {
            for p in 0..hw {
                let px = &self.data[(b * hw + p) * c..(b * hw + p + 1) * c];
                for (ch, &v) in px.iter().enumerate() {
                    out[(b * c + ch) * hw + p] = v;
                }
            }
        }
        out
    }

    /// Channel concatenation of maps of one size.
    pub fn concat(parts: &[&Feat]) -> Feat {
        let first = parts[0];
        let c: usize = parts.iter().map(|p| p.c).sum();
        let mut out = Feat::zeros(first.n, first.h, first.w, c);
        for px in 0..first.pixels() {
            let mut off = 0;
            for p in parts {
                assert_eq!(
                    (p.n, p.h, p.w),
                    (first.n, first.h, first.w),
                    "concat of maps of different sizes"
                );
                out.data[px * c + off..px * c + off + p.c].copy_from_slice(&p.data[px * p.c..(px + 1) * p.c]);
                off += p.c;
            }
        }
        out
    }

    /// The map with `p` zero pixels added on each side of every image.
    pub fn padded(&self, p: usize) -> Feat {
        let (h, w, c) = (self.h + 2 * p, self.w + 2 * p, self.c);
        let mut out = Feat::zeros(self.n, h, w, c);
        let row = self.w * c;
        // One output row per task: a copied image row between zero margins, or zeros.
        crate::pool::chunks_mut(&mut out.data, w * c, |r, dst| {
            let (b, y) = (r / h, r % h);
            if (p..p + self.h).contains(&y) {
                let src = ((b * self.h + y - p) * self.w) * c;
                dst[p * c..p * c + row].copy_from_slice(&self.data[src..src + row]);
            }
        });
        out
    }

    /// Element-wise `self += other`.
    pub fn add_assign(&mut self, other: &Feat) {
        assert_eq!(self.data.len(), other.data.len(), "add of maps of different sizes");
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
    }

    pub fn relu(&mut self) {
        for v in &mut self.data {
            *v = v.max(0.0);
        }
    }
}
