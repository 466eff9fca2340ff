//! Decoders ("heads") that turn encoder features into class logits at the feature resolution.

use crate::layers::{Activation, ConvBn, ConvSpec, Dropout2d};
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Tensor};

/// conv3x3 -> BN -> ReLU -> Dropout2d -> conv1x1: the official code's `cls` block, used as the
/// "Upsampling" decoder (on the encoder output), as the last stage of DeepLabv3 (on the ASPP
/// output), and as the auxiliary head (on the stage before last).
#[derive(Module, Debug)]
pub struct ClassifierBlock {
    pub conv: ConvBn,
    pub dropout: Dropout2d,
    pub classifier: Conv2d,
}

impl ClassifierBlock {
    pub fn new(
        in_channels: usize,
        hidden: usize,
        classes: usize,
        dropout: f64,
        device: &Device,
    ) -> Self {
        Self {
            conv: ConvBn::new(
                ConvSpec::new(in_channels, hidden, 3),
                Activation::Relu,
                device,
            ),
            dropout: Dropout2d::new(dropout),
            classifier: ConvSpec::new(hidden, classes, 1).bias(true).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.classifier
            .forward(self.dropout.forward(self.conv.forward(x)))
    }
}

/// Atrous spatial pyramid pooling (DeepLabv3): a 1x1 branch, three dilated 3x3 branches, an
/// image-pooling branch, concatenated and projected to 256 channels with dropout 0.5.
#[derive(Module, Debug)]
pub struct Aspp {
    pub branch1x1: ConvBn,
    pub atrous: Vec<ConvBn>,
    pub pooling: ConvBn,
    pub project: ConvBn,
    pub dropout: Dropout2d,
}

impl Aspp {
    pub const CHANNELS: usize = 256;

    pub fn new(in_channels: usize, rates: [usize; 3], device: &Device) -> Self {
        let c = Self::CHANNELS;
        Self {
            branch1x1: ConvBn::new(ConvSpec::new(in_channels, c, 1), Activation::Relu, device),
            atrous: rates
                .iter()
                .map(|&r| {
                    ConvBn::new(
                        ConvSpec::new(in_channels, c, 3).dilation(r),
                        Activation::Relu,
                        device,
                    )
                })
                .collect(),
            pooling: ConvBn::new(ConvSpec::new(in_channels, c, 1), Activation::Relu, device),
            project: ConvBn::new(ConvSpec::new(5 * c, c, 1), Activation::Relu, device),
            dropout: Dropout2d::new(0.5),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let mut parts = vec![self.branch1x1.forward(x.clone())];
        for a in &self.atrous {
            parts.push(a.forward(x.clone()));
        }
        let pooled = self.pooling.forward(adaptive_avg_pool2d(x, [1, 1]));
        // Upsampling a 1x1 map is a broadcast under either corner convention.
        parts.push(pooled.repeat_dim(2, h).repeat_dim(3, w));
        self.dropout
            .forward(self.project.forward(Tensor::cat(parts, 1)))
    }
}

/// The decoders of the paper that exist so far.
// One decoder per model, built once: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Decoder {
    Upsampling(ClassifierBlock),
    DeepLabV3(DeepLabV3Head),
}

#[derive(Module, Debug)]
pub struct DeepLabV3Head {
    pub aspp: Aspp,
    pub cls: ClassifierBlock,
}

impl Decoder {
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Decoder::Upsampling(c) => c.forward(x),
            Decoder::DeepLabV3(d) => d.cls.forward(d.aspp.forward(x)),
        }
    }
}
