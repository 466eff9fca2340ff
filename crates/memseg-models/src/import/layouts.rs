//! Key maps: what each file key of each known layout is in memseg's canonical names, and the layout
//! a set of keys most likely is.

use super::*;

pub(super) fn is_bn_leaf(leaf: &str) -> bool {
    matches!(leaf, "weight" | "bias" | "running_mean" | "running_var")
}

/// `conv.weight` or `bn.<leaf>` of a memseg ConvBn at `prefix`.
pub(super) fn conv_bn(prefix: &str, is_bn: bool, leaf: &str) -> Option<String> {
    if is_bn {
        is_bn_leaf(leaf).then(|| format!("{prefix}.bn.{leaf}"))
    } else {
        (leaf == "weight").then(|| format!("{prefix}.conv.weight"))
    }
}

/// A torchvision-style residual block (`convK.weight`, `bnK.*`, `downsample.{0,1}.*`) at
/// memseg path `prefix`.
pub(super) fn residual_block(prefix: &str, rest: &[&str]) -> Option<String> {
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
pub(super) fn resnet_layers(p: &[&str]) -> Option<String> {
    match p {
        [l @ ("layer1" | "layer2" | "layer3" | "layer4"), b, rest @ ..] => {
            let b: usize = b.parse().ok()?;
            residual_block(&format!("encoder.{l}.blocks.{b}"), rest)
        }
        _ => None,
    }
}

/// torchvision's ResNet18/50 (`conv1`, `bn1`, `layer*`, `fc`).
pub(super) fn torchvision_resnet(p: &[&str]) -> Target {
    match p {
        ["conv1", leaf] => conv_bn("encoder.stem.0", false, leaf),
        ["bn1", leaf] => conv_bn("encoder.stem.0", true, leaf),
        ["fc", ..] => return Target::Head,
        _ => resnet_layers(p),
    }
    .map_or(Target::Unknown, Target::Tensor)
}

/// semseg's deep-stem ResNet (`conv1..3`, `bn1..3`, `layer*`, `fc`).
pub(super) fn semseg_resnet(p: &[&str]) -> Target {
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
pub(super) fn mv2_block(block: usize, role: &str, is_bn: bool, leaf: &str) -> Option<String> {
    conv_bn(&format!("encoder.blocks.{block}.{role}"), is_bn, leaf)
}

/// torchvision's MobileNetV2: `features.0.{0,1}` stem; `features.1.conv.{0.0,0.1,1,2}`;
/// `features.k.conv.{0.0,0.1,1.0,1.1,2,3}`; `features.18` and `classifier` are heads.
pub(super) fn torchvision_mobilenetv2(p: &[&str]) -> Target {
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
pub(super) fn official_mobilenetv2(p: &[&str]) -> Target {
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
pub(super) fn mmseg_mobilenetv2(p: &[&str]) -> Target {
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
pub(super) fn hrnet(p: &[&str]) -> Target {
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
pub(super) fn memseg_official(p: &[&str], decoder: DecoderKind) -> Target {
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
pub(super) fn mmseg(p: &[&str], backbone: MmsegBackbone) -> Target {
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
    pub(super) fn detect<'a>(keys: impl Iterator<Item = &'a String> + Clone) -> Option<Self> {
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
