//! A frozen memseg network compiled from its Burn module: every ConvBn becomes one [`Conv`] with
//! the BatchNorm folded in, the memory items and gamma become constants, and the forward pass
//! mirrors the Burn one operator for operator, on NHWC maps.

use crate::conv::{Act, Conv, WinogradPolicy};
use crate::exec::{Exec, Native};
use crate::inverted_residual::InvertedResidual;
use crate::memory_read::MemoryRead;
use crate::ops;
use crate::quant::{self, ActQuant, Calibration, Recorder};
use crate::tensor::Feat;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use memseg_models::Segmentor;
use memseg_models::heads::{ClassifierBlock, Decoder};
use memseg_models::hrnet::{FusePath, HrNet};
use memseg_models::layers::{Activation, ConvBn};
use memseg_models::resnet::{Block, ResNet};
use memseg_models::segmentor::Encoder;
use memseg_models::segmentor::LOGIT_ALIGN_CORNERS;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

/// What every convolution of one model is compiled with.
struct Compiler {
    winograd: WinogradPolicy,
}

impl Compiler {
    fn conv(&self, c: &Conv2d, affine: Option<(&[f32], &[f32])>, act: Act) -> Conv {
        let w = c.weight.val();
        let [cout, per_group, kh, kw] = w.dims();
        assert_eq!(kh, kw, "square kernels only");
        let pad = match &c.padding {
            PaddingConfig2d::Explicit(top, ..) => *top,
            _ => c.dilation[0] * (kh - 1) / 2,
        };
        let bias = c.bias.as_ref().map(|b| values(b.val()));
        Conv::new(
            &values(w),
            bias.as_deref(),
            (cout, per_group * c.groups, kh),
            c.groups,
            c.stride[0],
            c.dilation[0],
            pad,
            affine,
            act,
            self.winograd,
        )
    }

    /// ConvBn with the BatchNorm (eval mode: running statistics) folded into the convolution.
    fn convbn(&self, cb: &ConvBn) -> Conv {
        let bn = &cb.bn;
        let (gamma, beta) = (values(bn.gamma.val()), values(bn.beta.val()));
        let (mean, var) = (values(bn.running_mean.value()), values(bn.running_var.value()));
        let scale: Vec<f32> = gamma
            .iter()
            .zip(&var)
            .map(|(g, v)| g / (v + bn.epsilon as f32).sqrt())
            .collect();
        let shift: Vec<f32> = beta
            .iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((b, m), s)| b - m * s)
            .collect();
        self.conv(&cb.conv, Some((&scale, &shift)), act_of(cb.activation))
    }
}

fn act_of(a: Activation) -> Act {
    match a {
        Activation::None => Act::None,
        Activation::Relu => Act::Relu,
        Activation::Relu6 => Act::Relu6,
    }
}

enum FastBlock {
    Basic {
        conv1: Conv,
        conv2: Conv,
        downsample: Option<Conv>,
    },
    Bottleneck {
        conv1: Conv,
        conv2: Conv,
        conv3: Conv,
        downsample: Option<Conv>,
    },
}

impl FastBlock {
    fn new(cx: &Compiler, b: &Block) -> Self {
        match b {
            Block::Basic(b) => FastBlock::Basic {
                conv1: cx.convbn(&b.conv1),
                conv2: cx.convbn(&b.conv2),
                downsample: b.downsample.as_ref().map(|c| cx.convbn(c)),
            },
            Block::Bottleneck(b) => FastBlock::Bottleneck {
                conv1: cx.convbn(&b.conv1),
                conv2: cx.convbn(&b.conv2),
                conv3: cx.convbn(&b.conv3),
                downsample: b.downsample.as_ref().map(|c| cx.convbn(c)),
            },
        }
    }

    fn forward<E: Exec>(&self, e: &mut E, x: E::T) -> E::T {
        let (y, downsample) = match self {
            FastBlock::Basic {
                conv1,
                conv2,
                downsample,
            } => {
                let h = e.conv(conv1, &x);
                (e.conv(conv2, &h), downsample)
            }
            FastBlock::Bottleneck {
                conv1,
                conv2,
                conv3,
                downsample,
            } => {
                let h = e.conv(conv1, &x);
                let h = e.conv(conv2, &h);
                (e.conv(conv3, &h), downsample)
            }
        };
        let skip = match downsample {
            Some(d) => e.conv(d, &x),
            None => x,
        };
        let y = e.add(y, &skip);
        e.relu(y)
    }
}

fn run_blocks<E: Exec>(e: &mut E, blocks: &[FastBlock], mut x: E::T) -> E::T {
    for b in blocks {
        x = b.forward(e, x);
    }
    x
}

struct FastResNet {
    stem: Vec<Conv>,
    stages: [Vec<FastBlock>; 4],
}

enum FastFuse {
    Identity,
    Up(Conv),
    Down(Vec<Conv>),
}

struct FastHrModule {
    branches: Vec<Vec<FastBlock>>,
    fuse: Vec<Vec<FastFuse>>,
}

struct FastHrNet {
    stem: Vec<Conv>,
    layer1: Vec<FastBlock>,
    transitions: Vec<Vec<Option<Conv>>>,
    stages: Vec<Vec<FastHrModule>>,
}

#[allow(clippy::large_enum_variant)]
enum FastEncoder {
    ResNet(FastResNet),
    MobileNetV2 { stem: Conv, blocks: Vec<InvertedResidual> },
    HrNet(FastHrNet),
}

struct FastClassifier {
    conv: Conv,
    classifier: Conv,
}

impl FastClassifier {
    fn new(cx: &Compiler, c: &ClassifierBlock) -> Self {
        Self {
            conv: cx.convbn(&c.conv),
            classifier: cx.conv(&c.classifier, None, Act::None),
        }
    }

    fn forward<E: Exec>(&self, e: &mut E, x: &E::T) -> E::T {
        let h = e.conv(&self.conv, x);
        e.conv(&self.classifier, &h)
    }
}

// One decoder per model, built once: boxing the larger variants would buy nothing.
#[allow(clippy::large_enum_variant)]
enum FastDecoder {
    Classifier(FastClassifier),
    DeepLabV3 {
        branch1x1: Conv,
        atrous: Vec<Conv>,
        pooling: Conv,
        project: Conv,
        cls: FastClassifier,
    },
    PspNet {
        stages: Vec<(usize, Conv)>,
        cls: FastClassifier,
    },
    DaNet {
        reduce_position: Conv,
        reduce_channel: Conv,
        query: Conv,
        key: Conv,
        value: Conv,
        position_gamma: f32,
        channel_gamma: f32,
        after_position: Conv,
        after_channel: Conv,
        classifier: Conv,
    },
    Pointwise {
        conv: Conv,
        classifier: Conv,
    },
}

/// A compiled network: weights in, mask out.
pub struct FastModel {
    encoder: FastEncoder,
    memory: Option<MemoryRead>,
    decoder: FastDecoder,
    pub classes: usize,
}

fn scalar(p: &burn::module::Param<Tensor<1>>) -> f32 {
    values(p.val())[0]
}

impl FastModel {
    /// Compiles a Burn model (its eval-mode behaviour: BN running statistics, no dropout) with
    /// the default Winograd policy, [`WinogradPolicy::Auto`].
    pub fn compile(model: &Segmentor) -> Self {
        Self::compile_with(model, WinogradPolicy::Auto)
    }

    /// [`FastModel::compile`] with an explicit Winograd policy (`Off` for the ONNX exporter).
    pub fn compile_with(model: &Segmentor, winograd: WinogradPolicy) -> Self {
        let cx = &Compiler { winograd };
        // Each operator allocates its output map (tens of MB at 688x512): freed ones are reused.
        memseg_nn::alloc::keep_freed_memory();
        let encoder = match &model.encoder {
            Encoder::ResNet(r) => FastEncoder::ResNet(compile_resnet(cx, r)),
            Encoder::MobileNetV2(m) => FastEncoder::MobileNetV2 {
                stem: cx.convbn(&m.stem),
                blocks: m
                    .blocks
                    .iter()
                    .map(|b| InvertedResidual {
                        expand: b.expand.as_ref().map(|c| cx.convbn(c)),
                        depthwise: cx.convbn(&b.depthwise),
                        project: cx.convbn(&b.project),
                        residual: b.residual,
                        input_padding: b.input_padding,
                    })
                    .collect(),
            },
            Encoder::HrNet(h) => FastEncoder::HrNet(compile_hrnet(cx, h)),
        };
        let memory = model.memory.as_ref().map(|m| {
            let items = m.items.val();
            let [k, d] = items.dims();
            MemoryRead::new(values(items), k, d, scalar(&m.gamma), m.options.normalize_query)
        });
        let decoder = match &model.decoder {
            Decoder::Upsampling(c) => FastDecoder::Classifier(FastClassifier::new(cx, c)),
            Decoder::DeepLabV3(d) => FastDecoder::DeepLabV3 {
                branch1x1: cx.convbn(&d.aspp.branch1x1),
                atrous: d.aspp.atrous.iter().map(|c| cx.convbn(c)).collect(),
                pooling: cx.convbn(&d.aspp.pooling),
                project: cx.convbn(&d.aspp.project),
                cls: FastClassifier::new(cx, &d.cls),
            },
            Decoder::PspNet(p) => FastDecoder::PspNet {
                stages: p
                    .bins
                    .iter()
                    .copied()
                    .zip(p.stages.iter().map(|c| cx.convbn(c)))
                    .collect(),
                cls: FastClassifier::new(cx, &p.cls),
            },
            Decoder::DaNet(d) => FastDecoder::DaNet {
                reduce_position: cx.convbn(&d.reduce_position),
                reduce_channel: cx.convbn(&d.reduce_channel),
                query: cx.conv(&d.position.query, None, Act::None),
                key: cx.conv(&d.position.key, None, Act::None),
                value: cx.conv(&d.position.value, None, Act::None),
                position_gamma: scalar(&d.position.gamma),
                channel_gamma: scalar(&d.channel.gamma),
                after_position: cx.convbn(&d.after_position),
                after_channel: cx.convbn(&d.after_channel),
                classifier: cx.conv(&d.classifier, None, Act::None),
            },
            Decoder::Pointwise(p) => FastDecoder::Pointwise {
                conv: cx.convbn(&p.conv),
                classifier: cx.conv(&p.classifier, None, Act::None),
            },
        };
        Self {
            encoder,
            memory,
            decoder,
            classes: model.classes,
        }
    }

    /// Every convolution of the network, in a fixed order (the order of a
    /// [`Calibration`]'s ranges).
    pub fn convs_mut(&mut self) -> Vec<&mut Conv> {
        let mut all: Vec<&mut Conv> = Vec::new();
        fn blocks<'a>(all: &mut Vec<&'a mut Conv>, bs: &'a mut [FastBlock]) {
            for b in bs {
                match b {
                    FastBlock::Basic {
                        conv1,
                        conv2,
                        downsample,
                    } => all.extend([conv1, conv2].into_iter().chain(downsample.as_mut())),
                    FastBlock::Bottleneck {
                        conv1,
                        conv2,
                        conv3,
                        downsample,
                    } => all.extend([conv1, conv2, conv3].into_iter().chain(downsample.as_mut())),
                }
            }
        }
        match &mut self.encoder {
            FastEncoder::ResNet(r) => {
                all.extend(r.stem.iter_mut());
                for s in &mut r.stages {
                    blocks(&mut all, s);
                }
            }
            FastEncoder::MobileNetV2 { stem, blocks } => {
                all.push(stem);
                for b in blocks {
                    all.extend(b.expand.as_mut());
                    all.push(&mut b.depthwise);
                    all.push(&mut b.project);
                }
            }
            FastEncoder::HrNet(h) => {
                all.extend(h.stem.iter_mut());
                blocks(&mut all, &mut h.layer1);
                for t in &mut h.transitions {
                    all.extend(t.iter_mut().flatten());
                }
                for m in h.stages.iter_mut().flatten() {
                    for b in &mut m.branches {
                        blocks(&mut all, b);
                    }
                    for path in m.fuse.iter_mut().flatten() {
                        match path {
                            FastFuse::Identity => {}
                            FastFuse::Up(c) => all.push(c),
                            FastFuse::Down(steps) => all.extend(steps.iter_mut()),
                        }
                    }
                }
            }
        }
        match &mut self.decoder {
            FastDecoder::Classifier(c) => all.extend([&mut c.conv, &mut c.classifier]),
            FastDecoder::DeepLabV3 {
                branch1x1,
                atrous,
                pooling,
                project,
                cls,
            } => {
                all.push(branch1x1);
                all.extend(atrous.iter_mut());
                all.extend([pooling, project, &mut cls.conv, &mut cls.classifier]);
            }
            FastDecoder::PspNet { stages, cls } => {
                all.extend(stages.iter_mut().map(|(_, c)| c));
                all.extend([&mut cls.conv, &mut cls.classifier]);
            }
            FastDecoder::DaNet {
                reduce_position,
                reduce_channel,
                query,
                key,
                value,
                after_position,
                after_channel,
                classifier,
                ..
            } => all.extend([
                reduce_position,
                reduce_channel,
                query,
                key,
                value,
                after_position,
                after_channel,
                classifier,
            ]),
            FastDecoder::Pointwise { conv, classifier } => all.extend([conv, classifier]),
        }
        all
    }

    /// The input range of every dense convolution over `images` (NHWC, normalised as for
    /// [`Self::logits`]), from the f32 network run operator by operator.
    pub fn calibrate<'a>(&mut self, images: impl IntoIterator<Item = &'a Feat>) -> Calibration {
        let mut rec = Recorder::default();
        let mut count = 0;
        for x in images {
            self.run_decoder_logits(&mut rec, x);
            count += 1;
        }
        let in_blocks = self.block_convs_int8();
        let ranges = self
            .convs_mut()
            .into_iter()
            .map(|c| {
                let key = &*c as *const Conv as usize;
                let quantize = in_blocks.get(&key).copied().unwrap_or_else(|| quant::quantizable(c));
                rec.ranges.get(&key).copied().filter(|_| quantize)
            })
            .collect();
        Calibration { ranges, images: count }
    }

    /// Whether each convolution (by address) of the MobileNetV2 blocks runs in int8 in an int8
    /// network: all three layers of the blocks [`int8_block`] takes, so that they pass u8 codes
    /// from layer to layer ([`InvertedResidual::forward_int8`], fused on the large maps), and
    /// none of the others' (the first block, fused with the stem in f32).
    fn block_convs_int8(&self) -> std::collections::HashMap<usize, bool> {
        self.mobilenet_blocks()
            .iter()
            .flat_map(|b| block_conv_keys(b).map(move |key| (key, int8_block(b))))
            .collect()
    }

    /// The convolutions (by address) of the MobileNetV2 blocks that run in int8 only on the
    /// paths where that pays ([`quant::Isa::thin_blocks_pay`]): those whose expand layer is
    /// below [`quant::MIN_REDUCTION`].
    fn thin_block_convs(&self) -> std::collections::HashSet<usize> {
        self.mobilenet_blocks()
            .iter()
            .filter(|b| int8_block(b) && b.expand.as_ref().is_some_and(|e| !quant::quantizable(e)))
            .flat_map(block_conv_keys)
            .collect()
    }

    /// The MobileNetV2 encoder's blocks (none for the other encoders).
    fn mobilenet_blocks(&self) -> &[InvertedResidual] {
        match &self.encoder {
            FastEncoder::MobileNetV2 { blocks, .. } => blocks,
            _ => &[],
        }
    }

    /// Switches every convolution with a range in `calibration` to int8, and the memory read
    /// to its int8 form. The model must be
    /// compiled with [`WinogradPolicy::Off`] (see [`Self::compile_int8`]). `winograd`:
    /// [`WinogradPolicy::Off`] runs every int8 convolution on the direct kernel,
    /// [`WinogradPolicy::F2`] and [`WinogradPolicy::F4`] the stride-1 3x3 ones wide enough as
    /// int8 Winograd F(2x2) (the same outputs, bit for bit), and [`WinogradPolicy::Auto`] does
    /// so only where the int8 kernels' path makes it pay ([`quant::Isa::winograd_pays`]).
    /// The layers switched are those whose int8 form pays on this CPU ([`Int8Layers::Paying`]).
    pub fn apply_calibration(&mut self, calibration: &Calibration, winograd: WinogradPolicy) -> Result<(), String> {
        self.apply_calibration_to(calibration, winograd, Int8Layers::Paying)
    }

    /// [`Self::apply_calibration`] on the layers `layers` names.
    pub fn apply_calibration_to(
        &mut self,
        calibration: &Calibration,
        winograd: WinogradPolicy,
        layers: Int8Layers,
    ) -> Result<(), String> {
        let int8_winograd = match winograd {
            WinogradPolicy::Off => false,
            WinogradPolicy::F2 | WinogradPolicy::F4 => true,
            WinogradPolicy::Auto => quant::Isa::in_use().winograd_pays(),
        };
        // The thin blocks stay f32 where their int8 form does not pay (their ranges are kept in
        // the calibration, so that a file serves every CPU).
        let thin = if layers == Int8Layers::Calibrated || quant::Isa::in_use().thin_blocks_pay() {
            std::collections::HashSet::new()
        } else {
            self.thin_block_convs()
        };
        // Where int8 loses to f32 Winograd F(4x4), those layers stay f32 in that form (with
        // the default policies only: a policy asked for is kept as asked).
        let keep_f4 = layers == Int8Layers::Paying
            && winograd == WinogradPolicy::Auto
            && !quant::Isa::in_use().int8_beats_winograd_f4();
        let mut convs = self.convs_mut();
        if convs.len() != calibration.ranges.len() {
            return Err(format!(
                "the calibration has {} convolutions, the network {}",
                calibration.ranges.len(),
                convs.len()
            ));
        }
        for (i, (c, r)) in convs.iter_mut().zip(&calibration.ranges).enumerate() {
            let Some((lo, hi)) = *r else { continue };
            if thin.contains(&(&**c as *const Conv as usize)) {
                continue;
            }
            if keep_f4
                && c.cin * c.cout <= quant::MAX_KEPT_F4_CHANNELS
                && c.f32_winograd_tile(WinogradPolicy::Auto) == Some(crate::winograd::Tile::F4)
            {
                c.switch_to_winograd(crate::winograd::Tile::F4);
                continue;
            }
            if !(quant::int8_capable(c) || c.depthwise) || c.winograd.is_some() {
                return Err(format!("convolution {i} has a range but cannot be quantised"));
            }
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(format!("convolution {i}: bad range [{lo}, {hi}]"));
            }
            c.quantize(ActQuant::from_range(lo, hi), int8_winograd);
        }
        drop(convs);
        // The read's codes have fixed scales (see `memory_read::Int8Read`): no range needed.
        if let Some(m) = &mut self.memory {
            m.quantize();
        }
        Ok(())
    }

    /// The int8 network: compiled without f32 Winograd, its dense convolutions quantised by
    /// `calibration`, int8 Winograd as `winograd` says ([`Self::apply_calibration`]).
    pub fn compile_int8(
        model: &Segmentor,
        calibration: &Calibration,
        winograd: WinogradPolicy,
    ) -> Result<Self, String> {
        Self::compile_int8_to(model, calibration, winograd, Int8Layers::Paying)
    }

    /// [`Self::compile_int8`] with the layers `layers` names in int8.
    pub fn compile_int8_to(
        model: &Segmentor,
        calibration: &Calibration,
        winograd: WinogradPolicy,
        layers: Int8Layers,
    ) -> Result<Self, String> {
        let mut m = Self::compile_with(model, WinogradPolicy::Off);
        m.apply_calibration_to(calibration, winograd, layers)?;
        Ok(m)
    }

    /// The encoder's output on `x`: the memory read's input, for timing the read by itself.
    pub fn encoder_features(&self, x: &Feat) -> Feat {
        self.encode(&mut Native, x)
    }

    /// The memory read (`None` without memory).
    pub fn memory_read(&self) -> Option<&MemoryRead> {
        self.memory.as_ref()
    }

    /// The item each encoder position addresses most, in (n, y, x) order at the encoder's
    /// resolution (`None` without memory): what `Segmentor::addressing` gives, on this runtime.
    pub fn memory_addressing(&self, x: &Feat) -> Option<Vec<u32>> {
        let m = self.memory.as_ref()?;
        Some(m.nearest(&self.encode(&mut Native, x)))
    }

    /// Logits at the input size, NHWC, and (with memory) the item each encoder position
    /// addresses most: [`Self::logits`] and [`Self::memory_addressing`] from one encoder pass.
    pub fn logits_and_addressing(&self, x: &Feat) -> (Feat, Option<Vec<u32>>) {
        let e = &mut Native;
        let f = self.encode(e, x);
        let addressing = self.memory.as_ref().map(|m| m.nearest(&f));
        let d = self.read_and_decode(e, f);
        (e.resize_like(&d, x, LOGIT_ALIGN_CORNERS), addressing)
    }

    /// Logits at feature resolution (before the final upsampling), NHWC.
    pub fn decoder_logits(&self, x: &Feat) -> Feat {
        self.run_decoder_logits(&mut Native, x)
    }

    /// Logits at the input size, NHWC (the Burn model's `forward`).
    pub fn logits(&self, x: &Feat) -> Feat {
        self.run_logits(&mut Native, x)
    }

    /// The mask: the final upsampling fused with the argmax.
    pub fn predict(&self, x: &Feat) -> Vec<u8> {
        let d = self.decoder_logits(x);
        crate::profile::timed(
            || "final resize + argmax".into(),
            || ops::resize_argmax(&d, x.h, x.w, LOGIT_ALIGN_CORNERS),
        )
    }

    pub(crate) fn run_logits<E: Exec>(&self, e: &mut E, x: &E::T) -> E::T {
        let d = self.run_decoder_logits(e, x);
        e.resize_like(&d, x, LOGIT_ALIGN_CORNERS)
    }

    pub(crate) fn run_decoder_logits<E: Exec>(&self, e: &mut E, x: &E::T) -> E::T {
        let f = self.encode(e, x);
        self.read_and_decode(e, f)
    }

    /// Decoder logits from encoder features: the memory read (with memory), then the decoder.
    fn read_and_decode<E: Exec>(&self, e: &mut E, f: E::T) -> E::T {
        let g = match &self.memory {
            Some(m) => e.memory_read(m, f),
            None => f,
        };
        self.decode(e, &g)
    }

    /// The decoder's name when the network can only be exported at a fixed input size.
    pub fn needs_fixed_size(&self) -> Option<&'static str> {
        match self.decoder {
            FastDecoder::PspNet { .. } => Some("PSPNet (its pooling bins depend on the input size)"),
            _ => None,
        }
    }

    fn encode<E: Exec>(&self, e: &mut E, x: &E::T) -> E::T {
        match &self.encoder {
            FastEncoder::ResNet(r) => {
                let mut x = e.conv(&r.stem[0], x);
                for s in &r.stem[1..] {
                    x = e.conv(s, &x);
                }
                let mut x = e.max_pool_3x3_s2(&x);
                for stage in &r.stages {
                    x = run_blocks(e, stage, x);
                }
                x
            }
            FastEncoder::MobileNetV2 { stem, blocks } => {
                let (first, rest) = blocks.split_first().expect("MobileNetV2 has blocks");
                let mut x = e.stem_and_block(stem, first, x);
                for b in rest {
                    x = e.inverted_residual(b, x);
                }
                x
            }
            FastEncoder::HrNet(h) => hrnet_forward(e, h, x),
        }
    }

    fn decode<E: Exec>(&self, e: &mut E, x: &E::T) -> E::T {
        match &self.decoder {
            FastDecoder::Classifier(c) => c.forward(e, x),
            FastDecoder::DeepLabV3 {
                branch1x1,
                atrous,
                pooling,
                project,
                cls,
            } => {
                let mut parts = vec![e.conv(branch1x1, x)];
                for a in atrous {
                    parts.push(e.conv(a, x));
                }
                let pooled = e.adaptive_avg_pool(x, 1);
                let pooled = e.conv(pooling, &pooled);
                parts.push(e.resize_like(&pooled, x, true));
                let cat = e.concat(&parts);
                let projected = e.conv(project, &cat);
                cls.forward(e, &projected)
            }
            FastDecoder::PspNet { stages, cls } => {
                let mut parts = vec![x.clone()];
                for (bins, conv) in stages {
                    let pooled = e.adaptive_avg_pool(x, *bins);
                    let pooled = e.conv(conv, &pooled);
                    parts.push(e.resize_like(&pooled, x, true));
                }
                let cat = e.concat(&parts);
                cls.forward(e, &cat)
            }
            FastDecoder::DaNet {
                reduce_position,
                reduce_channel,
                query,
                key,
                value,
                position_gamma,
                channel_gamma,
                after_position,
                after_channel,
                classifier,
            } => {
                let p = e.conv(reduce_position, x);
                let (q, k, v) = (e.conv(query, &p), e.conv(key, &p), e.conv(value, &p));
                let pa = e.position_attention(&q, &k, &v, &p, *position_gamma);
                let sa = e.conv(after_position, &pa);
                let c = e.conv(reduce_channel, x);
                let ca = e.channel_attention(&c, *channel_gamma);
                let sc = e.conv(after_channel, &ca);
                let sum = e.add(sa, &sc);
                e.conv(classifier, &sum)
            }
            FastDecoder::Pointwise { conv, classifier } => {
                let h = e.conv(conv, x);
                e.conv(classifier, &h)
            }
        }
    }
}

fn compile_resnet(cx: &Compiler, r: &ResNet) -> FastResNet {
    let stage = |s: &memseg_models::resnet::Stage| s.blocks.iter().map(|b| FastBlock::new(cx, b)).collect();
    FastResNet {
        stem: r.stem.iter().map(|c| cx.convbn(c)).collect(),
        stages: [stage(&r.layer1), stage(&r.layer2), stage(&r.layer3), stage(&r.layer4)],
    }
}

fn compile_hrnet(cx: &Compiler, h: &HrNet) -> FastHrNet {
    FastHrNet {
        stem: h.stem.iter().map(|c| cx.convbn(c)).collect(),
        layer1: h.layer1.iter().map(|b| FastBlock::new(cx, b)).collect(),
        transitions: h
            .transitions
            .iter()
            .map(|t| t.paths.iter().map(|p| p.as_ref().map(|c| cx.convbn(c))).collect())
            .collect(),
        stages: h
            .stages
            .iter()
            .map(|stage| {
                stage
                    .iter()
                    .map(|m| FastHrModule {
                        branches: m
                            .branches
                            .iter()
                            .map(|b| b.iter().map(|b| FastBlock::new(cx, b)).collect())
                            .collect(),
                        fuse: m
                            .fuse
                            .iter()
                            .map(|paths| {
                                paths
                                    .iter()
                                    .map(|p| match p {
                                        None => FastFuse::Identity,
                                        Some(FusePath::Up(c)) => FastFuse::Up(cx.convbn(c)),
                                        Some(FusePath::Down(steps)) => {
                                            FastFuse::Down(steps.iter().map(|c| cx.convbn(c)).collect())
                                        }
                                    })
                                    .collect()
                            })
                            .collect(),
                    })
                    .collect()
            })
            .collect(),
    }
}

fn hrnet_forward<E: Exec>(e: &mut E, h: &FastHrNet, x: &E::T) -> E::T {
    let align = memseg_models::hrnet::ALIGN_CORNERS;
    let mut x = e.conv(&h.stem[0], x);
    for s in &h.stem[1..] {
        x = e.conv(s, &x);
    }
    let mut xs = vec![run_blocks(e, &h.layer1, x)];
    for (t, stage) in h.transitions.iter().zip(&h.stages) {
        let last = xs.last().expect("a branch").clone();
        xs = t
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let input = if i < xs.len() { &xs[i] } else { &last };
                match p {
                    Some(c) => e.conv(c, input),
                    None => input.clone(),
                }
            })
            .collect();
        for m in stage {
            let ys: Vec<E::T> = m
                .branches
                .iter()
                .zip(std::mem::take(&mut xs))
                .map(|(b, x)| run_blocks(e, b, x))
                .collect();
            if ys.len() == 1 {
                xs = ys;
                continue;
            }
            xs = m
                .fuse
                .iter()
                .enumerate()
                .map(|(to, paths)| {
                    let mut sum: Option<E::T> = None;
                    for (from, path) in paths.iter().enumerate() {
                        let y = match path {
                            FastFuse::Identity => ys[from].clone(),
                            FastFuse::Up(c) => {
                                let y = e.conv(c, &ys[from]);
                                e.resize_like(&y, &ys[to], align)
                            }
                            FastFuse::Down(steps) => {
                                let mut y = e.conv(&steps[0], &ys[from]);
                                for s in &steps[1..] {
                                    y = e.conv(s, &y);
                                }
                                y
                            }
                        };
                        sum = Some(match sum {
                            Some(s) => e.add(s, &y),
                            None => y,
                        });
                    }
                    let s = sum.expect("at least one branch");
                    e.relu(s)
                })
                .collect();
        }
    }
    let ups: Vec<E::T> = xs
        .iter()
        .enumerate()
        .map(|(i, x)| {
            if i == 0 {
                x.clone()
            } else {
                e.resize_like(x, &xs[0], align)
            }
        })
        .collect();
    e.concat(&ups)
}

/// Whether a MobileNetV2 block runs in int8 in an int8 network: it has an expand layer that
/// can ([`quant::int8_capable`]: the thin ones of the large maps run fused on codes) and a
/// projection wide enough.
fn int8_block(b: &InvertedResidual) -> bool {
    b.expand.as_ref().is_some_and(quant::int8_capable) && quant::quantizable(&b.project)
}

/// The addresses of a block's convolutions (the keys of the calibration's bookkeeping).
fn block_conv_keys(b: &InvertedResidual) -> impl Iterator<Item = usize> + '_ {
    b.expand
        .iter()
        .chain([&b.depthwise, &b.project])
        .map(|c| c as *const Conv as usize)
}

/// Which of a calibration's layers [`FastModel::apply_calibration_to`] switches to int8.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Int8Layers {
    /// Those whose int8 form pays on this CPU's int8 path: MobileNetV2's thin blocks only where
    /// it has VNNI ([`quant::Isa::thin_blocks_pay`]); on AVX2 without VNNI, stride-1 3x3 layers
    /// of up to [`quant::MAX_KEPT_F4_CHANNELS`] stay in f32 Winograd F(4x4)
    /// ([`quant::Isa::int8_beats_winograd_f4`]). What the int8 engine runs.
    Paying,
    /// Every layer the calibration has a range for, on every CPU: what the QDQ export writes.
    Calibrated,
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use memseg_models::formula::fill_by_formula;
    use memseg_models::{BuildOptions, lookup};

    /// An int8 MobileNetV2 runs its thin blocks (expand layers of [`quant::MIN_FUSED_EXPAND`]
    /// to [`quant::MIN_REDUCTION`] inputs) in int8 exactly where the int8 path says they pay,
    /// and with [`Int8Layers::Calibrated`] everywhere; the other blocks' layers whatever the
    /// path. With the other lib tests this runs again on the AVX2 and SSE2 paths (qemu), where
    /// the thin blocks stay f32.
    #[test]
    fn thin_blocks_follow_the_int8_path() {
        let (spec, _) = lookup("mobilenetv2-os16-upsampling").unwrap();
        let model = fill_by_formula(Segmentor::new(spec, &BuildOptions::new(5), &Device::flex()));
        let x = Feat::new(
            1,
            19,
            23,
            3,
            (0..19 * 23 * 3).map(|i| (i as f32 * 0.37).sin()).collect(),
        );
        let calibration = FastModel::compile_with(&model, WinogradPolicy::Off).calibrate([&x]);
        let pays = quant::Isa::in_use().thin_blocks_pay();
        for layers in [Int8Layers::Paying, Int8Layers::Calibrated] {
            let q = FastModel::compile_int8_to(&model, &calibration, WinogradPolicy::Off, layers).unwrap();
            let FastEncoder::MobileNetV2 { blocks, .. } = &q.encoder else {
                panic!("a MobileNetV2 encoder")
            };
            let want_thin = layers == Int8Layers::Calibrated || pays;
            let mut thin = 0;
            for b in blocks.iter().filter(|b| b.expand.is_some()) {
                let expand = b.expand.as_ref().unwrap();
                let want = expand.cin >= quant::MIN_REDUCTION || want_thin;
                thin += usize::from(expand.cin < quant::MIN_REDUCTION);
                assert_eq!(b.runs_int8(), want, "{layers:?}, {} inputs", expand.cin);
            }
            assert_eq!(thin, 6, "MobileNetV2's thin blocks");
            assert!(q.logits(&x).data.iter().all(|v| v.is_finite()));
        }
    }

    /// On an int8 path that does not beat f32 Winograd F(4x4) (AVX2, portable: the qemu runs
    /// of these tests), the int8 ResNet18 keeps its stride-1 3x3 layers of up to
    /// [`quant::MAX_KEPT_F4_CHANNELS`] in f32 F(4x4), the others int8; on the wider paths, and
    /// with a Winograd policy asked for, every layer with a range is int8. The ASPP's layers
    /// dilated past the Winograd limit run on the direct int8 kernel even where int8 Winograd
    /// pays. Each network stays within quantisation error of the f32 one.
    #[test]
    fn int8_layers_that_lose_to_winograd_f4_stay_f32() {
        let (spec, _) = lookup("resnet18-os16-deeplabv3").unwrap();
        let model = fill_by_formula(Segmentor::new(spec, &BuildOptions::new(5), &Device::flex()));
        let x = Feat::new(
            1,
            37,
            45,
            3,
            (0..37 * 45 * 3).map(|i| (i as f32 * 0.37).sin()).collect(),
        );
        let f32_net = FastModel::compile_with(&model, WinogradPolicy::Auto);
        let want: Vec<f64> = f32_net.logits(&x).data.iter().map(|&v| v as f64).collect();
        let calibration = FastModel::compile_with(&model, WinogradPolicy::Off).calibrate([&x]);
        let beats = quant::Isa::in_use().int8_beats_winograd_f4();
        for policy in [WinogradPolicy::Auto, WinogradPolicy::F2] {
            let mut q = FastModel::compile_int8(&model, &calibration, policy).unwrap();
            let (mut kept, mut int8) = (0, 0);
            for c in q.convs_mut() {
                let stays = !beats
                    && policy == WinogradPolicy::Auto
                    && c.cin * c.cout <= quant::MAX_KEPT_F4_CHANNELS
                    && c.f32_winograd_tile(WinogradPolicy::Auto) == Some(crate::winograd::Tile::F4);
                let (k, s, d) = (c.k, c.stride, c.dilation);
                let shape = format!("{k}x{k} s{s} d{d} {}->{}", c.cin, c.cout);
                if stays {
                    kept += 1;
                    assert!(c.int8.is_none(), "{policy:?} {shape}: int8");
                    assert_eq!(
                        c.winograd.as_ref().map(|w| w.tile),
                        Some(crate::winograd::Tile::F4),
                        "{shape}"
                    );
                } else {
                    int8 += 1;
                    let q = c.int8.as_ref().unwrap_or_else(|| panic!("{policy:?} {shape}: f32"));
                    assert!(!(q.is_winograd() && d > crate::conv::WINOGRAD_MAX_DILATION), "{shape}");
                }
            }
            let expect_kept = if beats || policy != WinogradPolicy::Auto { 0 } else { 7 };
            assert_eq!(kept, expect_kept, "{policy:?}: the 64- and 128-channel 3x3 layers");
            assert!(int8 > 0);
            let case = format!("{policy:?}, {kept} layers kept f32, {int8} int8: logits against f32");
            memseg_nn::compare::assert_close(&case, &q.logits(&x).data, &want, 0.01);
        }
    }
}
