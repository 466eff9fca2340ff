//! One place that names every network configuration. A name reads
//! `<encoder>-os<stride>-<decoder>[-mem]`, e.g. `resnet18-os16-deeplabv3-mem`.
//! Adding a network means one entry in [`REGISTRY`] plus its module.

use serde::{Deserialize, Serialize};
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// torchvision layout (7x7 stem), "drn" dilation, as the official code's ResNet18.
    ResNet18,
    /// semseg layout with the deep stem, as the official code's ResNet50.
    ResNet50,
    /// ResNet50 with torchvision's 7x7 stem (for torchvision ImageNet weights).
    ResNet50Torchvision,
    /// torchvision's forward (zero-padded depthwise inputs), CSAIL's dilation.
    MobileNetV2,
    /// The official MemSeg forward (`model/mobilenet.py`: block inputs padded before the expand
    /// layer, the official dilation schedule); the same tensors as [`EncoderKind::MobileNetV2`].
    MobileNetV2Official,
    /// HRNetV2-W48 (output stride 4, 720 channels).
    HrNetW48,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderKind {
    Upsampling,
    DeepLabV3,
    PspNet,
    DaNet,
}

impl EncoderKind {
    /// Every kind (tests/network_checklist.rs checks each against the registry, the goldens and
    /// the formula's names).
    pub const ALL: [EncoderKind; 6] = [
        EncoderKind::ResNet18,
        EncoderKind::ResNet50,
        EncoderKind::ResNet50Torchvision,
        EncoderKind::MobileNetV2,
        EncoderKind::MobileNetV2Official,
        EncoderKind::HrNetW48,
    ];

    pub fn name(self) -> &'static str {
        match self {
            EncoderKind::ResNet18 => "resnet18",
            EncoderKind::ResNet50 => "resnet50",
            EncoderKind::ResNet50Torchvision => "resnet50tv",
            EncoderKind::MobileNetV2 => "mobilenetv2",
            EncoderKind::MobileNetV2Official => "mobilenetv2official",
            EncoderKind::HrNetW48 => "hrnetv2w48",
        }
    }
}

impl DecoderKind {
    /// Every kind (see [`EncoderKind::ALL`]).
    pub const ALL: [DecoderKind; 4] = [
        DecoderKind::Upsampling,
        DecoderKind::DeepLabV3,
        DecoderKind::PspNet,
        DecoderKind::DaNet,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DecoderKind::Upsampling => "upsampling",
            DecoderKind::DeepLabV3 => "deeplabv3",
            DecoderKind::PspNet => "pspnet",
            DecoderKind::DaNet => "danet",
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

/// One row of the paper's Table I (RUGD, 24 classes) and what the official code measures for it
/// (ptflops 0.7, docs/reference-facts.md, "Cost figures of the official code"). GFLOPs are
/// multiply-accumulates, without / with memory.
#[derive(Clone, Copy, Debug)]
pub struct PaperRow {
    pub label: &'static str,
    pub params_m: f64,
    pub gflops: (f64, Option<f64>),
    pub official_688x512: (f64, Option<f64>),
    pub official_550x688: (f64, Option<f64>),
    /// The input (H, W) at which the paper's figure reproduces from the official code.
    pub compare_at: [usize; 2],
}

/// A registered configuration, with its Table I row where the paper has one.
#[derive(Clone, Copy, Debug)]
pub struct RegistryEntry {
    pub encoder: EncoderKind,
    pub output_stride: usize,
    pub decoder: DecoderKind,
    pub paper: Option<PaperRow>,
}

pub const REGISTRY: &[RegistryEntry] = &[
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::Upsampling,
        paper: Some(PaperRow {
            label: "ResNet18 + Upsampling",
            params_m: 12.96,
            gflops: (23.9, Some(23.92)),
            official_688x512: (23.94, Some(23.97)),
            official_550x688: (26.07, Some(26.11)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::Upsampling,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::PspNet,
        paper: Some(PaperRow {
            label: "ResNet18 + PSPNet",
            params_m: 16.77,
            gflops: (27.83, Some(27.85)),
            official_688x512: (28.01, Some(28.04)),
            official_550x688: (30.52, Some(30.56)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::PspNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper: Some(PaperRow {
            label: "ResNet18 + DeepLabv3",
            params_m: 16.5,
            gflops: (28.6, Some(28.62)),
            official_688x512: (28.64, Some(28.67)),
            official_550x688: (31.21, Some(31.25)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper: Some(PaperRow {
            label: "ResNet18 (OS 8) + DeepLabv3",
            params_m: 16.5,
            gflops: (93.37, Some(93.43)),
            official_688x512: (93.44, Some(93.57)),
            official_550x688: (100.73, Some(100.88)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 16,
        decoder: DecoderKind::DaNet,
        paper: Some(PaperRow {
            label: "ResNet18 + DANet",
            params_m: 13.27,
            gflops: (25.61, Some(25.64)),
            official_688x512: (23.87, Some(24.72)),
            official_550x688: (26.02, Some(26.96)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet18,
        output_stride: 8,
        decoder: DecoderKind::DaNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper: Some(PaperRow {
            label: "ResNet50 (OS 8) + DeepLabv3",
            params_m: 42.13,
            gflops: (242.94, Some(243.21)),
            official_688x512: (243.17, Some(243.71)),
            official_550x688: (262.12, Some(262.71)),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50,
        output_stride: 8,
        decoder: DecoderKind::PspNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50,
        output_stride: 16,
        decoder: DecoderKind::PspNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50Torchvision,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50Torchvision,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50Torchvision,
        output_stride: 8,
        decoder: DecoderKind::PspNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::ResNet50Torchvision,
        output_stride: 16,
        decoder: DecoderKind::PspNet,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 16,
        decoder: DecoderKind::Upsampling,
        paper: Some(PaperRow {
            label: "MobileNetV2 + Upsampling",
            params_m: 2.64,
            gflops: (4.65, None),
            official_688x512: (8.17, None),
            official_550x688: (8.88, None),
            compare_at: [688, 512],
        }),
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 8,
        decoder: DecoderKind::Upsampling,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    // The official code's MobileNetV2 (the RELLIS `mobile19*` configs: DeepLabv3, OS 16).
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2Official,
        output_stride: 16,
        decoder: DecoderKind::Upsampling,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2Official,
        output_stride: 16,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::MobileNetV2Official,
        output_stride: 8,
        decoder: DecoderKind::DeepLabV3,
        paper: None,
    },
    RegistryEntry {
        encoder: EncoderKind::HrNetW48,
        output_stride: 4,
        decoder: DecoderKind::Upsampling,
        paper: Some(PaperRow {
            label: "HRNetV2-W48 (OS 4) + Upsampling",
            params_m: 65.86,
            gflops: (137.48, Some(137.74)),
            official_688x512: (126.80, Some(127.56)),
            official_550x688: (137.76, Some(138.58)),
            compare_at: [550, 688],
        }),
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

/// Looks a name up in the registry. A name without `-os<N>` is accepted when the registry has
/// that encoder/decoder pair at a single output stride (e.g. `hrnetv2w48-upsampling`). The error
/// lists the valid names.
pub fn lookup(name: &str) -> Result<(ModelSpec, &'static RegistryEntry), String> {
    for entry in REGISTRY {
        for memory in [false, true] {
            let spec = entry.spec(memory);
            if spec.to_string() == name {
                return Ok((spec, entry));
            }
        }
    }
    let (base, memory) = match name.strip_suffix("-mem") {
        Some(b) => (b, true),
        None => (name, false),
    };
    let strides: Vec<&'static RegistryEntry> = REGISTRY
        .iter()
        .filter(|e| format!("{}-{}", e.encoder.name(), e.decoder.name()) == base)
        .collect();
    if let [only] = strides.as_slice() {
        return Ok((only.spec(memory), only));
    }
    if strides.len() > 1 {
        return Err(format!(
            "model '{name}' exists at several output strides; name one: {}",
            strides
                .iter()
                .map(|e| e.spec(memory).to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    Err(format!(
        "unknown model '{name}'; known models: {}",
        all_names().join(", ")
    ))
}
