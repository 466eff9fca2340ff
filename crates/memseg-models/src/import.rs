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

use crate::formula::tensor_ids;
use crate::registry::DecoderKind;
use crate::segmentor::Segmentor;
use anyhow::{Result, bail};
use burn::module::{Module, ModuleMapper, Param};
use burn::store::burn_pack::{Tensor as PackTensor, Writer};
use burn::store::{BurnpackStore, ModuleStore, PytorchStore, SafetensorsStore, bridge};
use burn::tensor::{Tensor, TensorData};
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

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

    /// The registry encoder name a file of this format fills (None: any).
    pub fn encoder_name(self) -> Option<&'static str> {
        match self {
            Format::TorchvisionResnet18 => Some("resnet18"),
            Format::TorchvisionResnet50 => Some("resnet50tv"),
            Format::SemsegResnet50 => Some("resnet50"),
            Format::TorchvisionMobilenetV2 | Format::OfficialMobilenetV2 => Some("mobilenetv2"),
            Format::HrnetV2W48Imagenet => Some("hrnetv2w48"),
            Format::Memseg | Format::MemsegOfficial | Format::Mmseg => None,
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

// ---------------------------------------------------------------- reading files

/// Every tensor of a checkpoint file, by key, lazily (values are read when asked for).
/// `.safetensors` and `.bpk` are read as they are; anything else as a PyTorch file (zip or
/// legacy), whose nested dictionaries give dotted keys (`state_dict.conv1.weight`).
pub fn read_file(path: &Path) -> Result<BTreeMap<String, PackTensor>> {
    if !path.is_file() {
        bail!("{}: no such file", path.display());
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let tensors = match ext.as_str() {
        "safetensors" => SafetensorsStore::from_file(path)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable safetensors file ({e})", path.display()))?,
        "bpk" => BurnpackStore::from_file(path)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable burnpack file ({e})", path.display()))?,
        _ => PytorchStore::from_file(path)
            .map_indices_contiguous(false)
            .get_all_tensors()
            .cloned()
            .map_err(|e| anyhow::anyhow!("{}: not a readable PyTorch file ({e})", path.display()))?,
    };
    if tensors.is_empty() {
        bail!("{}: the file holds no tensors", path.display());
    }
    Ok(tensors)
}

/// The state dict inside a checkpoint: the entries under `state_dict.`, `model.` or `net.`
/// when the file nests its weights there (and nothing at the root looks like a weight), with
/// DataParallel's `module.` prefix removed.
pub fn state_dict(mut tensors: BTreeMap<String, PackTensor>) -> BTreeMap<String, PackTensor> {
    for key in ["state_dict", "model", "net"] {
        let prefix = format!("{key}.");
        let nested = tensors.keys().filter(|k| k.starts_with(&prefix)).count();
        // A plain state dict of a model with a `model` submodule would also match; take the
        // nested dict only when the file's other tensors are not model weights (optimiser
        // state, or nothing).
        let others_are_weights = tensors
            .keys()
            .filter(|k| !k.starts_with(&prefix))
            .any(|k| k.ends_with(".weight") && !k.starts_with("optimizer."));
        if nested > 0 && !others_are_weights {
            tensors = tensors
                .into_iter()
                .filter_map(|(k, t)| k.strip_prefix(&prefix).map(|s| (s.to_string(), t)))
                .collect();
            break;
        }
    }
    if !tensors.is_empty() && tensors.keys().all(|k| k.starts_with("module.")) {
        tensors = tensors
            .into_iter()
            .map(|(k, t)| (k["module.".len()..].to_string(), t))
            .collect();
    }
    tensors
}

// ---------------------------------------------------------------- key maps

fn is_bn_leaf(leaf: &str) -> bool {
    matches!(leaf, "weight" | "bias" | "running_mean" | "running_var")
}

/// `conv.weight` or `bn.<leaf>` of a memseg ConvBn at `prefix`.
fn conv_bn(prefix: &str, is_bn: bool, leaf: &str) -> Option<String> {
    if is_bn {
        is_bn_leaf(leaf).then(|| format!("{prefix}.bn.{leaf}"))
    } else {
        (leaf == "weight").then(|| format!("{prefix}.conv.weight"))
    }
}

/// A torchvision-style residual block (`convK.weight`, `bnK.*`, `downsample.{0,1}.*`) at
/// memseg path `prefix`.
fn residual_block(prefix: &str, rest: &[&str]) -> Option<String> {
    match rest {
        [c, "weight"] if c.starts_with("conv") && c[4..].parse::<u8>().is_ok() => {
            conv_bn(&format!("{prefix}.{c}"), false, "weight")
        }
        [b, leaf] if b.starts_with("bn") && b[2..].parse::<u8>().is_ok() => {
            conv_bn(&format!("{prefix}.conv{}", &b[2..]), true, leaf)
        }
        ["downsample", "0", leaf] => conv_bn(&format!("{prefix}.downsample"), false, leaf),
        ["downsample", "1", leaf] => conv_bn(&format!("{prefix}.downsample"), true, leaf),
        _ => None,
    }
}

/// `layerL.B.<block>` of a ResNet.
fn resnet_layers(p: &[&str]) -> Option<String> {
    match p {
        [l @ ("layer1" | "layer2" | "layer3" | "layer4"), b, rest @ ..] => {
            let b: usize = b.parse().ok()?;
            residual_block(&format!("encoder.{l}.blocks.{b}"), rest)
        }
        _ => None,
    }
}

/// torchvision's ResNet18/50 (`conv1`, `bn1`, `layer*`, `fc`).
fn torchvision_resnet(p: &[&str]) -> Target {
    match p {
        ["conv1", leaf] => conv_bn("encoder.stem.0", false, leaf),
        ["bn1", leaf] => conv_bn("encoder.stem.0", true, leaf),
        ["fc", ..] => return Target::Head,
        _ => resnet_layers(p),
    }
    .map_or(Target::Unknown, Target::Tensor)
}

/// semseg's deep-stem ResNet (`conv1..3`, `bn1..3`, `layer*`, `fc`).
fn semseg_resnet(p: &[&str]) -> Target {
    let stem = |s: &str, is_bn: bool, leaf: &str| {
        let k: usize = s.parse().ok()?;
        (1..=3).contains(&k).then_some(())?;
        conv_bn(&format!("encoder.stem.{}", k - 1), is_bn, leaf)
    };
    match p {
        [c, leaf] if c.starts_with("conv") => stem(&c[4..], false, leaf),
        [b, leaf] if b.starts_with("bn") => stem(&b[2..], true, leaf),
        ["fc", ..] => return Target::Head,
        _ => resnet_layers(p),
    }
    .map_or(Target::Unknown, Target::Tensor)
}

/// Role of a unit inside memseg's inverted residual block.
fn mv2_block(block: usize, role: &str, is_bn: bool, leaf: &str) -> Option<String> {
    conv_bn(&format!("encoder.blocks.{block}.{role}"), is_bn, leaf)
}

/// torchvision's MobileNetV2: `features.0.{0,1}` stem; `features.1.conv.{0.0,0.1,1,2}`;
/// `features.k.conv.{0.0,0.1,1.0,1.1,2,3}`; `features.18` and `classifier` are heads.
fn torchvision_mobilenetv2(p: &[&str]) -> Target {
    let t = match p {
        ["features", "18", ..] | ["classifier", ..] => return Target::Head,
        ["features", "0", u, leaf] => match *u {
            "0" => conv_bn("encoder.stem", false, leaf),
            "1" => conv_bn("encoder.stem", true, leaf),
            _ => None,
        },
        ["features", k, "conv", rest @ ..] => {
            let Ok(k) = k.parse::<usize>() else {
                return Target::Unknown;
            };
            if !(1..=17).contains(&k) {
                return Target::Unknown;
            }
            let b = k - 1;
            match (k == 1, rest) {
                (true, ["0", "0", leaf]) => mv2_block(b, "depthwise", false, leaf),
                (true, ["0", "1", leaf]) => mv2_block(b, "depthwise", true, leaf),
                (true, ["1", leaf]) => mv2_block(b, "project", false, leaf),
                (true, ["2", leaf]) => mv2_block(b, "project", true, leaf),
                (false, ["0", "0", leaf]) => mv2_block(b, "expand", false, leaf),
                (false, ["0", "1", leaf]) => mv2_block(b, "expand", true, leaf),
                (false, ["1", "0", leaf]) => mv2_block(b, "depthwise", false, leaf),
                (false, ["1", "1", leaf]) => mv2_block(b, "depthwise", true, leaf),
                (false, ["2", leaf]) => mv2_block(b, "project", false, leaf),
                (false, ["3", leaf]) => mv2_block(b, "project", true, leaf),
                _ => None,
            }
        }
        _ => None,
    };
    t.map_or(Target::Unknown, Target::Tensor)
}

/// The official MemSeg MobileNetV2 (model/mobilenet.py, weights from jeff95.me): `features.0.{0,1}`
/// stem; `features.1.conv.{0,1,3,4}` (dw, bn, pw-linear, bn); `features.k.conv.{0,1,3,4,6,7}`
/// (pw, bn, dw, bn, pw-linear, bn). The jeff95 file also has `features.18` and `classifier`
/// (heads).
fn official_mobilenetv2(p: &[&str]) -> Target {
    let t = match p {
        ["features", "18", ..] | ["classifier", ..] => return Target::Head,
        ["features", "0", u, leaf] => match *u {
            "0" => conv_bn("encoder.stem", false, leaf),
            "1" => conv_bn("encoder.stem", true, leaf),
            _ => None,
        },
        ["features", k, "conv", j, leaf] => {
            let (Ok(k), Ok(j)) = (k.parse::<usize>(), j.parse::<usize>()) else {
                return Target::Unknown;
            };
            if !(1..=17).contains(&k) {
                return Target::Unknown;
            }
            let roles: &[(&str, bool)] = if k == 1 {
                &[
                    ("depthwise", false),
                    ("depthwise", true),
                    ("", false),
                    ("project", false),
                    ("project", true),
                ]
            } else {
                &[
                    ("expand", false),
                    ("expand", true),
                    ("", false),
                    ("depthwise", false),
                    ("depthwise", true),
                    ("", false),
                    ("project", false),
                    ("project", true),
                ]
            };
            roles
                .get(j)
                .filter(|(r, _)| !r.is_empty())
                .and_then(|(r, is_bn)| mv2_block(k - 1, r, *is_bn, leaf))
        }
        _ => None,
    };
    t.map_or(Target::Unknown, Target::Tensor)
}

/// mmsegmentation's MobileNetV2 backbone (after `backbone.`): `conv1.{conv,bn}`;
/// `layerN.i.conv.j.{conv,bn}` with j = (dw, linear) in layer1 and (pw, dw, linear) after.
fn mmseg_mobilenetv2(p: &[&str]) -> Target {
    const OFFSETS: [usize; 7] = [0, 1, 3, 6, 10, 13, 16];
    const COUNTS: [usize; 7] = [1, 2, 3, 4, 3, 3, 1];
    let t = match p {
        ["conv1", unit, leaf] => match *unit {
            "conv" => conv_bn("encoder.stem", false, leaf),
            "bn" => conv_bn("encoder.stem", true, leaf),
            _ => None,
        },
        [layer, i, "conv", j, unit, leaf] if layer.starts_with("layer") => (|| {
            let n: usize = layer[5..].parse().ok()?;
            let i: usize = i.parse().ok()?;
            let j: usize = j.parse().ok()?;
            if !(1..=7).contains(&n) || i >= COUNTS[n - 1] {
                return None;
            }
            let roles: &[&str] = if n == 1 {
                &["depthwise", "project"]
            } else {
                &["expand", "depthwise", "project"]
            };
            let is_bn = match *unit {
                "conv" => false,
                "bn" => true,
                _ => return None,
            };
            mv2_block(OFFSETS[n - 1] + i, roles.get(j)?, is_bn, leaf)
        })(),
        ["conv2", ..] => return Target::Head,
        _ => None,
    };
    t.map_or(Target::Unknown, Target::Tensor)
}

/// HRNet (HRNet-Image-Classification names, also mmsegmentation's HRNet backbone).
fn hrnet(p: &[&str]) -> Target {
    let t = match p {
        [h, ..]
            if matches!(
                *h,
                "incre_modules" | "incrs" | "downsamp_modules" | "final_layer" | "classifier"
            ) =>
        {
            return Target::Head;
        }
        ["conv1", leaf] => conv_bn("encoder.stem.0", false, leaf),
        ["bn1", leaf] => conv_bn("encoder.stem.0", true, leaf),
        ["conv2", leaf] => conv_bn("encoder.stem.1", false, leaf),
        ["bn2", leaf] => conv_bn("encoder.stem.1", true, leaf),
        ["layer1", b, rest @ ..] => b
            .parse::<usize>()
            .ok()
            .and_then(|b| residual_block(&format!("encoder.layer1.{b}"), rest)),
        [t, i, rest @ ..] if t.starts_with("transition") => (|| {
            let t: usize = t[10..].parse().ok()?;
            let i: usize = i.parse().ok()?;
            if !(1..=3).contains(&t) {
                return None;
            }
            let path = format!("encoder.transitions.{}.paths.{i}", t - 1);
            match rest {
                // An adapted branch: Sequential(conv, bn, relu).
                ["0", leaf] => conv_bn(&path, false, leaf),
                ["1", leaf] => conv_bn(&path, true, leaf),
                // A new branch: Sequential(Sequential(conv, bn, relu)).
                ["0", "0", leaf] => conv_bn(&path, false, leaf),
                ["0", "1", leaf] => conv_bn(&path, true, leaf),
                _ => None,
            }
        })(),
        [s, m, kind, rest @ ..] if s.starts_with("stage") => (|| {
            let s: usize = s[5..].parse().ok()?;
            let m: usize = m.parse().ok()?;
            if !(2..=4).contains(&s) {
                return None;
            }
            let base = format!("encoder.stages.{}.{m}", s - 2);
            match (*kind, rest) {
                ("branches", [b, j, block @ ..]) => {
                    let (b, j): (usize, usize) = (b.parse().ok()?, j.parse().ok()?);
                    residual_block(&format!("{base}.branches.{b}.{j}"), block)
                }
                ("fuse_layers", [to, from, tail @ ..]) => {
                    let (to, from): (usize, usize) = (to.parse().ok()?, from.parse().ok()?);
                    let path = format!("{base}.fuse.{to}.{from}");
                    match (from > to, tail) {
                        (true, ["0", leaf]) => conv_bn(&path, false, leaf),
                        (true, ["1", leaf]) => conv_bn(&path, true, leaf),
                        (false, [k, "0", leaf]) => {
                            conv_bn(&format!("{path}.{}", k.parse::<usize>().ok()?), false, leaf)
                        }
                        (false, [k, "1", leaf]) => conv_bn(&format!("{path}.{}", k.parse::<usize>().ok()?), true, leaf),
                        _ => None,
                    }
                }
                _ => None,
            }
        })(),
        _ => None,
    };
    t.map_or(Target::Unknown, Target::Tensor)
}

/// A whole official MemSeg checkpoint (`module.` already stripped): the semseg-style ResNet
/// (`layer0` = Sequential(conv1, bn1, relu, [conv2, bn2, relu, conv3, bn3, relu,] maxpool),
/// `layer1..4`) or `mobilenet.features.*`; `aux.{0,1,4}`; `cls.{0,1,4}`; DeepLabv3's
/// `aspp.*`; PSPNet's `ppm.features.i.{1,2}`; `memory.gamma`. DANet's and HRNet's heads are not
/// mapped.
fn memseg_official(p: &[&str], decoder: DecoderKind) -> Target {
    let cls_prefix = match decoder {
        DecoderKind::DeepLabV3 | DecoderKind::PspNet => "decoder.cls",
        DecoderKind::Upsampling => "decoder",
        DecoderKind::DaNet => "",
    };
    let classifier_block = |prefix: &str, j: &str, leaf: &str| -> Option<String> {
        if prefix.is_empty() {
            return None;
        }
        match j {
            "0" => conv_bn(&format!("{prefix}.conv"), false, leaf),
            "1" => conv_bn(&format!("{prefix}.conv"), true, leaf),
            "4" => matches!(leaf, "weight" | "bias").then(|| format!("{prefix}.classifier.{leaf}")),
            _ => None,
        }
    };
    let t = match p {
        ["layer0", j, leaf] => match *j {
            "0" => conv_bn("encoder.stem.0", false, leaf),
            "1" => conv_bn("encoder.stem.0", true, leaf),
            "3" => conv_bn("encoder.stem.1", false, leaf),
            "4" => conv_bn("encoder.stem.1", true, leaf),
            "6" => conv_bn("encoder.stem.2", false, leaf),
            "7" => conv_bn("encoder.stem.2", true, leaf),
            _ => None,
        },
        ["mobilenet", rest @ ..] => return official_mobilenetv2(rest),
        ["aux", j, leaf] => classifier_block("aux", j, leaf),
        ["cls", j, leaf] => classifier_block(cls_prefix, j, leaf),
        ["memory", "gamma"] => Some("memory.gamma".into()),
        ["aspp", rest @ ..] if decoder == DecoderKind::DeepLabV3 => match rest {
            [a, unit, leaf] if a.starts_with("aspp") => (|| {
                let k: usize = a[4..].parse().ok()?;
                let prefix = match k {
                    1 => "decoder.aspp.branch1x1".to_string(),
                    2..=4 => format!("decoder.aspp.atrous.{}", k - 2),
                    _ => return None,
                };
                match *unit {
                    "atrous_conv" => conv_bn(&prefix, false, leaf),
                    "bn" => conv_bn(&prefix, true, leaf),
                    _ => None,
                }
            })(),
            ["global_avg_pool", "1", leaf] => conv_bn("decoder.aspp.pooling", false, leaf),
            ["global_avg_pool", "2", leaf] => conv_bn("decoder.aspp.pooling", true, leaf),
            ["conv1", leaf] => conv_bn("decoder.aspp.project", false, leaf),
            ["bn1", leaf] => conv_bn("decoder.aspp.project", true, leaf),
            _ => None,
        },
        ["ppm", "features", i, j, leaf] if decoder == DecoderKind::PspNet => {
            i.parse::<usize>().ok().and_then(|i| match *j {
                "1" => conv_bn(&format!("decoder.stages.{i}"), false, leaf),
                "2" => conv_bn(&format!("decoder.stages.{i}"), true, leaf),
                _ => None,
            })
        }
        _ => resnet_layers(p),
    };
    t.map_or(Target::Unknown, Target::Tensor)
}

/// mmsegmentation: `backbone.*` mapped by the backbone's own layout (ResNetV1c deep stem
/// `stem.{0,1,3,4,6,7}`, ResNet `conv1`/`bn1`, MobileNetV2, HRNet); `decode_head.*` and
/// `auxiliary_head.*` are mmseg's heads and reported as such.
fn mmseg(p: &[&str], backbone: MmsegBackbone) -> Target {
    match p {
        ["backbone", rest @ ..] => match backbone {
            MmsegBackbone::ResNetV1c => {
                let stem = |j: &str, leaf: &str| match j {
                    "0" => conv_bn("encoder.stem.0", false, leaf),
                    "1" => conv_bn("encoder.stem.0", true, leaf),
                    "3" => conv_bn("encoder.stem.1", false, leaf),
                    "4" => conv_bn("encoder.stem.1", true, leaf),
                    "6" => conv_bn("encoder.stem.2", false, leaf),
                    "7" => conv_bn("encoder.stem.2", true, leaf),
                    _ => None,
                };
                match rest {
                    ["stem", j, leaf] => stem(j, leaf),
                    _ => resnet_layers(rest),
                }
                .map_or(Target::Unknown, Target::Tensor)
            }
            MmsegBackbone::ResNet => torchvision_resnet(rest),
            MmsegBackbone::MobileNetV2 => mmseg_mobilenetv2(rest),
            MmsegBackbone::HrNet => hrnet(rest),
        },
        ["decode_head" | "auxiliary_head", ..] => Target::Head,
        _ => Target::Unknown,
    }
}

/// Which backbone an mmsegmentation checkpoint holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MmsegBackbone {
    ResNetV1c,
    ResNet,
    MobileNetV2,
    HrNet,
}

impl MmsegBackbone {
    fn detect<'a>(keys: impl Iterator<Item = &'a String> + Clone) -> Option<Self> {
        let has = |k: &str| keys.clone().any(|x| x == k);
        if has("backbone.transition1.0.0.weight") {
            Some(Self::HrNet)
        } else if has("backbone.stem.0.weight") {
            Some(Self::ResNetV1c)
        } else if has("backbone.conv1.conv.weight") {
            Some(Self::MobileNetV2)
        } else if has("backbone.conv1.weight") {
            Some(Self::ResNet)
        } else {
            None
        }
    }
}

/// Maps one file key of `format` (prefixes such as `module.` already stripped).
pub fn map_key(format: Format, key: &str, decoder: DecoderKind, mmseg_backbone: Option<MmsegBackbone>) -> Target {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.last() == Some(&"num_batches_tracked") {
        return Target::Ignored;
    }
    match format {
        Format::Memseg => Target::Tensor(key.to_string()),
        Format::TorchvisionResnet18 | Format::TorchvisionResnet50 => torchvision_resnet(&parts),
        Format::SemsegResnet50 => semseg_resnet(&parts),
        Format::TorchvisionMobilenetV2 => torchvision_mobilenetv2(&parts),
        Format::OfficialMobilenetV2 => official_mobilenetv2(&parts),
        Format::HrnetV2W48Imagenet => hrnet(&parts),
        Format::MemsegOfficial => memseg_official(&parts, decoder),
        Format::Mmseg => match mmseg_backbone {
            Some(b) => mmseg(&parts, b),
            None => Target::Unknown,
        },
    }
}

/// The format a set of keys most likely is (after [`state_dict`]), from a few telltale keys.
pub fn detect(keys: &[String]) -> Option<Format> {
    let has = |k: &str| keys.iter().any(|x| x == k);
    let any_prefix = |p: &str| keys.iter().any(|x| x.starts_with(p));
    if any_prefix("encoder.") && keys.iter().all(|k| !k.starts_with("backbone.")) {
        return Some(Format::Memseg);
    }
    if any_prefix("backbone.") {
        return Some(Format::Mmseg);
    }
    if has("layer0.0.weight") || any_prefix("mobilenet.features.") {
        return Some(Format::MemsegOfficial);
    }
    if has("transition1.0.0.weight") {
        return Some(Format::HrnetV2W48Imagenet);
    }
    if has("features.1.conv.0.0.weight") {
        return Some(Format::TorchvisionMobilenetV2);
    }
    if has("features.1.conv.3.weight") {
        return Some(Format::OfficialMobilenetV2);
    }
    if has("conv3.weight") && has("layer1.0.conv1.weight") {
        return Some(Format::SemsegResnet50);
    }
    if has("conv1.weight") && has("layer1.0.conv3.weight") {
        return Some(Format::TorchvisionResnet50);
    }
    if has("conv1.weight") && has("layer1.0.conv1.weight") {
        return Some(Format::TorchvisionResnet18);
    }
    None
}

// ---------------------------------------------------------------- applying

/// The canonical-name tensors a file gives for `format`, and the report's file-side lists.
pub struct Translated {
    pub format: Format,
    /// canonical name -> (file key, tensor).
    pub tensors: BTreeMap<String, (String, PackTensor)>,
    pub unused: Vec<String>,
    pub unused_heads: Vec<String>,
    pub ignored: usize,
}

/// Reads `path` and maps its keys by `format` (None: detect). `decoder` is the decoder of the
/// model the file is for (only whole-checkpoint formats look at it).
pub fn translate(path: &Path, format: Option<Format>, decoder: DecoderKind) -> Result<Translated> {
    let tensors = state_dict(read_file(path)?);
    let keys: Vec<String> = tensors.keys().cloned().collect();
    let detected = detect(&keys);
    let format = match format.or(detected) {
        Some(f) => f,
        None => bail!(
            "{}: cannot tell which layout this file is (first keys: {}); name it with a format: {}",
            path.display(),
            sample(&keys),
            Format::ALL.map(Format::name).join(", ")
        ),
    };
    let mmseg_backbone = MmsegBackbone::detect(keys.iter());
    if format == Format::Mmseg && mmseg_backbone.is_none() {
        bail!(
            "{}: an mmseg checkpoint, but its backbone is none of ResNetV1c, ResNet, MobileNetV2, HRNet (first keys: {})",
            path.display(),
            sample(&keys)
        );
    }
    let mut out = Translated {
        format,
        tensors: BTreeMap::new(),
        unused: Vec::new(),
        unused_heads: Vec::new(),
        ignored: 0,
    };
    for (key, t) in tensors {
        match map_key(format, &key, decoder, mmseg_backbone) {
            Target::Tensor(name) => {
                if let Some((other, _)) = out.tensors.get(&name) {
                    bail!("{}: keys '{other}' and '{key}' both map to '{name}'", path.display());
                }
                out.tensors.insert(name, (key, t));
            }
            Target::Head => out.unused_heads.push(key),
            Target::Ignored => out.ignored += 1,
            Target::Unknown => out.unused.push(key),
        }
    }
    if out.tensors.is_empty() {
        let hint = match detected {
            Some(d) if d != format => format!("; its keys look like the '{d}' format"),
            _ => String::new(),
        };
        bail!(
            "{}: no tensor matches the '{format}' layout (first keys: {}){hint}",
            path.display(),
            sample(&keys)
        );
    }
    // A file of another layout can share a few keys (`features.0.0.weight`): refuse when most of
    // its tensors do not fit and its keys are recognisably another format.
    if let Some(d) = detected
        && d != format
        && out.unused.len() > out.tensors.len()
    {
        bail!(
            "{}: only {} of {} tensors fit the '{format}' layout; its keys look like the '{d}' format (first unused: {})",
            path.display(),
            out.tensors.len(),
            out.tensors.len() + out.unused.len(),
            sample(&out.unused)
        );
    }
    Ok(out)
}

/// (canonical name, shape in the file, shape in the model).
pub type Mismatch = (String, Vec<usize>, Vec<usize>);

struct Setter {
    path: Vec<String>,
    values: HashMap<String, TensorData>,
    applied: Vec<String>,
    mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl ModuleMapper for Setter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = crate::formula::canonical(&self.path);
        let Some(data) = self.values.remove(&name) else {
            return param;
        };
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims().to_vec();
        if data.shape().to_vec() != shape {
            self.mismatched.push((name, data.shape().to_vec(), shape));
            return Param::from_mapped_value(id, tensor, mapper);
        }
        let t =
            Tensor::<D>::from_data(data.convert::<f32>(), &tensor.device()).set_require_grad(tensor.is_require_grad());
        self.applied.push(name);
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Sets the model's tensors named in `values` (canonical names), keeping ids and require_grad.
/// Returns the model, the applied names and the shape mismatches (left untouched).
pub fn set_tensors<M: Module>(module: M, values: HashMap<String, TensorData>) -> (M, Vec<String>, Vec<Mismatch>) {
    let mut s = Setter {
        path: Vec::new(),
        values,
        applied: Vec::new(),
        mismatched: Vec::new(),
    };
    let module = module.map(&mut s);
    (module, s.applied, s.mismatched)
}

/// Applies a pretrained file to `model`. `format` names one of [`Format::ALL`]; `None` means a
/// file memseg wrote (`weights import` / `weights export`) or a layout detected from its keys.
/// Parameter ids and require_grad flags are kept, so this works on an autodiff device and
/// before or after an optimiser is built.
pub fn apply_pretrained(model: Segmentor, path: &Path, format: Option<&str>) -> Result<(Segmentor, ImportReport)> {
    let format = format.map(Format::parse).transpose()?;
    if let Some(f) = format
        && let Some(enc) = f.encoder_name()
        && enc != model.spec.encoder.name()
    {
        bail!(
            "{}: format '{f}' holds a {enc} encoder, but the model '{}' has a {} encoder",
            path.display(),
            model.spec,
            model.spec.encoder.name()
        );
    }
    let tr = translate(path, format, model.spec.decoder)?;
    let model_names = tensor_ids(&model);
    let known: HashMap<&str, ()> = model_names.iter().map(|(n, _, _)| (n.as_str(), ())).collect();
    let mut values = HashMap::new();
    let mut unused = tr.unused;
    for (name, (key, t)) in tr.tensors.iter() {
        if !known.contains_key(name.as_str()) {
            unused.push(key.clone());
            continue;
        }
        let data = bridge::to_data(t)
            .map_err(|e| anyhow::anyhow!("{}: cannot read tensor '{key}' ({e:?})", path.display()))?;
        values.insert(name.clone(), data);
    }
    let (model, applied, mismatched) = set_tensors(model, values);
    // What the file should have filled: the encoder for ImageNet backbones; for memseg files the
    // model parts the file covers (top-level names present in it); for official checkpoints
    // everything.
    let scope: Vec<String> = match tr.format {
        f if f.encoder_only() => vec!["encoder.".into()],
        Format::Memseg => {
            let mut tops: Vec<String> = tr
                .tensors
                .keys()
                .filter_map(|k| k.split('.').next().map(|t| format!("{t}.")))
                .collect();
            tops.dedup();
            tops
        }
        _ => vec![String::new()],
    };
    let applied_set: HashMap<&str, ()> = applied.iter().map(|n| (n.as_str(), ())).collect();
    let mismatched_set: HashMap<&str, ()> = mismatched.iter().map(|(n, _, _)| (n.as_str(), ())).collect();
    let missing = model_names
        .iter()
        .map(|(n, _, _)| n)
        .filter(|n| scope.iter().any(|s| n.starts_with(s.as_str())))
        .filter(|n| !applied_set.contains_key(n.as_str()) && !mismatched_set.contains_key(n.as_str()))
        .cloned()
        .collect();
    unused.sort();
    let report = ImportReport {
        file: path.display().to_string(),
        format: tr.format.name().to_string(),
        applied,
        missing,
        unused,
        unused_heads: tr.unused_heads,
        mismatched,
        ignored: tr.ignored,
    };
    Ok((model, report))
}

/// Writes the tensors of `module` whose canonical names `keep` accepts to a burnpack file keyed by canonical names (what `weights import --out` writes and
/// [`apply_pretrained`] with `format = None` reads).
pub fn write_canonical_bpk<M: Module>(
    module: &M,
    keep: impl Fn(&str) -> bool,
    out: &Path,
    source: &str,
) -> Result<usize> {
    let tensors: Vec<PackTensor> = canonical_tensors(module)
        .into_iter()
        .filter(|(n, _)| keep(n))
        .map(|(n, d)| bridge::from_data(d, n, None))
        .collect();
    let count = tensors.len();
    let bytes = Writer::new(tensors)
        .with_metadata("memseg", "canonical-names")
        .with_metadata("source", source)
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("{}: cannot encode ({e:?})", out.display()))?;
    memseg_data::io::atomic_write(out, &bytes)?;
    Ok(count)
}

struct Gather {
    path: Vec<String>,
    out: Vec<(String, TensorData)>,
}

impl burn::module::ModuleVisitor for Gather {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push((
            crate::formula::canonical(&self.path),
            param.val().to_data().convert::<f32>(),
        ));
    }
}

/// Every float tensor of `module` (weights, BN statistics, memory items) as (canonical name,
/// f32 values), in visit order.
pub fn canonical_tensors<M: Module>(module: &M) -> Vec<(String, TensorData)> {
    let mut g = Gather {
        path: Vec::new(),
        out: Vec::new(),
    };
    module.visit(&mut g);
    g.out
}

/// Writes `module` as a safetensors file keyed by canonical (PyTorch-style) names, f32,
/// with `metadata` in the header's `__metadata__`.
pub fn write_safetensors<M: Module>(module: &M, out: &Path, metadata: &BTreeMap<String, String>) -> Result<usize> {
    write_safetensors_tensors(&canonical_tensors(module), out, metadata)
}

/// Writes named tensors (converted to f32) as a safetensors file.
pub fn write_safetensors_tensors(
    tensors: &[(String, TensorData)],
    out: &Path,
    metadata: &BTreeMap<String, String>,
) -> Result<usize> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::to_value(metadata)?);
    }
    let mut offset = 0usize;
    let mut blobs: Vec<Vec<u8>> = Vec::new();
    for (name, data) in tensors {
        let data = data.clone().convert::<f32>();
        let bytes = data.as_bytes().to_vec();
        let end = offset + bytes.len();
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": data.shape().to_vec(), "data_offsets": [offset, end]}),
        );
        offset = end;
        blobs.push(bytes);
    }
    let mut head = serde_json::to_vec(&serde_json::Value::Object(header))?;
    while head.len() % 8 != 0 {
        head.push(b' ');
    }
    let mut file = Vec::with_capacity(8 + head.len() + offset);
    file.extend_from_slice(&(head.len() as u64).to_le_bytes());
    file.extend_from_slice(&head);
    for b in blobs {
        file.extend_from_slice(&b);
    }
    memseg_data::io::atomic_write(out, &file)?;
    Ok(tensors.len())
}

/// Memory items (K x D, row-major f32) from a file, for warm-starting the memory: a
/// `.safetensors` or `.bpk` holding one 2-D tensor (or `memory.items`), or a PyTorch file
/// holding a dict with one 2-D tensor, `items`, `memory.items` or `memory` (e.g. a memseg
/// export, or `torch.save({"items": t})`).
pub fn read_memory_items(path: &Path) -> Result<(Vec<f32>, [usize; 2])> {
    let tensors = match read_file(path) {
        Ok(t) => state_dict(t),
        // Not a dictionary: a bare `torch.save(tensor)` as the official `memory_{epoch}.pt`.
        Err(e) => {
            return crate::rawtensor::read_raw_tensor(path)
                .map_err(|raw| anyhow::anyhow!("{e}; read as a bare tensor: {raw}"));
        }
    };
    let two_d: Vec<(&String, &PackTensor)> = tensors.iter().filter(|(_, t)| t.shape.len() == 2).collect();
    let pick = ["memory.items", "items", "memory", "memory.memory"]
        .iter()
        .find_map(|k| tensors.get_key_value(*k).filter(|(_, t)| t.shape.len() == 2))
        .or(match two_d.as_slice() {
            [one] => Some(*one),
            _ => None,
        });
    let Some((key, t)) = pick else {
        bail!(
            "{}: expected one 2-D tensor of memory items (or one named 'memory.items' / 'items'), found {} 2-D tensors among {}",
            path.display(),
            two_d.len(),
            sample(&tensors.keys().cloned().collect::<Vec<_>>())
        );
    };
    let data = bridge::to_data(t)
        .map_err(|e| anyhow::anyhow!("{}: cannot read tensor '{key}' ({e:?})", path.display()))?
        .convert::<f32>();
    let shape = [t.shape[0], t.shape[1]];
    let values = data
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{}: tensor '{key}' is not float ({e:?})", path.display()))?;
    Ok((values, shape))
}
