//! One place that names every network configuration. A name reads
//! `<encoder>-os<stride>-<decoder>[-mem]`, e.g. `resnet18-os16-deeplabv3-mem`.
//! Adding a network means one entry in [`REGISTRY`] plus its module.

use serde::{Deserialize, Serialize};
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    ResNet18,
    MobileNetV2,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderKind {
    Upsampling,
    DeepLabV3,
}

impl EncoderKind {
    pub fn name(self) -> &'static str {
        match self {
            EncoderKind::ResNet18 => "resnet18",
            EncoderKind::MobileNetV2 => "mobilenetv2",
        }
    }
}

impl DecoderKind {
    pub fn name(self) -> &'static str {
        match self {
            DecoderKind::Upsampling => "upsampling",
            DecoderKind::DeepLabV3 => "deeplabv3",
        }
    }
}

/// The architecture of one network: encoder, output stride, decoder, memory on or off.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelSpec {
    pub encoder: EncoderKind,
    pub output_stride: usize,
    pub decoder: DecoderKind,
    pub memory: bool,
}

impl fmt::Display for ModelSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}-os{}-{}{}",
            self.encoder.name(),
            self.output_stride,
            self.decoder.name(),
            if self.memory { "-mem" } else { "" }
        )
    }
}

/// A registered configuration and the paper's Table I figures for it, where it has a row.
#[derive(Clone, Copy, Debug)]
pub struct RegistryEntry {
    pub encoder: EncoderKind,
    pub output_stride: usize,
    pub decoder: DecoderKind,
    /// Paper Table I #Param in millions (the same with and without memory), if a row exists.
    pub paper_params_m: Option<f64>,
    /// Paper Table I row label.
    pub paper_row: Option<&'static str>,
}

pub const REGISTRY: &[RegistryEntry] = &[
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::Upsampling,
        paper_params_m: Some(12.96),
        paper_row: Some("ResNet18 + Upsampling"),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::Upsampling,
        paper_params_m: None,
        paper_row: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper_params_m: Some(16.5),
        paper_row: Some("ResNet18 + DeepLabv3"),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper_params_m: Some(16.5),
        paper_row: Some("ResNet18 (OS 8) + DeepLabv3"),
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 16,
        decoder: DecoderKind::Upsampling,
        paper_params_m: Some(2.64),
        paper_row: Some("MobileNetV2 + Upsampling"),
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 8,
        decoder: DecoderKind::Upsampling,
        paper_params_m: None,
        paper_row: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper_params_m: None,
        paper_row: Some("MobileNetV2 + DeepLabv3 (Table II)"),
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper_params_m: None,
        paper_row: None,
    },
];

impl RegistryEntry {
    pub fn spec(&self, memory: bool) -> ModelSpec {
        ModelSpec {
            encoder: self.encoder,
            output_stride: self.output_stride,
            decoder: self.decoder,
            memory,
        }
    }
}

/// Every registered name, with and without memory.
pub fn all_names() -> Vec<String> {
    REGISTRY
        .iter()
        .flat_map(|e| [e.spec(false).to_string(), e.spec(true).to_string()])
        .collect()
}

/// Looks a name up in the registry. The error lists the valid names.
pub fn lookup(name: &str) -> Result<(ModelSpec, &'static RegistryEntry), String> {
    for entry in REGISTRY {
        for memory in [false, true] {
            let spec = entry.spec(memory);
            if spec.to_string() == name {
                return Ok((spec, entry));
            }
        }
    }
    Err(format!(
        "unknown model '{name}'; known models: {}",
        all_names().join(", ")
    ))
}
