//! Pretrained weights from PyTorch checkpoints: torchvision, semseg, the jeff95/MemSeg
//! MobileNetV2, HRNet-Image-Classification, whole official MemSeg checkpoints and
//! mmsegmentation backbones, read from `.pth` (zip or the legacy pre-1.6 format) or
//! `.safetensors`, and files memseg writes itself (`.bpk` / `.safetensors` keyed by memseg's
//! canonical names, see [`crate::formula::canonical`]).
//!
//! Every format is a function from a file key to a memseg canonical name (or "a documented
//! classification head", or "not this layout"). The values are then set into the model by a
//! module mapper that keeps each parameter's id and `require_grad` flag, so an import can run
//! on an autodiff device before the optimiser is built, or after.

mod apply;
mod layouts;
mod readers;
mod writers;

use crate::formula::tensor_ids;
use crate::registry::{DecoderKind, EncoderKind};
use crate::segmentor::Segmentor;
use anyhow::{Result, bail};
use burn::module::{Module, ModuleMapper, Param};
use burn::store::burn_pack::{Tensor as PackTensor, Writer};
use burn::store::{BurnpackStore, ModuleStore, PytorchStore, SafetensorsStore, bridge};
use burn::tensor::{Tensor, TensorData};
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

pub use apply::*;
pub use layouts::*;
pub use readers::*;
pub use writers::*;

/// The layouts `weights import` and [`apply_pretrained`] understand.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// A file memseg wrote (`weights import`, `weights export`): keys are canonical names.
    Memseg,
    TorchvisionResnet18,
    TorchvisionResnet50,
    SemsegResnet50,
    TorchvisionMobilenetV2,
    OfficialMobilenetV2,
    HrnetV2W48Imagenet,
    MemsegOfficial,
    Mmseg,
}

impl Format {
    pub const ALL: [Format; 9] = [
        Format::Memseg,
        Format::TorchvisionResnet18,
        Format::TorchvisionResnet50,
        Format::SemsegResnet50,
        Format::TorchvisionMobilenetV2,
        Format::OfficialMobilenetV2,
        Format::HrnetV2W48Imagenet,
        Format::MemsegOfficial,
        Format::Mmseg,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Format::Memseg => "memseg",
            Format::TorchvisionResnet18 => "torchvision-resnet18",
            Format::TorchvisionResnet50 => "torchvision-resnet50",
            Format::SemsegResnet50 => "semseg-resnet50",
            Format::TorchvisionMobilenetV2 => "torchvision-mobilenetv2",
            Format::OfficialMobilenetV2 => "official-mobilenetv2",
            Format::HrnetV2W48Imagenet => "hrnetv2-w48-imagenet",
            Format::MemsegOfficial => "memseg-official",
            Format::Mmseg => "mmseg",
        }
    }

    /// Parses a format name; the error lists the known ones.
    pub fn parse(name: &str) -> Result<Format> {
        Format::ALL.into_iter().find(|f| f.name() == name).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown weights format '{name}'; known formats: {}",
                Format::ALL.map(Format::name).join(", ")
            )
        })
    }

    /// The encoders a file of this format fills, the one it was trained as first (empty: any).
    /// Both MobileNetV2 layouts hold the same tensors, so either loads into either variant.
    pub fn encoders(self) -> &'static [EncoderKind] {
        use EncoderKind as E;
        match self {
            Format::TorchvisionResnet18 => &[E::ResNet18],
            Format::TorchvisionResnet50 => &[E::ResNet50Torchvision],
            Format::SemsegResnet50 => &[E::ResNet50],
            Format::TorchvisionMobilenetV2 => &[E::MobileNetV2, E::MobileNetV2Official],
            Format::OfficialMobilenetV2 => &[E::MobileNetV2Official, E::MobileNetV2],
            Format::HrnetV2W48Imagenet => &[E::HrNetW48],
            Format::Memseg | Format::MemsegOfficial | Format::Mmseg => &[],
        }
    }

    /// Whether the format carries only an encoder (ImageNet backbones), so that the report's
    /// "missing" covers only the encoder.
    fn encoder_only(self) -> bool {
        !matches!(self, Format::Memseg | Format::MemsegOfficial)
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What one file key is to a format.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    /// The memseg canonical name it fills.
    Tensor(String),
    /// Part of a classification (or other) head that memseg has no use for; reported as
    /// unused, and expected to be.
    Head,
    /// A buffer memseg has no counterpart for (`num_batches_tracked`); not reported.
    Ignored,
    /// Not a key of this layout.
    Unknown,
}

/// What an import did.
#[derive(Clone, Debug, Default)]
pub struct ImportReport {
    pub file: String,
    pub format: String,
    /// Canonical names set from the file.
    pub applied: Vec<String>,
    /// Canonical names the format should have filled but the file lacks.
    pub missing: Vec<String>,
    /// File keys that fill nothing and are not a documented head.
    pub unused: Vec<String>,
    /// File keys of documented heads (e.g. ImageNet classifiers), unused by design.
    pub unused_heads: Vec<String>,
    /// (canonical name, shape in the file, shape in the model).
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// `num_batches_tracked` and the like, skipped.
    pub ignored: usize,
}

impl ImportReport {
    /// True when every tensor the format should fill was filled and nothing unexpected was left.
    pub fn is_complete(&self) -> bool {
        self.missing.is_empty() && self.unused.is_empty() && self.mismatched.is_empty()
    }

    /// The full lists, one per line, for a verbose print.
    pub fn details(&self) -> String {
        let mut s = String::new();
        for m in &self.missing {
            s += &format!("missing    {m}\n");
        }
        for (n, f, m) in &self.mismatched {
            s += &format!("mismatched {n}: file {f:?}, model {m:?}\n");
        }
        for u in &self.unused {
            s += &format!("unused     {u}\n");
        }
        for u in &self.unused_heads {
            s += &format!("head       {u} (unused by design)\n");
        }
        s
    }
}

fn sample(list: &[String]) -> String {
    let shown: Vec<&str> = list.iter().take(3).map(String::as_str).collect();
    let more = if list.len() > 3 {
        format!(", ... {} more", list.len() - 3)
    } else {
        String::new()
    };
    format!("{}{more}", shown.join(", "))
}

impl fmt::Display for ImportReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} ({}): {} tensors applied, {} missing, {} shape-mismatched, {} unused, {} unused by design (heads), {} buffers skipped",
            self.file,
            self.format,
            self.applied.len(),
            self.missing.len(),
            self.mismatched.len(),
            self.unused.len(),
            self.unused_heads.len(),
            self.ignored
        )?;
        if !self.missing.is_empty() {
            write!(f, "; missing: {}", sample(&self.missing))?;
        }
        if !self.mismatched.is_empty() {
            let names: Vec<String> = self
                .mismatched
                .iter()
                .map(|(n, a, b)| format!("{n} (file {a:?}, model {b:?})"))
                .collect();
            write!(f, "; mismatched: {}", sample(&names))?;
        }
        if !self.unused.is_empty() {
            write!(f, "; unused: {}", sample(&self.unused))?;
        }
        if !self.unused_heads.is_empty() {
            write!(f, "; heads: {}", sample(&self.unused_heads))?;
        }
        write!(f, ".")
    }
}
