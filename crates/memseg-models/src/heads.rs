//! Decoders ("heads") that turn encoder features into class logits at the feature resolution.

use crate::layers::{Activation, ConvBn, ConvSpec, Dropout2d, resize_bilinear};
use burn::module::{Module, Param};
use burn::nn::conv::Conv2d;
use burn::tensor::activation::softmax;
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Tensor};
use memseg_nn::conv::conv2d;
use memseg_nn::dist::Group;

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
    pub fn new(in_channels: usize, hidden: usize, classes: usize, dropout: f64, device: &Device) -> Self {
        Self {
            conv: ConvBn::new(ConvSpec::new(in_channels, hidden, 3), Activation::Relu, device),
            dropout: Dropout2d::new(dropout),
            classifier: ConvSpec::new(hidden, classes, 1).bias(true).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        conv2d(&self.classifier, self.dropout.forward(self.conv.forward(x, group)))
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
                .map(|&r| ConvBn::new(ConvSpec::new(in_channels, c, 3).dilation(r), Activation::Relu, device))
                .collect(),
            pooling: ConvBn::new(ConvSpec::new(in_channels, c, 1), Activation::Relu, device),
            project: ConvBn::new(ConvSpec::new(5 * c, c, 1), Activation::Relu, device),
            dropout: Dropout2d::new(0.5),
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let mut parts = vec![self.branch1x1.forward(x.clone(), group)];
        for a in &self.atrous {
            parts.push(a.forward(x.clone(), group));
        }
        let pooled = self.pooling.forward(adaptive_avg_pool2d(x, [1, 1]), group);
        // Upsampling a 1x1 map is a broadcast under either corner convention.
        parts.push(pooled.repeat_dim(2, h).repeat_dim(3, w));
        self.dropout.forward(self.project.forward(Tensor::cat(parts, 1), group))
    }
}

/// Pyramid pooling (PSPNet): the features average-pooled to bins x bins for each bin, reduced to
/// C / len(bins) channels by 1x1 conv + BN + ReLU, upsampled back (bilinear, align_corners as
/// semseg), concatenated with the input, then the classifier block (3x3 to 512).
#[derive(Module, Debug)]
pub struct PspHead {
    pub stages: Vec<ConvBn>,
    pub cls: ClassifierBlock,
    #[module(skip)]
    pub bins: Vec<usize>,
}

impl PspHead {
    pub const BINS: [usize; 4] = [1, 2, 3, 6];

    pub fn new(in_channels: usize, classes: usize, device: &Device) -> Self {
        let reduced = in_channels / Self::BINS.len();
        Self {
            stages: Self::BINS
                .iter()
                .map(|_| ConvBn::new(ConvSpec::new(in_channels, reduced, 1), Activation::Relu, device))
                .collect(),
            cls: ClassifierBlock::new(in_channels * 2, 512, classes, 0.1, device),
            bins: Self::BINS.to_vec(),
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let mut parts = vec![x.clone()];
        for (stage, &b) in self.stages.iter().zip(&self.bins) {
            let pooled = stage.forward(adaptive_avg_pool2d(x.clone(), [b, b]), group);
            parts.push(resize_bilinear(pooled, [h, w], true));
        }
        self.cls.forward(Tensor::cat(parts, 1), group)
    }
}

/// DANet's position attention: self-attention over the h*w positions with query and key reduced
/// to C/8 channels, scaled by a learnt gamma (initialised to 0) and added to the input.
#[derive(Module, Debug)]
pub struct PositionAttention {
    pub query: Conv2d,
    pub key: Conv2d,
    pub value: Conv2d,
    pub gamma: Param<Tensor<1>>,
}

impl PositionAttention {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            query: ConvSpec::new(channels, channels / 8, 1).bias(true).init(device),
            key: ConvSpec::new(channels, channels / 8, 1).bias(true).init(device),
            value: ConvSpec::new(channels, channels, 1).bias(true).init(device),
            gamma: Param::from_tensor(Tensor::zeros([1], device)),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let n = h * w;
        let q = conv2d(&self.query, x.clone()).reshape([b, c / 8, n]).swap_dims(1, 2);
        let k = conv2d(&self.key, x.clone()).reshape([b, c / 8, n]);
        let attention = softmax(q.matmul(k), 2);
        let v = conv2d(&self.value, x.clone()).reshape([b, c, n]);
        let out = v.matmul(attention.swap_dims(1, 2)).reshape([b, c, h, w]);
        out * self.gamma.val().reshape([1, 1, 1, 1]) + x
    }
}

/// DANet's channel attention: C x C affinities, turned into max - energy before the softmax as the
/// reference implementation does, scaled by a learnt gamma (initialised to 0) and added.
#[derive(Module, Debug)]
pub struct ChannelAttention {
    pub gamma: Param<Tensor<1>>,
}

impl ChannelAttention {
    pub fn new(device: &Device) -> Self {
        Self {
            gamma: Param::from_tensor(Tensor::zeros([1], device)),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let flat = x.clone().reshape([b, c, h * w]);
        let energy = flat.clone().matmul(flat.clone().swap_dims(1, 2));
        let energy = energy.clone().max_dim(2) - energy;
        let attention = softmax(energy, 2);
        let out = attention.matmul(flat).reshape([b, c, h, w]);
        out * self.gamma.val().reshape([1, 1, 1, 1]) + x
    }
}

/// DANet head: two 3x3 reductions to C/4, position and channel attention, a 3x3 conv after
/// each, their sum, then dropout and a 1x1 classifier.
#[derive(Module, Debug)]
pub struct DanetHead {
    pub reduce_position: ConvBn,
    pub reduce_channel: ConvBn,
    pub position: PositionAttention,
    pub channel: ChannelAttention,
    pub after_position: ConvBn,
    pub after_channel: ConvBn,
    pub dropout: Dropout2d,
    pub classifier: Conv2d,
}

impl DanetHead {
    pub fn new(in_channels: usize, classes: usize, device: &Device) -> Self {
        let inter = in_channels / 4;
        Self {
            reduce_position: ConvBn::new(ConvSpec::new(in_channels, inter, 3), Activation::Relu, device),
            reduce_channel: ConvBn::new(ConvSpec::new(in_channels, inter, 3), Activation::Relu, device),
            position: PositionAttention::new(inter, device),
            channel: ChannelAttention::new(device),
            after_position: ConvBn::new(ConvSpec::new(inter, inter, 3), Activation::Relu, device),
            after_channel: ConvBn::new(ConvSpec::new(inter, inter, 3), Activation::Relu, device),
            dropout: Dropout2d::new(0.1),
            classifier: ConvSpec::new(inter, classes, 1).bias(true).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        let sa = self.after_position.forward(
            self.position.forward(self.reduce_position.forward(x.clone(), group)),
            group,
        );
        let sc = self
            .after_channel
            .forward(self.channel.forward(self.reduce_channel.forward(x, group)), group);
        conv2d(&self.classifier, self.dropout.forward(sa + sc))
    }
}

/// HRNet's "last_layer", the paper's "Upsampling" decoder for HRNet: 1x1 conv (with bias) + BN +
/// ReLU, then a 1x1 classifier.
#[derive(Module, Debug)]
pub struct PointwiseHead {
    pub conv: ConvBn,
    pub classifier: Conv2d,
}

impl PointwiseHead {
    pub fn new(channels: usize, classes: usize, device: &Device) -> Self {
        Self {
            conv: ConvBn::new(
                ConvSpec::new(channels, channels, 1).bias(true),
                Activation::Relu,
                device,
            ),
            classifier: ConvSpec::new(channels, classes, 1).bias(true).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        conv2d(&self.classifier, self.conv.forward(x, group))
    }
}

/// The decoders of the paper.
// One decoder per model, built once: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Decoder {
    Upsampling(ClassifierBlock),
    DeepLabV3(DeepLabV3Head),
    PspNet(PspHead),
    DaNet(DanetHead),
    Pointwise(PointwiseHead),
}

#[derive(Module, Debug)]
pub struct DeepLabV3Head {
    pub aspp: Aspp,
    pub cls: ClassifierBlock,
}

impl Decoder {
    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        match self {
            Decoder::Upsampling(c) => c.forward(x, group),
            Decoder::DeepLabV3(d) => d.cls.forward(d.aspp.forward(x, group), group),
            Decoder::PspNet(p) => p.forward(x, group),
            Decoder::DaNet(d) => d.forward(x, group),
            Decoder::Pointwise(p) => p.forward(x, group),
        }
    }
}
