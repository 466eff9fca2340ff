//! Multiply-accumulate counting in the convention of ptflops 0.7 (the paper's "GFLOPs" are
//! ptflops multiply-accumulates), derived from the built modules so it cannot drift from the
//! forward pass:
//! - convolution: out_h * out_w * out_c * (in_c / groups * k_h * k_w), plus out_h * out_w * out_c
//!   for a bias;
//! - batch norm: 2 per input element (affine); ReLU / ReLU6: 1 per element; pooling: 1 per input
//!   element; bilinear resizing: 1 per output element; batched matrix products: m * k * n;
//! - dropout, additions and concatenation: 0 (ptflops does not count them either).
//!
//! The memory module is counted in full (query normalisation, similarity, softmax, weighted sum,
//! the addition of gamma * F~); the paper's memory column for ResNet and MobileNetV2 equals the
//! similarity product N x D x K alone, which [`Cost::memory_similarity`] keeps apart.

use crate::heads::{
    Aspp, ChannelAttention, ClassifierBlock, DanetHead, Decoder, PointwiseHead, PositionAttention, PspHead,
};
use crate::hrnet::{FusePath, HighResolutionModule, HrNet};
use crate::layers::{Activation, ConvBn};
use crate::mobilenetv2::{InvertedResidual, MobileNetV2};
use crate::resnet::{Block, ResNet};
use crate::segmentor::{Encoder, Segmentor};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use serde::Serialize;

/// One counted operation.
#[derive(Clone, Debug, Serialize)]
pub struct LayerCost {
    pub path: String,
    pub op: &'static str,
    pub output: Vec<usize>,
    pub macs: u64,
}

/// The whole count of one forward pass.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Cost {
    pub layers: Vec<LayerCost>,
    /// The N x D x K similarity product of the memory read (the paper's convention).
    pub memory_similarity: u64,
    #[serde(skip)]
    path: Vec<String>,
}

type Shape = [usize; 4];

fn numel(s: Shape) -> u64 {
    s.iter().map(|&v| v as u64).product()
}

impl Cost {
    pub fn total(&self) -> u64 {
        self.layers.iter().map(|l| l.macs).sum()
    }

    /// MACs of the layers whose path starts with `prefix`.
    pub fn under(&self, prefix: &str) -> u64 {
        self.layers
            .iter()
            .filter(|l| l.path.starts_with(prefix))
            .map(|l| l.macs)
            .sum()
    }

    fn enter(&mut self, name: impl Into<String>) {
        self.path.push(name.into());
    }

    fn exit(&mut self) {
        self.path.pop();
    }

    fn record(&mut self, op: &'static str, output: &[usize], macs: u64) {
        self.layers.push(LayerCost {
            path: self.path.join("."),
            op,
            output: output.to_vec(),
            macs,
        });
    }

    fn conv(&mut self, conv: &Conv2d, input: Shape) -> Shape {
        let [out_c, in_per_group, kh, kw] = conv.weight.lazy_shape().dims::<4>();
        let (pt, pl, pb, pr) = match conv.padding {
            PaddingConfig2d::Explicit(t, l, b, r) => (t, l, b, r),
            PaddingConfig2d::Valid => (0, 0, 0, 0),
            PaddingConfig2d::Same => ((kh - 1) / 2, (kw - 1) / 2, kh / 2, kw / 2),
        };
        let out = |size: usize, before: usize, after: usize, k: usize, d: usize, s: usize| {
            (size + before + after - d * (k - 1) - 1) / s + 1
        };
        let oh = out(input[2], pt, pb, kh, conv.dilation[0], conv.stride[0]);
        let ow = out(input[3], pl, pr, kw, conv.dilation[1], conv.stride[1]);
        let shape = [input[0], out_c, oh, ow];
        let positions = (input[0] * oh * ow) as u64;
        let mut macs = positions * out_c as u64 * (in_per_group * kh * kw) as u64;
        if conv.bias.is_some() {
            macs += positions * out_c as u64;
        }
        self.record("conv", &shape, macs);
        shape
    }

    fn batch_norm(&mut self, shape: Shape) {
        self.record("batch_norm", &shape, 2 * numel(shape));
    }

    fn activation(&mut self, act: Activation, shape: Shape) {
        if act != Activation::None {
            self.record("activation", &shape, numel(shape));
        }
    }

    fn pool(&mut self, input: Shape, output: Shape) {
        self.record("pool", &output, numel(input));
    }

    fn resize(&mut self, output: Shape) {
        self.record("resize", &output, numel(output));
    }

    fn matmul(&mut self, batch: usize, m: usize, k: usize, n: usize) {
        self.record("matmul", &[batch, m, n], (batch * m * k * n) as u64);
    }
}

impl ConvBn {
    pub fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let s = c.conv(&self.conv, input);
        c.batch_norm(s);
        c.activation(self.activation, s);
        s
    }
}

fn named<T>(c: &mut Cost, name: impl Into<String>, f: impl FnOnce(&mut Cost) -> T) -> T {
    c.enter(name);
    let r = f(c);
    c.exit();
    r
}

impl ResNet {
    pub fn cost(&self, c: &mut Cost, input: Shape) -> (Shape, Shape) {
        let mut s = input;
        for (i, st) in self.stem.iter().enumerate() {
            s = named(c, format!("stem{i}"), |c| st.cost(c, s));
        }
        let pooled = [s[0], s[1], (s[2] - 1) / 2 + 1, (s[3] - 1) / 2 + 1];
        named(c, "maxpool", |c| c.pool(s, pooled));
        let mut s = pooled;
        let mut c3 = s;
        for (li, layer) in [&self.layer1, &self.layer2, &self.layer3, &self.layer4]
            .into_iter()
            .enumerate()
        {
            for (bi, block) in layer.blocks.iter().enumerate() {
                s = named(c, format!("layer{}.{bi}", li + 1), |c| block.cost(c, s));
            }
            if li == 2 {
                c3 = s;
            }
        }
        (c3, s)
    }
}

impl Block {
    pub fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let (out, down) = match self {
            Block::Basic(b) => {
                let s = named(c, "conv1", |c| b.conv1.cost(c, input));
                (named(c, "conv2", |c| b.conv2.cost(c, s)), &b.downsample)
            }
            Block::Bottleneck(b) => {
                let s = named(c, "conv1", |c| b.conv1.cost(c, input));
                let s = named(c, "conv2", |c| b.conv2.cost(c, s));
                (named(c, "conv3", |c| b.conv3.cost(c, s)), &b.downsample)
            }
        };
        if let Some(d) = down {
            named(c, "downsample", |c| d.cost(c, input));
        }
        // The ReLU after the residual addition.
        c.activation(Activation::Relu, out);
        out
    }
}

impl InvertedResidual {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        // The official variant's zero padding costs no arithmetic, but the expand layer then
        // runs on the padded map.
        let p = self.input_padding;
        let mut s = [input[0], input[1], input[2] + 2 * p, input[3] + 2 * p];
        if let Some(e) = &self.expand {
            s = named(c, "expand", |c| e.cost(c, s));
        }
        let s = named(c, "depthwise", |c| self.depthwise.cost(c, s));
        named(c, "project", |c| self.project.cost(c, s))
    }
}

impl MobileNetV2 {
    pub fn cost(&self, c: &mut Cost, input: Shape) -> (Shape, Shape) {
        let mut s = named(c, "stem", |c| self.stem.cost(c, input));
        let mut aux = s;
        for (i, b) in self.blocks.iter().enumerate() {
            s = named(c, format!("block{}", i + 1), |c| b.cost(c, s));
            if i + 1 == 13 {
                aux = s;
            }
        }
        (aux, s)
    }
}

impl HighResolutionModule {
    fn cost(&self, c: &mut Cost, inputs: Vec<Shape>) -> Vec<Shape> {
        let mut ys = Vec::new();
        for (bi, (branch, x)) in self.branches.iter().zip(inputs).enumerate() {
            let mut s = x;
            for (k, b) in branch.iter().enumerate() {
                s = named(c, format!("branch{bi}.{k}"), |c| b.cost(c, s));
            }
            ys.push(s);
        }
        if ys.len() == 1 {
            return ys;
        }
        let mut outs = Vec::new();
        for (to, paths) in self.fuse.iter().enumerate() {
            let target = ys[to];
            for (from, path) in paths.iter().enumerate() {
                named(c, format!("fuse{to}.{from}"), |c| match path {
                    None => {}
                    Some(FusePath::Up(conv)) => {
                        let s = conv.cost(c, ys[from]);
                        c.resize([s[0], s[1], target[2], target[3]]);
                    }
                    Some(FusePath::Down(steps)) => {
                        let mut s = ys[from];
                        for st in steps {
                            s = st.cost(c, s);
                        }
                    }
                });
            }
            c.activation(Activation::Relu, target);
            outs.push(target);
        }
        outs
    }
}

impl HrNet {
    pub fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let mut s = input;
        for (i, st) in self.stem.iter().enumerate() {
            s = named(c, format!("stem{i}"), |c| st.cost(c, s));
        }
        for (k, b) in self.layer1.iter().enumerate() {
            s = named(c, format!("layer1.{k}"), |c| b.cost(c, s));
        }
        let mut xs = vec![s];
        for (si, (t, stage)) in self.transitions.iter().zip(&self.stages).enumerate() {
            let last = *xs.last().unwrap();
            xs = t
                .paths
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let input = if i < xs.len() { xs[i] } else { last };
                    match p {
                        Some(conv) => named(c, format!("transition{}.{i}", si + 1), |c| conv.cost(c, input)),
                        None => input,
                    }
                })
                .collect();
            for (mi, m) in stage.iter().enumerate() {
                xs = named(c, format!("stage{}.{mi}", si + 2), |c| m.cost(c, xs.clone()));
            }
        }
        let top = xs[0];
        let mut channels = 0;
        for (i, x) in xs.iter().enumerate() {
            if i > 0 {
                named(c, format!("upsample{i}"), |c| c.resize([x[0], x[1], top[2], top[3]]));
            }
            channels += x[1];
        }
        [top[0], channels, top[2], top[3]]
    }
}

impl PointwiseHead {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let s = named(c, "conv", |c| self.conv.cost(c, input));
        named(c, "classifier", |c| c.conv(&self.classifier, s))
    }
}

impl ClassifierBlock {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let s = named(c, "conv", |c| self.conv.cost(c, input));
        named(c, "classifier", |c| c.conv(&self.classifier, s))
    }
}

impl Aspp {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let s = named(c, "branch1x1", |c| self.branch1x1.cost(c, input));
        for (i, a) in self.atrous.iter().enumerate() {
            named(c, format!("atrous{i}"), |c| a.cost(c, input));
        }
        let pooled = [input[0], input[1], 1, 1];
        named(c, "pooling", |c| {
            c.pool(input, pooled);
            let p = self.pooling.cost(c, pooled);
            c.resize([p[0], p[1], input[2], input[3]]);
        });
        let cat = [s[0], s[1] * 5, s[2], s[3]];
        named(c, "project", |c| self.project.cost(c, cat))
    }
}

impl PspHead {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let mut channels = input[1];
        for (stage, &b) in self.stages.iter().zip(&self.bins) {
            named(c, format!("ppm{b}"), |c| {
                let pooled = [input[0], input[1], b, b];
                c.pool(input, pooled);
                let s = stage.cost(c, pooled);
                c.resize([s[0], s[1], input[2], input[3]]);
                channels += s[1];
            });
        }
        named(c, "cls", |c| self.cls.cost(c, [input[0], channels, input[2], input[3]]))
    }
}

impl PositionAttention {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let [b, ch, h, w] = input;
        let n = h * w;
        named(c, "query", |c| c.conv(&self.query, input));
        named(c, "key", |c| c.conv(&self.key, input));
        named(c, "value", |c| c.conv(&self.value, input));
        c.matmul(b, n, ch / 8, n);
        c.record("softmax", &[b, n, n], (b * n * n) as u64);
        c.matmul(b, ch, n, n);
        input
    }
}

impl ChannelAttention {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let [b, ch, h, w] = input;
        c.matmul(b, ch, h * w, ch);
        c.record("softmax", &[b, ch, ch], (b * ch * ch) as u64);
        c.matmul(b, ch, ch, h * w);
        input
    }
}

impl DanetHead {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        let s = named(c, "reduce_position", |c| self.reduce_position.cost(c, input));
        named(c, "position", |c| self.position.cost(c, s));
        named(c, "after_position", |c| self.after_position.cost(c, s));
        let s = named(c, "reduce_channel", |c| self.reduce_channel.cost(c, input));
        named(c, "channel", |c| self.channel.cost(c, s));
        let s = named(c, "after_channel", |c| self.after_channel.cost(c, s));
        named(c, "classifier", |c| c.conv(&self.classifier, s))
    }
}

impl Decoder {
    fn cost(&self, c: &mut Cost, input: Shape) -> Shape {
        match self {
            Decoder::Upsampling(b) => b.cost(c, input),
            Decoder::DeepLabV3(d) => {
                let s = named(c, "aspp", |c| d.aspp.cost(c, input));
                named(c, "cls", |c| d.cls.cost(c, s))
            }
            Decoder::PspNet(p) => p.cost(c, input),
            Decoder::DaNet(d) => d.cost(c, input),
            Decoder::Pointwise(p) => p.cost(c, input),
        }
    }
}

/// Which parts of the network a count covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum CostScope {
    /// What memseg runs at inference: no aux head.
    Inference,
    /// What the official code's ptflops figures cover: its DeepLabv3 class (which also serves the
    /// "Upsampling" rows) computes the aux head in eval mode too, and so does its DANet class
    /// with memory (`danet_mem.py` calls `self.aux(x3)` outside its training branch); its PSPNet,
    /// plain DANet and HRNet classes do not. The paper's figures follow this.
    Official,
}

impl Segmentor {
    /// The multiply-accumulates of one inference forward at batch 1 and `input` = [H, W].
    pub fn cost(&self, input: [usize; 2]) -> Cost {
        self.cost_in(input, CostScope::Inference)
    }

    pub fn cost_in(&self, input: [usize; 2], scope: CostScope) -> Cost {
        let mut c = Cost::default();
        let x = [1, 3, input[0], input[1]];
        let (aux_in, features) = named(&mut c, "encoder", |c| match &self.encoder {
            Encoder::ResNet(e) => e.cost(c, x),
            Encoder::MobileNetV2(e) => e.cost(c, x),
            Encoder::HrNet(e) => {
                let f = e.cost(c, x);
                (f, f)
            }
        });
        if let Some(m) = &self.memory {
            let [b, d, h, w] = features;
            let (n, k) = (b * h * w, m.num_items());
            named(&mut c, "memory", |c| {
                c.record("normalize", &features, 2 * (n * d) as u64);
                c.matmul(1, n, d, k);
                c.record("softmax", &[n, k], (n * k) as u64);
                c.matmul(1, n, k, d);
                c.record("scale_add", &features, 2 * (n * d) as u64);
            });
            c.memory_similarity = (n * d * k) as u64;
        }
        let logits = named(&mut c, "decoder", |c| self.decoder.cost(c, features));
        named(&mut c, "upsample", |c| c.resize([1, logits[1], input[0], input[1]]));
        let official_runs_aux = match self.decoder {
            Decoder::Upsampling(_) | Decoder::DeepLabV3(_) => true,
            Decoder::DaNet(_) => self.memory.is_some(),
            _ => false,
        };
        if let (CostScope::Official, true, Some(aux)) = (scope, official_runs_aux, &self.aux) {
            named(&mut c, "aux", |c| {
                let s = aux.cost(c, aux_in);
                c.resize([1, s[1], input[0], input[1]]);
            });
        }
        c
    }
}
