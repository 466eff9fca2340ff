//! Small building blocks shared by the encoders and decoders.

use burn::module::{Flag, Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Distribution, Tensor};
use memseg_nn::dist::Group;

/// Geometry of one convolution.
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub dilation: usize,
    pub groups: usize,
    pub bias: bool,
    /// No padding at all (the official MobileNetV2's depthwise convolutions, whose input the
    /// block has already padded).
    pub unpadded: bool,
}

impl ConvSpec {
    pub fn new(in_channels: usize, out_channels: usize, kernel: usize) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel,
            stride: 1,
            dilation: 1,
            groups: 1,
            bias: false,
            unpadded: false,
        }
    }
    pub fn stride(mut self, s: usize) -> Self {
        self.stride = s;
        self
    }
    pub fn dilation(mut self, d: usize) -> Self {
        self.dilation = d;
        self
    }
    pub fn groups(mut self, g: usize) -> Self {
        self.groups = g;
        self
    }
    pub fn bias(mut self, b: bool) -> Self {
        self.bias = b;
        self
    }
    pub fn unpadded(mut self) -> Self {
        self.unpadded = true;
        self
    }

    /// "Same"-style symmetric padding for odd kernels, scaled by the dilation (as PyTorch models
    /// write `padding=dilation` for 3x3 and `padding=3` for the 7x7 stem); 0 when
    /// [`ConvSpec::unpadded`].
    pub fn padding(&self) -> usize {
        if self.unpadded {
            0
        } else {
            self.dilation * (self.kernel - 1) / 2
        }
    }

    pub fn init(&self, device: &Device) -> Conv2d {
        let p = self.padding();
        Conv2dConfig::new([self.in_channels, self.out_channels], [self.kernel, self.kernel])
            .with_stride([self.stride, self.stride])
            .with_dilation([self.dilation, self.dilation])
            .with_groups(self.groups)
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_bias(self.bias)
            .init(device)
    }
}

/// What follows the batch norm of a [`ConvBn`].
pub use memseg_nn::norm::Activation;

/// Convolution, batch norm and an optional activation: the unit of every network here.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm,
    #[module(skip)]
    pub activation: Activation,
}

impl ConvBn {
    pub fn new(spec: ConvSpec, activation: Activation, device: &Device) -> Self {
        Self {
            conv: spec.init(device),
            bn: BatchNormConfig::new(spec.out_channels).init(device),
            activation,
        }
    }

    pub fn forward(&self, x: Tensor<4>, group: &Group) -> Tensor<4> {
        // memseg's kernels while training on the CPU; batch norm synchronised across ranks in
        // data-parallel training when configured (memseg_nn::dist).
        memseg_nn::norm::batch_norm_act(&self.bn, memseg_nn::conv::conv2d(&self.conv, x), self.activation, group)
    }
}

/// Channel dropout (`nn.Dropout2d`): zeroes whole feature maps while training.
#[derive(Module, Debug)]
pub struct Dropout2d {
    pub training: Param<Flag>,
    #[module(skip)]
    pub prob: f64,
}

impl Dropout2d {
    pub fn new(prob: f64) -> Self {
        assert!((0.0..1.0).contains(&prob), "dropout probability must be in [0, 1)");
        Self {
            training: Param::from_bool(true),
            prob,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if !self.training.is_enabled() || !x.device().is_autodiff() || self.prob == 0.0 {
            return x;
        }
        let [b, c, _, _] = x.dims();
        let keep = 1.0 - self.prob;
        let mask = Tensor::<4>::random([b, c, 1, 1], Distribution::Bernoulli(keep), &x.device());
        x * mask.div_scalar(keep)
    }
}

/// Bilinear resize with the corner convention stated, never Burn's implicit default.
pub use memseg_nn::resize::resize_bilinear;
