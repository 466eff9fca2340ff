//! MobileNetV2's `features` up to the 320-channel block (no 1280-channel conv), as the official
//! MemSeg code keeps them, in two variants ([`MobileNetV2Variant`]):
//! - **torchvision** semantics: each depthwise convolution zero-pads its own input, and a
//!   dilated stage is dilated the CSAIL way (the block that used to stride gets stride 1 and half
//!   the stage's dilation, the following blocks the full dilation);
//! - **official** (MemSeg `model/mobilenet.py`): each block zero-pads its *input* by the
//!   depthwise dilation before the 1x1 expand (`fixed_padding`) and its depthwise convolution
//!   is unpadded, so the expanded map's border is `relu6(BN(0))` rather than 0; a stage is
//!   dilated only once the output stride is reached (`current_stride == output_stride`), by the
//!   rate the earlier such stages multiplied up.
//!
//! Both hold the same tensors under the same names, so either loads the other's weights.

use crate::layers::{Activation, ConvBn, ConvSpec};
use burn::module::Module;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};
use memseg_nn::dist::Group;

/// Which forward and dilation schedule a [`MobileNetV2`] follows (see the module's comment).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MobileNetV2Variant {
    Torchvision,
    Official,
}

#[derive(Module, Debug)]
pub struct InvertedResidual {
    pub expand: Option<ConvBn>,
    pub depthwise: ConvBn,
    pub project: ConvBn,
    #[module(skip)]
    pub residual: bool,
    /// Zeros added on each side of the block's input before the expand layer: the official
    /// variant's `fixed_padding` (the depthwise dilation; its depthwise convolution is then
    /// unpadded), 0 for torchvision's and for an official block without an expand layer, whose
    /// padded zeros are exactly its depthwise convolution's own zero padding.
    #[module(skip)]
    pub input_padding: usize,
}

impl InvertedResidual {
    fn new(
        (inp, out, expansion): (usize, usize, usize),
        (stride, dilation): (usize, usize),
        variant: MobileNetV2Variant,
        device: &Device,
    ) -> Self {
        let hidden = inp * expansion;
        let depthwise = ConvSpec::new(hidden, hidden, 3)
            .stride(stride)
            .dilation(dilation)
            .groups(hidden);
        let (depthwise, input_padding) = match variant {
            MobileNetV2Variant::Official if expansion != 1 => (depthwise.unpadded(), dilation),
            _ => (depthwise, 0),
        };
        Self {
            expand: (expansion != 1).then(|| ConvBn::new(ConvSpec::new(inp, hidden, 1), Activation::Relu6, device)),
            depthwise: ConvBn::new(depthwise, Activation::Relu6, device),
            project: ConvBn::new(ConvSpec::new(hidden, out, 1), Activation::None, device),
            residual: stride == 1 && inp == out,
            input_padding,
        }
    }

    fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        let p = self.input_padding;
        let mut y = if p > 0 {
            x.clone().pad((p, p, p, p), PadMode::Constant(0.0))
        } else {
            x.clone()
        };
        if let Some(e) = &self.expand {
            y = e.forward(y, group);
        }
        let y = self.project.forward(self.depthwise.forward(y, group), group);
        if self.residual { x + y } else { y }
    }
}

/// MobileNetV2 features (stem + 17 inverted residual blocks). Output stride 8, 16 or 32.
#[derive(Module, Debug)]
pub struct MobileNetV2 {
    pub stem: ConvBn,
    pub blocks: Vec<InvertedResidual>,
}

/// (expansion t, channels c, repeats n, stride s) of torchvision's MobileNetV2.
const SETTINGS: [(usize, usize, usize, usize); 7] = [
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
];

impl MobileNetV2 {
    pub const AUX_CHANNELS: usize = 96;
    pub const OUT_CHANNELS: usize = 320;
    /// The aux head reads the output of block 13 (the last 96-channel block, features[13]).
    const AUX_BLOCK: usize = 13;

    pub fn new(output_stride: usize, variant: MobileNetV2Variant, device: &Device) -> Self {
        assert!(
            [8, 16, 32].contains(&output_stride),
            "MobileNetV2 supports output stride 8, 16 or 32, not {output_stride}"
        );
        let geometry = match variant {
            MobileNetV2Variant::Torchvision => csail_schedule(output_stride),
            MobileNetV2Variant::Official => official_schedule(output_stride),
        };
        let mut blocks = Vec::new();
        let mut inp = 32;
        let block_settings = SETTINGS.iter().flat_map(|&(t, c, n, _)| std::iter::repeat_n((t, c), n));
        for ((t, c), stride_dilation) in block_settings.zip(geometry) {
            blocks.push(InvertedResidual::new((inp, c, t), stride_dilation, variant, device));
            inp = c;
        }
        Self {
            stem: ConvBn::new(ConvSpec::new(3, 32, 3).stride(2), Activation::Relu6, device),
            blocks,
        }
    }

    /// Whether this is the official variant ([`MobileNetV2Variant`]).
    pub fn variant(&self) -> MobileNetV2Variant {
        if self.blocks.iter().any(|b| b.input_padding > 0) {
            MobileNetV2Variant::Official
        } else {
            MobileNetV2Variant::Torchvision
        }
    }

    /// Returns (block-13 output for the aux head, last block output).
    pub fn forward(&self, x: Tensor<4>, group: &Group) -> (Tensor<4>, Tensor<4>) {
        let mut x = self.stem.forward(x, group);
        let mut aux = None;
        for (i, b) in self.blocks.iter().enumerate() {
            x = b.forward(x, group);
            if i + 1 == Self::AUX_BLOCK {
                aux = Some(x.clone());
            }
        }
        (aux.expect("aux block exists"), x)
    }
}

/// (stride, dilation) of the 17 blocks, CSAIL's `_nostride_dilate`: the stages from features[7]
/// (64 ch) and features[14] (160 ch) dilated by (2, 4) at OS 8 and (1, 2) at OS 16, their
/// formerly strided block by half.
fn csail_schedule(output_stride: usize) -> Vec<(usize, usize)> {
    let (d7, d14) = match output_stride {
        8 => (2, 4),
        16 => (1, 2),
        _ => (1, 1),
    };
    let mut out = Vec::new();
    let mut index = 1;
    for (_, _, n, s) in SETTINGS {
        for r in 0..n {
            let nominal_stride = if r == 0 { s } else { 1 };
            let stage_dilation = match index {
                14.. => d14,
                7.. => d7,
                _ => 1,
            };
            out.push(match (stage_dilation, nominal_stride) {
                (1, _) => (nominal_stride, 1),
                (d, 2) => (1, d / 2),
                (d, _) => (1, d),
            });
            index += 1;
        }
    }
    out
}

/// (stride, dilation) of the 17 blocks as `model/mobilenet.py` builds them: once the stem and
/// the strided stages have reached the output stride, a stage gets stride 1 and the running
/// rate as its dilation, and multiplies the rate by its nominal stride.
fn official_schedule(output_stride: usize) -> Vec<(usize, usize)> {
    let (mut current_stride, mut rate) = (2, 1);
    let mut out = Vec::new();
    for (_, _, n, s) in SETTINGS {
        let (stride, dilation) = if current_stride == output_stride {
            let d = rate;
            rate *= s;
            (1, d)
        } else {
            current_stride *= s;
            (s, 1)
        };
        for r in 0..n {
            out.push((if r == 0 { stride } else { 1 }, dilation));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The official schedules, read off `model/mobilenet.py`'s loop: at OS 16 the 160 stage
    /// neither strides nor dilates and only the 320 block is dilated (by 2); at OS 8 the 64 stage keeps dilation 1, the 96 and 160 stages get 2, the
    /// 320 block 4.
    #[test]
    fn official_schedule_dilates_after_the_output_stride() {
        let os16 = official_schedule(16);
        assert_eq!(os16.len(), 17);
        assert_eq!(os16[6], (2, 1), "the 64 stage strides to OS 16");
        assert_eq!(&os16[10..], &[(1, 1), (1, 1), (1, 1), (1, 1), (1, 1), (1, 1), (1, 2)]);
        let os8 = official_schedule(8);
        assert_eq!(&os8[6..10], &[(1, 1); 4], "64 stage");
        assert_eq!(&os8[10..16], &[(1, 2); 6], "96 and 160 stages");
        assert_eq!(os8[16], (1, 4));
        assert!(official_schedule(32).iter().all(|&(_, d)| d == 1));
        assert_eq!(official_schedule(32), csail_schedule(32));
    }

    #[test]
    fn csail_schedule_halves_the_formerly_strided_block() {
        let os16 = csail_schedule(16);
        assert_eq!(&os16[13..], &[(1, 1), (1, 2), (1, 2), (1, 2)]);
        let os8 = csail_schedule(8);
        assert_eq!(os8[6], (1, 1));
        assert_eq!(&os8[7..13], &[(1, 2); 6]);
        assert_eq!(os8[13], (1, 2));
        assert_eq!(&os8[14..], &[(1, 4); 3]);
    }
}
