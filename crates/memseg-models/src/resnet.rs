//! ResNet18 in the torchvision layout, dilated as the official MemSeg code's "drn" backbone:
//! every convolution of a dilated stage gets the stage's dilation and stride 1, and so does the
//! stage's downsample (reference.md 1.2).

use crate::layers::{Activation, ConvBn, ConvSpec};
use burn::module::Module;
use burn::tensor::Device;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub downsample: Option<ConvBn>,
}

impl BasicBlock {
    fn new(inp: usize, out: usize, stride: usize, dilation: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || inp != out).then(|| {
            ConvBn::new(
                ConvSpec::new(inp, out, 1).stride(stride),
                Activation::None,
                device,
            )
        });
        Self {
            conv1: ConvBn::new(
                ConvSpec::new(inp, out, 3).stride(stride).dilation(dilation),
                Activation::Relu,
                device,
            ),
            conv2: ConvBn::new(
                ConvSpec::new(out, out, 3).dilation(dilation),
                Activation::None,
                device,
            ),
            downsample,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone()),
            None => x.clone(),
        };
        relu(self.conv2.forward(self.conv1.forward(x)) + identity)
    }
}

#[derive(Module, Debug)]
pub struct Stage {
    pub blocks: Vec<BasicBlock>,
}

impl Stage {
    fn new(
        inp: usize,
        out: usize,
        blocks: usize,
        stride: usize,
        dilation: usize,
        device: &Device,
    ) -> Self {
        let mut v = vec![BasicBlock::new(inp, out, stride, dilation, device)];
        for _ in 1..blocks {
            v.push(BasicBlock::new(out, out, 1, dilation, device));
        }
        Self { blocks: v }
    }

    fn forward(&self, mut x: Tensor<4>) -> Tensor<4> {
        for b in &self.blocks {
            x = b.forward(x);
        }
        x
    }
}

/// ResNet18 without its classifier. Output stride 8, 16 or 32.
#[derive(Module, Debug)]
pub struct ResNet18 {
    pub stem: ConvBn,
    pub layer1: Stage,
    pub layer2: Stage,
    pub layer3: Stage,
    pub layer4: Stage,
}

impl ResNet18 {
    pub const AUX_CHANNELS: usize = 256;
    pub const OUT_CHANNELS: usize = 512;

    pub fn new(output_stride: usize, device: &Device) -> Self {
        // (stride, dilation) of layer3 and layer4.
        let ((s3, d3), (s4, d4)) = match output_stride {
            8 => ((1, 2), (1, 4)),
            16 => ((2, 1), (1, 2)),
            32 => ((2, 1), (2, 1)),
            other => panic!("ResNet18 supports output stride 8, 16 or 32, not {other}"),
        };
        Self {
            stem: ConvBn::new(ConvSpec::new(3, 64, 7).stride(2), Activation::Relu, device),
            layer1: Stage::new(64, 64, 2, 1, 1, device),
            layer2: Stage::new(64, 128, 2, 2, 1, device),
            layer3: Stage::new(128, 256, 2, s3, d3, device),
            layer4: Stage::new(256, 512, 2, s4, d4, device),
        }
    }

    /// Returns (layer3 output for the aux head, layer4 output).
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let x = self.stem.forward(x);
        let x = max_pool2d(
            x,
            MaxPoolOptions::new([3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1]),
        );
        let x = self.layer2.forward(self.layer1.forward(x));
        let c3 = self.layer3.forward(x);
        let c4 = self.layer4.forward(c3.clone());
        (c3, c4)
    }
}
