//! Encoder + optional memory + decoder + auxiliary head, assembled from a [`ModelSpec`].

use crate::heads::{Aspp, ClassifierBlock, DanetHead, Decoder, DeepLabV3Head, PointwiseHead, PspHead};
use crate::hrnet::HrNet;
use crate::layers::resize_bilinear;
use crate::mobilenetv2::{MobileNetV2, MobileNetV2Variant};
use crate::registry::{DecoderKind, EncoderKind, ModelSpec};
use crate::resnet::{Depth, ResNet, Stem};
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor};
use memseg_nn::dist::Group;
use memseg_nn::memory::{Memory, MemoryOptions};

#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Encoder {
    ResNet(ResNet),
    MobileNetV2(MobileNetV2),
    HrNet(HrNet),
}

impl Encoder {
    /// (input of the aux head, encoder output).
    pub fn forward(&self, x: Tensor<4>, group: &Group) -> (Tensor<4>, Tensor<4>) {
        match self {
            Encoder::ResNet(e) => e.forward(x, group),
            // HRNet has no aux head; its features stand in for the aux input.
            Encoder::HrNet(e) => {
                let f = e.forward(x, group);
                (f.clone(), f)
            }
            Encoder::MobileNetV2(e) => e.forward(x, group),
        }
    }
}

/// How a [`Segmentor`] is built besides its architecture.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    pub classes: usize,
    /// Number of memory items K (ignored without memory).
    pub memory_items: usize,
    pub memory_options: MemoryOptions,
    /// Build the auxiliary head on the stage before last.
    pub aux_head: bool,
    /// Seed of the memory-item initialisation.
    pub seed: u64,
}

impl BuildOptions {
    pub fn new(classes: usize) -> Self {
        Self {
            classes,
            memory_items: classes,
            memory_options: MemoryOptions::official(),
            aux_head: true,
            seed: 0,
        }
    }
}

#[derive(Module, Debug)]
pub struct Segmentor {
    pub encoder: Encoder,
    pub memory: Option<Memory>,
    pub decoder: Decoder,
    pub aux: Option<ClassifierBlock>,
    #[module(skip)]
    pub spec: ModelSpec,
    #[module(skip)]
    pub classes: usize,
}

/// Everything one training forward produces.
pub struct SegmentorTrainOutput {
    /// Main logits, bilinearly upsampled to the input size.
    pub logits: Tensor<4>,
    /// Auxiliary logits at the input size, when the model has an aux head.
    pub aux_logits: Option<Tensor<4>>,
    /// Triplet and compactness losses and the written items, when the model has memory.
    pub triplet: Option<Tensor<1>>,
    pub compact: Option<Tensor<1>>,
    pub new_items: Option<Tensor<2>>,
    pub assignment: Option<Tensor<1, Int>>,
}

/// The official code upsamples logits with align_corners = True (semseg convention).
pub const LOGIT_ALIGN_CORNERS: bool = true;

impl Segmentor {
    /// Sets every dropout probability of the decoder and the aux head (0 turns dropout off, e.g.
    /// to compare training steps across devices or ranks, which draw different masks).
    pub fn set_dropout(&mut self, prob: f64) {
        let mut layers: Vec<&mut crate::layers::Dropout2d> = Vec::new();
        match &mut self.decoder {
            Decoder::Upsampling(c) => layers.push(&mut c.dropout),
            Decoder::DeepLabV3(d) => {
                layers.push(&mut d.aspp.dropout);
                layers.push(&mut d.cls.dropout);
            }
            Decoder::PspNet(p) => layers.push(&mut p.cls.dropout),
            Decoder::DaNet(d) => layers.push(&mut d.dropout),
            Decoder::Pointwise(_) => {}
        }
        if let Some(a) = &mut self.aux {
            layers.push(&mut a.dropout);
        }
        for d in layers {
            d.prob = prob;
        }
    }
    pub fn new(spec: ModelSpec, options: &BuildOptions, device: &Device) -> Self {
        let resnet = |depth, stem| {
            let (aux, out) = ResNet::channels(depth);
            (
                Encoder::ResNet(ResNet::new(depth, stem, spec.output_stride, device)),
                aux,
                out,
            )
        };
        let (encoder, aux_ch, out_ch) = match spec.encoder {
            EncoderKind::ResNet18 => resnet(Depth::R18, Stem::Torchvision),
            EncoderKind::ResNet50 => resnet(Depth::R50, Stem::Deep),
            EncoderKind::ResNet50Torchvision => resnet(Depth::R50, Stem::Torchvision),
            EncoderKind::MobileNetV2 | EncoderKind::MobileNetV2Official => {
                let variant = if spec.encoder == EncoderKind::MobileNetV2 {
                    MobileNetV2Variant::Torchvision
                } else {
                    MobileNetV2Variant::Official
                };
                (
                    Encoder::MobileNetV2(MobileNetV2::new(spec.output_stride, variant, device)),
                    MobileNetV2::AUX_CHANNELS,
                    MobileNetV2::OUT_CHANNELS,
                )
            }
            EncoderKind::HrNetW48 => {
                assert_eq!(spec.output_stride, 4, "HRNetV2-W48 runs at output stride 4");
                (Encoder::HrNet(HrNet::w48(device)), 0, HrNet::OUT_CHANNELS)
            }
        };
        let classes = options.classes;
        let decoder = match spec.decoder {
            DecoderKind::Upsampling if spec.encoder == EncoderKind::HrNetW48 => {
                Decoder::Pointwise(PointwiseHead::new(out_ch, classes, device))
            }
            DecoderKind::Upsampling => Decoder::Upsampling(ClassifierBlock::new(out_ch, 256, classes, 0.1, device)),
            DecoderKind::DeepLabV3 => {
                let rates = if spec.output_stride == 8 {
                    [12, 24, 36]
                } else {
                    [6, 12, 18]
                };
                Decoder::DeepLabV3(DeepLabV3Head {
                    aspp: Aspp::new(out_ch, rates, device),
                    cls: ClassifierBlock::new(Aspp::CHANNELS, 256, classes, 0.1, device),
                })
            }
            DecoderKind::PspNet => Decoder::PspNet(PspHead::new(out_ch, classes, device)),
            DecoderKind::DaNet => Decoder::DaNet(DanetHead::new(out_ch, classes, device)),
        };
        // The official aux head keeps 256 hidden channels for ResNet and the block's own 96 for
        // MobileNetV2 (docs/reference-facts.md, "Encoders, decoders and where the memory sits").
        let aux_hidden = match spec.encoder {
            EncoderKind::MobileNetV2 | EncoderKind::MobileNetV2Official => aux_ch,
            _ => 256,
        };
        // The official HRNet config sets aux_weight 0 and builds no aux head.
        let aux = (options.aux_head && spec.encoder != EncoderKind::HrNetW48)
            .then(|| ClassifierBlock::new(aux_ch, aux_hidden, classes, 0.1, device));
        let memory = spec.memory.then(|| {
            Memory::new(
                options.memory_items,
                out_ch,
                options.memory_options.clone(),
                options.seed,
                device,
            )
        });
        Self {
            encoder,
            memory,
            decoder,
            aux,
            spec,
            classes,
        }
    }

    /// Inference: logits at the input size (memory read only).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        // Inference reduces across nothing: one rank.
        let (_, features) = self.encoder.forward(x, &Group::solo());
        self.read_and_decode(features, [h, w])
    }

    /// [`Self::forward`]'s logits and [`Self::addressing`]'s items from one encoder pass.
    pub fn forward_and_addressing(&self, x: Tensor<4>) -> (Tensor<4>, Option<Tensor<3, Int>>) {
        let [_, _, h, w] = x.dims();
        let (_, features) = self.encoder.forward(x, &Group::solo());
        let addressing = self.memory.as_ref().map(|m| m.addressing(features.clone()));
        (self.read_and_decode(features, [h, w]), addressing)
    }

    /// Inference logits at `size` from encoder features: the memory read (with memory), the
    /// decoder, the final resize.
    fn read_and_decode(&self, features: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
        let features = match &self.memory {
            Some(m) => m.read(features),
            None => features,
        };
        resize_bilinear(
            self.decoder.forward(features, &Group::solo()),
            size,
            LOGIT_ALIGN_CORNERS,
        )
    }

    /// Training: main and aux logits at the input size, memory losses and the written items
    /// (computed against the items this forward read; the caller installs them). With several
    /// ranks in `group`, batch norm and the memory synchronise as its settings say.
    pub fn forward_train(&self, x: Tensor<4>, group: &Group) -> SegmentorTrainOutput {
        let [_, _, h, w] = x.dims();
        let (aux_features, features) = self.encoder.forward(x, group);
        let (features, triplet, compact, new_items, assignment) = match &self.memory {
            Some(m) => {
                let o = m.forward_train(features, group);
                (
                    o.features,
                    Some(o.triplet),
                    Some(o.compact),
                    Some(o.new_items),
                    Some(o.assignment),
                )
            }
            None => (features, None, None, None, None),
        };
        let logits = resize_bilinear(self.decoder.forward(features, group), [h, w], LOGIT_ALIGN_CORNERS);
        let aux_logits = self
            .aux
            .as_ref()
            .map(|a| resize_bilinear(a.forward(aux_features, group), [h, w], LOGIT_ALIGN_CORNERS));
        SegmentorTrainOutput {
            logits,
            aux_logits,
            triplet,
            compact,
            new_items,
            assignment,
        }
    }

    /// Encoder features and, with memory, the item each position addresses most.
    pub fn addressing(&self, x: Tensor<4>) -> Option<Tensor<3, Int>> {
        let (_, features) = self.encoder.forward(x, &Group::solo());
        self.memory.as_ref().map(|m| m.addressing(features))
    }

    /// Trainable parameters, as the paper's #Param counts them: the memory items are state, so
    /// only gamma of the memory counts.
    pub fn num_trainable_params(&self) -> usize {
        crate::count::trainable_params(self)
    }
}
