//! `memseg export onnx`: a trained network (or a freshly initialised registry entry, for
//! latency tests) as an ONNX file (docs/deployment.md).

use anyhow::{Result, bail};
use burn::tensor::Device;
use clap::{Args, Subcommand};
use memseg_data::augment::{MEAN, STD};
use memseg_data::io::atomic_write;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_runtime::onnx::{OnnxOptions, OnnxOutput};
use memseg_runtime::{FastModel, Feat, WinogradPolicy};
use memseg_train::checkpoint;
use std::path::PathBuf;

#[derive(Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    pub command: ExportCommand,
}

#[derive(Subcommand)]
pub enum ExportCommand {
    /// The inference graph as ONNX (opset 17): BatchNorm folded, memory items baked in.
    Onnx(OnnxArgs),
}

#[derive(Args)]
pub struct OnnxArgs {
    /// Run folder or checkpoint folder.
    #[arg(long, conflicts_with = "model", required_unless_present = "model")]
    pub checkpoint: Option<PathBuf>,
    /// Instead of a checkpoint: a registry name (`memseg stats`), freshly initialised weights.
    #[arg(long)]
    pub model: Option<String>,
    /// Classes for `--model`.
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// The ONNX file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// A fixed input size HxW (e.g. 550x688). Without it height and width stay symbolic
    /// (not possible for PSPNet, whose pooling bins depend on the input size).
    #[arg(long)]
    pub size: Option<String>,
    /// A fixed batch size (default: symbolic).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Emit the uint8 class-id mask (argmax inside the graph) instead of the logits.
    #[arg(long)]
    pub mask: bool,
    /// Take RGB in 0..255 and normalise inside the graph (default: an input normalised as in
    /// training, (x - mean) / std).
    #[arg(long)]
    pub raw_rgb: bool,
    /// Also write `<out>.sample-input.npy` and `<out>.sample-output.npy`: a fixed input and what
    /// memseg computes for it, to check another runtime's conversion (TensorRT, ONNX Runtime).
    #[arg(long)]
    pub write_sample: bool,
    /// The int8 network in QDQ form (QuantizeLinear/DequantizeLinear around each dense
    /// convolution, int8 weights per output channel), from the checkpoint's calibration
    /// (`memseg quantize`): for ONNX Runtime's, OpenVINO's and TensorRT's int8 kernels.
    #[arg(long, requires = "checkpoint")]
    pub int8: bool,
}

/// A little-endian `.npy` file (format 1.0) of `data` with `shape`.
fn npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let mut header = format!(
        "{{'descr': '{descr}', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// The sample input (NCHW, what the file takes) and memseg's output for it.
fn write_sample(a: &OnnxArgs, fast: &FastModel, options: &OnnxOptions) -> Result<()> {
    let (h, w) = options.size.unwrap_or((64, 80));
    let n = options.batch.unwrap_or(1);
    let plane = h * w;
    // Smooth RGB in 0..255, varied enough to reach several classes.
    let raw: Vec<f32> = (0..n * 3 * plane)
        .map(|i| {
            let (c, p) = ((i / plane) % 3, i % plane);
            let (y, x) = ((p / w) as f32, (p % w) as f32);
            127.5 + 127.5 * (0.21 * x + 0.13 * y + 2.0 * c as f32 + (i / (3 * plane)) as f32).sin()
        })
        .collect();
    let normalised: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let c = (i / plane) % 3;
            (v - MEAN[c]) / STD[c]
        })
        .collect();
    let input = if a.raw_rgb { &raw } else { &normalised };
    let feat = Feat::from_nchw(n, 3, h, w, &normalised);
    let output = match options.output {
        OnnxOutput::Logits => {
            let logits = fast.logits(&feat).to_nchw();
            let bytes: Vec<u8> = logits.iter().flat_map(|v| v.to_le_bytes()).collect();
            npy("<f4", &[n, fast.classes, h, w], &bytes)
        }
        OnnxOutput::Mask => npy("|u1", &[n, h, w], &fast.predict(&feat)),
    };
    let input_bytes: Vec<u8> = input.iter().flat_map(|v| v.to_le_bytes()).collect();
    let with = |suffix: &str| {
        let mut p = a.out.clone().into_os_string();
        p.push(suffix);
        PathBuf::from(p)
    };
    atomic_write(&with(".sample-input.npy"), &npy("<f4", &[n, 3, h, w], &input_bytes))?;
    atomic_write(&with(".sample-output.npy"), &output)?;
    Ok(())
}

pub fn run(a: ExportArgs) -> Result<()> {
    match a.command {
        ExportCommand::Onnx(a) => onnx(a),
    }
}

fn onnx(a: OnnxArgs) -> Result<()> {
    let device = Device::flex();
    let (model, mut metadata) = match (&a.checkpoint, &a.model) {
        (Some(ckpt), _) => {
            let (model, meta) = checkpoint::load(ckpt, &device)?;
            let colors: Vec<String> = meta
                .class_colors
                .iter()
                .map(|c| format!("{},{},{}", c[0], c[1], c[2]))
                .collect();
            let info = vec![
                ("model".to_string(), meta.config.model.name.clone()),
                ("class_names".to_string(), meta.class_names.join(";")),
                ("class_colors".to_string(), colors.join(";")),
            ];
            (model, info)
        }
        (None, Some(name)) => {
            let (spec, _) = lookup(name).map_err(anyhow::Error::msg)?;
            if a.classes == 0 || a.classes > 255 {
                bail!("--classes {}: must be 1..=255 (the mask is uint8)", a.classes);
            }
            let model = Segmentor::new(spec, &BuildOptions::new(a.classes), &device);
            (model, vec![("model".to_string(), name.clone())])
        }
        (None, None) => bail!("give --checkpoint or --model"),
    };
    metadata.push(("mean".into(), format!("{:?}", MEAN)));
    metadata.push(("std".into(), format!("{:?}", STD)));
    if a.batch == Some(0) {
        bail!("--batch must be at least 1");
    }
    let options = OnnxOptions {
        size: a
            .size
            .as_deref()
            .map(|s| crate::commands::parse_hw("--size", s).map(|[h, w]| (h, w)))
            .transpose()?,
        batch: a.batch,
        output: if a.mask { OnnxOutput::Mask } else { OnnxOutput::Logits },
        normalize: a.raw_rgb.then_some((MEAN, STD)),
        metadata,
    };
    // The file holds the weights as trained: no Winograd transform.
    let fast = match (&a.checkpoint, a.int8) {
        (Some(ckpt), true) => {
            let path = memseg_train::quantize::calibration_path(ckpt);
            // The network's name, as the checkpoint's metadata above gave it.
            let name = options
                .metadata
                .iter()
                .find(|(k, _)| k == "model")
                .map_or("", |(_, v)| v.as_str());
            let calibration = memseg_train::quantize::load(&path, name)?;
            // Every calibrated layer, whatever this CPU's int8 path: the same graph everywhere.
            memseg_train::quantize::compile_layers(
                &model,
                &calibration,
                &path,
                WinogradPolicy::Off,
                memseg_runtime::Int8Layers::Calibrated,
            )?
        }
        _ => FastModel::compile_with(&model, WinogradPolicy::Off),
    };
    let bytes = fast.to_onnx(&options).map_err(anyhow::Error::msg)?;
    atomic_write(&a.out, &bytes)?;
    if a.write_sample {
        write_sample(&a, &fast, &options)?;
    }
    let dims = |fixed: Option<String>, name: &str| fixed.unwrap_or_else(|| name.to_string());
    let (h, w) = match options.size {
        Some((h, w)) => (h.to_string(), w.to_string()),
        None => ("height".into(), "width".into()),
    };
    let n = dims(options.batch.map(|b| b.to_string()), "batch");
    let output = match options.output {
        OnnxOutput::Logits => format!("logits float [{n}, {}, {h}, {w}]", fast.classes),
        OnnxOutput::Mask => format!("mask uint8 [{n}, {h}, {w}]"),
    };
    println!(
        "wrote {}{} ({:.1} MB, opset 17): input image float [{n}, 3, {h}, {w}] ({}), output {output}",
        a.out.display(),
        if a.int8 { " (int8 QDQ)" } else { "" },
        bytes.len() as f64 / 1e6,
        if a.raw_rgb { "RGB 0..255" } else { "normalised RGB" },
    );
    Ok(())
}
