//! `memseg quantize`: post-training int8 calibration of a checkpoint, and (with `--check`) the
//! int8 engine's accuracy beside the f32 one's.

use anyhow::{Result, bail};
use clap::Args;
use memseg_train::data::open_splits;
use memseg_train::inference::Net;
use memseg_train::{MiouConvention, checkpoint, quantize};
use std::path::PathBuf;

#[derive(Args)]
pub struct QuantizeArgs {
    /// Run folder or checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The split whose images give the activation ranges: train, val or test.
    #[arg(long, default_value = "val")]
    pub calibrate: String,
    /// Images of that split to calibrate on, evenly spaced (all of them if it has fewer).
    #[arg(long, default_value_t = 32)]
    pub images: usize,
    /// Then evaluate the f32 and the int8 engines on this split: both mIoUs (the run's
    /// convention and protocol) and the share of mask pixels they predict alike.
    #[arg(long)]
    pub check: Option<String>,
}

pub fn run(a: QuantizeArgs) -> Result<()> {
    if a.images == 0 {
        bail!("--images must be at least 1");
    }
    let device = crate::device::parse("cpu")?;
    let (model, meta) = checkpoint::load(&a.checkpoint, &device)?;
    let name = &meta.config.model.name;
    let ds = open_splits(&meta.config)?.take(&a.calibrate)?;
    let count = a.images.min(ds.len());
    let pb = memseg_train::progress::bar(count as u64, "calibrating");
    let calibration = quantize::calibrate(&model, &ds, count, || pb.inc(1))?;
    pb.finish_and_clear();
    let path = quantize::calibration_path(&a.checkpoint);
    let plural = if calibration.images == 1 { "" } else { "s" };
    let source = format!("{} image{plural} of the {} split", calibration.images, a.calibrate);
    quantize::save(&calibration, name, &source, &path)?;
    let quantised = calibration.ranges.iter().filter(|r| r.is_some()).count();
    println!(
        "{name}: input ranges for the {quantised} of {} convolutions int8 runs (MobileNetV2's thin blocks only where the CPU has VNNI, the 3x3 ones of up to 128 channels not on AVX2 without VNNI, where f32 Winograd F(4x4) is faster; the other thin ones, and the depthwise ones not between two int8 layers, stay f32), from {source}; wrote {}",
        calibration.ranges.len(),
        path.display()
    );
    let Some(split) = &a.check else {
        return Ok(());
    };
    let ds = open_splits(&meta.config)?.take(split)?;
    let convention = MiouConvention::parse(&meta.config.eval.miou)
        .ok_or_else(|| anyhow::anyhow!("the run's eval.miou {:?} is not a convention", meta.config.eval.miou))?;
    let icfg = meta.config.eval.inference();
    let f32_net = Net::new(&model, "fast", crate::settings::winograd())?;
    let int8_net = Net::Fast(Box::new(quantize::compile(
        &model,
        &calibration,
        &path,
        crate::settings::winograd(),
    )?));
    let pb = memseg_train::progress::bar(ds.len() as u64, "f32 and int8");
    let cmp = quantize::compare(&f32_net, &int8_net, &ds, &icfg, &device, || pb.inc(1))?;
    pb.finish_and_clear();
    let (f, q) = (100.0 * cmp.f32.miou(convention), 100.0 * cmp.int8.miou(convention));
    println!(
        "on {split} ({} images; {}; {}): mIoU f32 {f:.2}, int8 {q:.2} ({:+.2} points); masks equal on {:.2}% of pixels",
        ds.len(),
        icfg.describe(),
        convention.describe(),
        q - f,
        100.0 * cmp.equal_share()
    );
    Ok(())
}
