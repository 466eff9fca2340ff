//! `memseg weights`: import ImageNet / PyTorch checkpoints into memseg's naming, export a memseg
//! checkpoint as safetensors with PyTorch-style names (docs/weights.md).

use anyhow::{Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use clap::{Args, Subcommand};
use memseg_models::import::{Format, write_canonical_bpk, write_safetensors};
use memseg_models::registry::EncoderKind;
use memseg_models::{BuildOptions, Segmentor, apply_pretrained, lookup};
use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;

#[derive(Args)]
pub struct WeightsArgs {
    #[command(subcommand)]
    pub command: WeightsCommand,
}

#[derive(Subcommand)]
pub enum WeightsCommand {
    /// Map a PyTorch / safetensors checkpoint onto memseg's names; write the weights as .bpk.
    Import(ImportArgs),
    /// Write a memseg checkpoint as .safetensors with PyTorch-style names (BN stats, memory items).
    Export(ExportArgs),
    /// List the import formats.
    Formats,
}

#[derive(Args)]
pub struct ImportArgs {
    /// The file's layout (`memseg weights formats`).
    #[arg(long)]
    pub format: String,
    /// The checkpoint: .pth/.pt (zip or legacy; a state dict, or one under state_dict/model/net) or .safetensors.
    pub file: PathBuf,
    /// Where to write the imported tensors (burnpack keyed by memseg canonical names).
    #[arg(long)]
    pub out: PathBuf,
    /// The network the weights are for (default: the format's encoder with a DeepLabv3 or Upsampling head).
    #[arg(long)]
    pub model: Option<String>,
    /// Classes of that network (whole-checkpoint formats carry class-specific heads).
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// Print every missing, unused and mismatched tensor.
    #[arg(long)]
    pub verbose: bool,
}

#[derive(Args)]
pub struct ExportArgs {
    /// A run folder or a checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The .safetensors file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the model's logits for the fixed reference input (docs/weights.md) to this JSON file.
    #[arg(long)]
    pub logits: Option<PathBuf>,
    /// Height and width of that input.
    #[arg(long, num_args = 2, default_values_t = [33, 45])]
    pub logits_size: Vec<usize>,
}

pub fn run(a: WeightsArgs) -> Result<()> {
    match a.command {
        WeightsCommand::Import(a) => import(a),
        WeightsCommand::Export(a) => export(a),
        WeightsCommand::Formats => {
            for f in Format::ALL {
                println!(
                    "{:<24} {}",
                    f.name(),
                    match f.encoders() {
                        [] => "(whole network; name it with --model)".to_string(),
                        kinds => kinds.iter().map(|k| k.name()).collect::<Vec<_>>().join(", "),
                    }
                );
            }
            Ok(())
        }
    }
}

/// The network a backbone file is imported into when `--model` is not given: the format's first
/// encoder (the one its weights were trained as) in its most common configuration.
fn default_model(format: Format) -> Option<&'static str> {
    Some(match format.encoders().first()? {
        EncoderKind::ResNet18 => "resnet18-os16-deeplabv3",
        EncoderKind::ResNet50 => "resnet50-os8-deeplabv3",
        EncoderKind::ResNet50Torchvision => "resnet50tv-os8-deeplabv3",
        EncoderKind::MobileNetV2 => "mobilenetv2-os16-upsampling",
        EncoderKind::MobileNetV2Official => "mobilenetv2official-os16-upsampling",
        EncoderKind::HrNetW48 => "hrnetv2w48-os4-upsampling",
    })
}

fn import(a: ImportArgs) -> Result<()> {
    let format = Format::parse(&a.format)?;
    let name = match (&a.model, default_model(format)) {
        (Some(m), _) => m.clone(),
        (None, Some(m)) => m.to_string(),
        (None, None) => bail!("format '{format}' holds a whole network or any backbone: name the model with --model"),
    };
    let (spec, _) = lookup(&name).map_err(anyhow::Error::msg)?;
    let device = Device::flex();
    let model = Segmentor::new(spec, &BuildOptions::new(a.classes), &device);
    let (model, report) = apply_pretrained(model, &a.file, Some(format.name()))?;
    println!("{report}");
    if a.verbose {
        print!("{}", report.details());
    }
    let applied: HashSet<&str> = report.applied.iter().map(String::as_str).collect();
    let n = write_canonical_bpk(&model, |n| applied.contains(n), &a.out, &a.file.display().to_string())?;
    println!(
        "wrote {n} tensors to {} (apply with model.pretrained = \"{}\")",
        a.out.display(),
        a.out.display()
    );
    Ok(())
}

/// The fixed reference input: x[i] = sin(0.13 i + 0.2) + 0.5 cos(0.05 i) over 1 x 3 x H x W.
pub fn reference_input(h: usize, w: usize, device: &Device) -> Tensor<4> {
    let n = 3 * h * w;
    let v: Vec<f32> = (0..n)
        .map(|i| ((0.13 * i as f64 + 0.2).sin() + 0.5 * (0.05 * i as f64).cos()) as f32)
        .collect();
    Tensor::from_data(TensorData::new(v, [1, 3, h, w]), device)
}

fn export(a: ExportArgs) -> Result<()> {
    let device = Device::flex();
    let (model, meta) = memseg_train::checkpoint::load(&a.checkpoint, &device)?;
    let mut md = BTreeMap::new();
    md.insert("memseg_model".to_string(), meta.config.model.name.clone());
    md.insert("classes".to_string(), model.classes.to_string());
    md.insert("iteration".to_string(), meta.iteration.to_string());
    let n = write_safetensors(&model, &a.out, &md)?;
    println!(
        "wrote {n} tensors of '{}' to {}",
        meta.config.model.name,
        a.out.display()
    );
    if let Some(path) = a.logits {
        let [h, w] = [a.logits_size[0], a.logits_size[1]];
        let logits = model.forward(reference_input(h, w, &device));
        let dims = logits.dims().to_vec();
        let values = logits
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("logits: {e:?}"))?;
        let json = serde_json::json!({
            "model": meta.config.model.name,
            "classes": model.classes,
            "input": [1, 3, h, w],
            "input_formula": "sin(0.13 i + 0.2) + 0.5 cos(0.05 i)",
            "shape": dims,
            "logits": values,
        });
        memseg_data::io::atomic_write(&path, &serde_json::to_vec(&json)?)?;
        println!("wrote logits {dims:?} to {}", path.display());
    }
    Ok(())
}
