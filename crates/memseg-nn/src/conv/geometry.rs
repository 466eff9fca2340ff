//! The shape arithmetic of a 2-D convolution shared by the kernels.

/// Kernel, stride, symmetric padding and dilation of a convolution, as (height, width).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub dilation: [usize; 2],
}

impl ConvGeometry {
    /// The output height and width for an input of `[h, w]`.
    pub fn output_size(&self, [h, w]: [usize; 2]) -> [usize; 2] {
        let out = |n: usize, d: usize| {
            let span = self.dilation[d] * (self.kernel[d] - 1) + 1;
            (n + 2 * self.padding[d]).saturating_sub(span) / self.stride[d] + 1
        };
        [out(h, 0), out(w, 1)]
    }

    /// A 1x1 convolution of stride 1 without padding: a plain matrix product per image.
    pub fn is_pointwise(&self) -> bool {
        self.kernel == [1, 1] && self.stride == [1, 1] && self.padding == [0, 0]
    }

    /// Taps per input channel.
    pub fn taps(&self) -> usize {
        self.kernel[0] * self.kernel[1]
    }

    /// For tap `t` (row-major over the kernel) along dimension `d`: its offset from
    /// `o * stride` in the input, and the range of outputs `o` (of `n_out`) whose input
    /// position lies inside `[0, n_in)`.
    pub fn tap_span(&self, tap: usize, d: usize, n_in: usize, n_out: usize) -> (isize, usize, usize) {
        let index = if d == 0 {
            tap / self.kernel[1]
        } else {
            tap % self.kernel[1]
        };
        let offset = (index * self.dilation[d]) as isize - self.padding[d] as isize;
        let stride = self.stride[d] as isize;
        // First o with o * stride + offset >= 0, and one past the last with < n_in.
        let first = if offset >= 0 {
            0
        } else {
            ((-offset) + stride - 1) / stride
        };
        let end = if n_in as isize - offset <= 0 {
            0
        } else {
            (n_in as isize - 1 - offset) / stride + 1
        };
        let end = (end.max(0) as usize).min(n_out);
        (offset, (first as usize).min(end), end)
    }
}

/// The sizes of one convolution call.
#[derive(Clone, Copy, Debug)]
pub struct ConvDims {
    pub batch: usize,
    pub in_channels: usize,
    pub in_size: [usize; 2],
    pub out_channels: usize,
    pub out_size: [usize; 2],
}

impl ConvDims {
    pub fn in_plane(&self) -> usize {
        self.in_size[0] * self.in_size[1]
    }
    pub fn out_plane(&self) -> usize {
        self.out_size[0] * self.out_size[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tap_spans_cover_exactly_the_inside_positions() {
        for (k, s, p, d) in [
            (3, 1, 1, 1),
            (3, 2, 1, 1),
            (3, 1, 2, 2),
            (7, 2, 3, 1),
            (1, 2, 0, 1),
            (3, 1, 12, 12),
        ] {
            let g = ConvGeometry {
                kernel: [k, k],
                stride: [s, s],
                padding: [p, p],
                dilation: [d, d],
            };
            for n_in in [1, 2, 5, 9, 16] {
                let n_out = g.output_size([n_in, n_in])[0];
                for tap in 0..k {
                    let (offset, first, end) = g.tap_span(tap * k, 0, n_in, n_out);
                    for o in 0..n_out {
                        let pos = (o * s) as isize + offset;
                        let inside = pos >= 0 && pos < n_in as isize;
                        assert_eq!(
                            inside,
                            (first..end).contains(&o),
                            "k{k} s{s} p{p} d{d} n{n_in} tap{tap} o{o}"
                        );
                    }
                }
            }
        }
    }
}
