//! MobileNetV2 in the official MemSeg layout: torchvision's `features` up to the 320-channel
//! block (no 1280-channel conv), dilated the way the CSAIL/MemSeg code does it: in a dilated
//! stage the block that used to stride gets stride 1 and half the stage's dilation, the
//! following blocks the full dilation.

use crate::layers::{Activation, ConvBn, ConvSpec};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct InvertedResidual {
    pub expand: Option<ConvBn>,
    pub depthwise: ConvBn,
    pub project: ConvBn,
    #[module(skip)]
    pub residual: bool,
}

impl InvertedResidual {
    fn new(inp: usize, out: usize, stride: usize, expansion: usize, dilation: usize, device: &Device) -> Self {
        let hidden = inp * expansion;
        Self {
            expand: (expansion != 1).then(|| ConvBn::new(ConvSpec::new(inp, hidden, 1), Activation::Relu6, device)),
            depthwise: ConvBn::new(
                ConvSpec::new(hidden, hidden, 3)
                    .stride(stride)
                    .dilation(dilation)
                    .groups(hidden),
                Activation::Relu6,
                device,
            ),
            project: ConvBn::new(ConvSpec::new(hidden, out, 1), Activation::None, device),
            residual: stride == 1 && inp == out,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut y = x.clone();
        if let Some(e) = &self.expand {
            y = e.forward(y);
        }
        let y = self.project.forward(self.depthwise.forward(y));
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

    pub fn new(output_stride: usize, device: &Device) -> Self {
        // Dilation of the stages starting at features[7] (64 ch) and features[14] (160 ch).
        let (d7, d14) = match output_stride {
            8 => (2, 4),
            16 => (1, 2),
            32 => (1, 1),
            other => panic!("MobileNetV2 supports output stride 8, 16 or 32, not {other}"),
        };
        let mut blocks = Vec::new();
        let mut inp = 32;
        let mut index = 1;
        for (t, c, n, s) in SETTINGS {
            for r in 0..n {
                let nominal_stride = if r == 0 { s } else { 1 };
                let stage_dilation = if index >= 14 {
                    d14
                } else if index >= 7 {
                    d7
                } else {
                    1
                };
                let (stride, dilation) = if stage_dilation > 1 {
                    if nominal_stride == 2 {
                        (1, stage_dilation / 2)
                    } else {
                        (1, stage_dilation)
                    }
                } else {
                    (nominal_stride, 1)
                };
                blocks.push(InvertedResidual::new(inp, c, stride, t, dilation, device));
                inp = c;
                index += 1;
            }
        }
        Self {
            stem: ConvBn::new(ConvSpec::new(3, 32, 3).stride(2), Activation::Relu6, device),
            blocks,
        }
    }

    /// Returns (block-13 output for the aux head, last block output).
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let mut x = self.stem.forward(x);
        let mut aux = None;
        for (i, b) in self.blocks.iter().enumerate() {
            x = b.forward(x);
            if i + 1 == Self::AUX_BLOCK {
                aux = Some(x.clone());
            }
        }
        (aux.expect("aux block exists"), x)
    }
}
