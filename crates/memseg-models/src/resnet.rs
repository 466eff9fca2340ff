//! ResNet18 and ResNet50 encoders, dilated to output stride 8 or 16 as the official MemSeg code
//! does it (docs/reference-facts.md, "Encoders, decoders and where the memory sits"):
//! - ResNet18 ("drn" backbone): every convolution of a dilated stage gets the stage's dilation
//!   and stride 1, and so does the stage's downsample;
//! - ResNet50 (semseg): only `conv2` of each block of a dilated stage is dilated, and the
//!   downsample's stride becomes 1.
//!
//! Stems: torchvision's 7x7 (ResNet18 in the official code) or semseg's deep stem of three 3x3
//! convolutions (ResNet50 in the official code).

use crate::layers::{Activation, ConvBn, ConvSpec};
use burn::module::Module;
use burn::tensor::Device;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;
use memseg_nn::dist::Group;
use serde::{Deserialize, Serialize};

/// Which stem opens the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stem {
    /// conv 7x7/2 (3 -> 64), BN, ReLU, max-pool 3/2.
    Torchvision,
    /// conv 3x3/2 (3 -> 64), conv 3x3 (64 -> 64), conv 3x3 (64 -> 128), each BN + ReLU, max-pool 3/2.
    Deep,
}

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub downsample: Option<ConvBn>,
}

#[derive(Module, Debug)]
pub struct Bottleneck {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub conv3: ConvBn,
    pub downsample: Option<ConvBn>,
}

// Built once per network; boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Block {
    Basic(BasicBlock),
    Bottleneck(Bottleneck),
}

impl Block {
    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        match self {
            Block::Basic(b) => {
                let identity = b
                    .downsample
                    .as_ref()
                    .map(|d| d.forward(x.clone(), group))
                    .unwrap_or_else(|| x.clone());
                relu(b.conv2.forward(b.conv1.forward(x, group), group) + identity)
            }
            Block::Bottleneck(b) => {
                let identity = b
                    .downsample
                    .as_ref()
                    .map(|d| d.forward(x.clone(), group))
                    .unwrap_or_else(|| x.clone());
                relu(
                    b.conv3
                        .forward(b.conv2.forward(b.conv1.forward(x, group), group), group)
                        + identity,
                )
            }
        }
    }
}

#[derive(Module, Debug)]
pub struct Stage {
    pub blocks: Vec<Block>,
}

impl Stage {
    fn forward(&self, mut x: Tensor<4>, group: &Group) -> Tensor<4> {
        for b in &self.blocks {
            x = b.forward(x, group);
        }
        x
    }
}

/// Depth-specific layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Depth {
    R18,
    R50,
}

impl Depth {
    fn blocks(self) -> [usize; 4] {
        match self {
            Depth::R18 => [2, 2, 2, 2],
            Depth::R50 => [3, 4, 6, 3],
        }
    }

    fn expansion(self) -> usize {
        match self {
            Depth::R18 => 1,
            Depth::R50 => 4,
        }
    }
}

/// A ResNet without its classifier.
#[derive(Module, Debug)]
pub struct ResNet {
    pub stem: Vec<ConvBn>,
    pub layer1: Stage,
    pub layer2: Stage,
    pub layer3: Stage,
    pub layer4: Stage,
}

/// One stage. `stride` is the stride it runs with; the torchvision layout's stride-2 stages keep
/// their downsample when dilation sets the stride to 1.
fn stage(
    depth: Depth,
    inp: usize,
    planes: usize,
    blocks: usize,
    stride: usize,
    dilation: usize,
    device: &Device,
) -> (Stage, usize) {
    let nominal_stride = if planes == 64 { 1 } else { 2 };
    let out = planes * depth.expansion();
    let mut v = Vec::new();
    let mut cin = inp;
    for i in 0..blocks {
        let s = if i == 0 { stride } else { 1 };
        let downsample = (i == 0 && (nominal_stride != 1 || cin != out))
            .then(|| ConvBn::new(ConvSpec::new(cin, out, 1).stride(s), Activation::None, device));
        let block = match depth {
            Depth::R18 => Block::Basic(BasicBlock {
                conv1: ConvBn::new(
                    ConvSpec::new(cin, planes, 3).stride(s).dilation(dilation),
                    Activation::Relu,
                    device,
                ),
                conv2: ConvBn::new(
                    ConvSpec::new(planes, planes, 3).dilation(dilation),
                    Activation::None,
                    device,
                ),
                downsample,
            }),
            Depth::R50 => Block::Bottleneck(Bottleneck {
                conv1: ConvBn::new(ConvSpec::new(cin, planes, 1), Activation::Relu, device),
                conv2: ConvBn::new(
                    ConvSpec::new(planes, planes, 3).stride(s).dilation(dilation),
                    Activation::Relu,
                    device,
                ),
                conv3: ConvBn::new(ConvSpec::new(planes, out, 1), Activation::None, device),
                downsample,
            }),
        };
        v.push(block);
        cin = out;
    }
    (Stage { blocks: v }, out)
}

impl ResNet {
    /// Channels of layer3 (aux head input) and layer4 (encoder output).
    pub fn channels(depth: Depth) -> (usize, usize) {
        (256 * depth.expansion(), 512 * depth.expansion())
    }

    pub fn new(depth: Depth, stem: Stem, output_stride: usize, device: &Device) -> Self {
        // (stride, dilation) of layer3 and layer4.
        let ((s3, d3), (s4, d4)) = match output_stride {
            8 => ((1, 2), (1, 4)),
            16 => ((2, 1), (1, 2)),
            32 => ((2, 1), (2, 1)),
            other => panic!("ResNet supports output stride 8, 16 or 32, not {other}"),
        };
        let (stem_layers, stem_out) = match stem {
            Stem::Torchvision => (
                vec![ConvBn::new(ConvSpec::new(3, 64, 7).stride(2), Activation::Relu, device)],
                64,
            ),
            Stem::Deep => (
                vec![
                    ConvBn::new(ConvSpec::new(3, 64, 3).stride(2), Activation::Relu, device),
                    ConvBn::new(ConvSpec::new(64, 64, 3), Activation::Relu, device),
                    ConvBn::new(ConvSpec::new(64, 128, 3), Activation::Relu, device),
                ],
                128,
            ),
        };
        let [n1, n2, n3, n4] = depth.blocks();
        let (layer1, c1) = stage(depth, stem_out, 64, n1, 1, 1, device);
        let (layer2, c2) = stage(depth, c1, 128, n2, 2, 1, device);
        // ResNet18's "drn" dilation touches every conv of the stage; ResNet50's only conv2,
        // which is what `stage` does for bottlenecks (conv1 and conv3 are 1x1).
        let (layer3, c3) = stage(depth, c2, 256, n3, s3, d3, device);
        let (layer4, _) = stage(depth, c3, 512, n4, s4, d4, device);
        Self {
            stem: stem_layers,
            layer1,
            layer2,
            layer3,
            layer4,
        }
    }

    /// Returns (layer3 output for the aux head, layer4 output).
    pub fn forward(&self, mut x: Tensor<4>, group: &Group) -> (Tensor<4>, Tensor<4>) {
        for s in &self.stem {
            x = s.forward(x, group);
        }
        let x = max_pool2d(x, MaxPoolOptions::new([3, 3]).with_stride([2, 2]).with_padding([1, 1]));
        let x = self.layer2.forward(self.layer1.forward(x, group), group);
        let c3 = self.layer3.forward(x, group);
        let c4 = self.layer4.forward(c3.clone(), group);
        (c3, c4)
    }
}
