//! Encoders, decoders and the assembled segmentation networks of memseg.

pub mod cost;
pub mod count;
pub mod formula;
pub mod heads;
pub mod hrnet;
pub mod import;
pub mod layers;
pub mod mobilenetv2;
pub mod rawtensor;
pub mod registry;
pub mod resnet;
pub mod segmentor;

pub use import::{Format, ImportReport, apply_pretrained};
pub use registry::{DecoderKind, EncoderKind, ModelSpec, REGISTRY, lookup};
pub use segmentor::{BuildOptions, Segmentor, SegmentorTrainOutput};
