//! Post-training int8 quantisation of a checkpoint: the calibration (each dense convolution's
//! input range over images of a split) is computed once, written beside the checkpoint, and
//! applied whenever the int8 engine compiles the model (the int8 weights follow from the f32
//! ones deterministically, so only the ranges are stored).

use crate::checkpoint;
use crate::evaluate::predict_with;
use crate::inference::{Engine, InferenceConfig};
use crate::metrics::ConfusionMatrix;
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use memseg_data::dataset::SegDataset;
use memseg_models::Segmentor;
use memseg_runtime::quant::Calibration;
use memseg_runtime::{FastModel, Feat, Int8Layers, WinogradPolicy};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The calibration's file name in a checkpoint folder.
pub const CALIBRATION_FILE: &str = "int8-calibration.json";
const FORMAT: &str = "memseg-int8-calibration";

#[derive(Serialize, Deserialize)]
struct CalibrationFile {
    format: String,
    version: u32,
    /// The network it was taken on (a check when it is applied).
    model: String,
    /// Where the images came from (for the record).
    source: String,
    images: usize,
    /// `[min, max]` of each convolution's input in the runtime's order, `null` for those that
    /// stay f32 (a file from before the depthwise ones took ranges leaves those f32).
    ranges: Vec<Option<[f32; 2]>>,
}

/// Where the calibration of a checkpoint (or run folder) lives.
pub fn calibration_path(checkpoint: &Path) -> PathBuf {
    checkpoint::resolve(checkpoint).join(CALIBRATION_FILE)
}

/// The images `calibrate` takes from a split of `len` frames: `count` of them evenly spaced
/// (every frame when the split has no more).
pub fn calibration_frames(len: usize, count: usize) -> Vec<usize> {
    let count = count.min(len);
    (0..count).map(|i| i * len / count).collect()
}

/// Calibrates `model` on `count` frames of `ds` at their native size, normalised as for
/// inference; `on_image` is called after each.
pub fn calibrate(model: &Segmentor, ds: &SegDataset, count: usize, mut on_image: impl FnMut()) -> Result<Calibration> {
    if count == 0 || ds.is_empty() {
        bail!(
            "calibration needs at least one image (the split has {}, asked for {count})",
            ds.len()
        );
    }
    let mut fast = FastModel::compile_with(model, WinogradPolicy::Off);
    let mut images = Vec::new();
    for i in calibration_frames(ds.len(), count) {
        let sample = ds.load(i)?;
        let (h, w) = (sample.image.height() as usize, sample.image.width() as usize);
        images.push(Feat::from_nchw(
            1,
            3,
            h,
            w,
            &memseg_data::augment::normalize_rgb(&sample.image),
        ));
        on_image();
    }
    Ok(fast.calibrate(&images))
}

/// Writes `calibration` to `path` atomically.
pub fn save(calibration: &Calibration, model: &str, source: &str, path: &Path) -> Result<()> {
    let file = CalibrationFile {
        format: FORMAT.into(),
        version: 1,
        model: model.into(),
        source: source.into(),
        images: calibration.images,
        ranges: calibration.ranges.iter().map(|r| r.map(|(lo, hi)| [lo, hi])).collect(),
    };
    let text = serde_json::to_string_pretty(&file)?;
    memseg_data::io::atomic_write(path, text.as_bytes())
}

/// Reads a calibration written by [`save`] for network `model`.
pub fn load(path: &Path, model: &str) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "{}: no int8 calibration (run `memseg quantize --checkpoint <run> --calibrate <split>` first)",
            path.display()
        )
    })?;
    let file: CalibrationFile = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not an int8 calibration file ({e})", path.display()))?;
    if file.format != FORMAT || file.version != 1 {
        bail!(
            "{}: format {:?} version {}, expected {FORMAT:?} version 1",
            path.display(),
            file.format,
            file.version
        );
    }
    if file.model != model {
        bail!(
            "{}: calibrated on network '{}', not '{model}'",
            path.display(),
            file.model
        );
    }
    Ok(Calibration {
        ranges: file.ranges.into_iter().map(|r| r.map(|[lo, hi]| (lo, hi))).collect(),
        images: file.images,
    })
}

/// The int8 runtime for `model` under `calibration`, int8 Winograd as `winograd` says
/// ([`FastModel::apply_calibration`]); errors name `path`.
pub fn compile(
    model: &Segmentor,
    calibration: &Calibration,
    path: &Path,
    winograd: WinogradPolicy,
) -> Result<FastModel> {
    compile_layers(model, calibration, path, winograd, Int8Layers::Paying)
}

/// [`compile`] with the layers `layers` names in int8 ([`FastModel::apply_calibration_to`]).
pub fn compile_layers(
    model: &Segmentor,
    calibration: &Calibration,
    path: &Path,
    winograd: WinogradPolicy,
    layers: Int8Layers,
) -> Result<FastModel> {
    FastModel::compile_int8_to(model, calibration, winograd, layers)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The int8 engine beside the f32 one on the same frames: both confusion matrices, and how
/// many mask pixels the two predict alike.
pub struct Agreement {
    pub f32: ConfusionMatrix,
    pub int8: ConfusionMatrix,
    pub equal_pixels: u64,
    pub pixels: u64,
}

impl Agreement {
    /// The share of mask pixels on which both engines agree.
    pub fn equal_share(&self) -> f64 {
        self.equal_pixels as f64 / self.pixels.max(1) as f64
    }
}

/// Runs the f32 and the int8 engines over every frame of `ds` under `cfg`; `on_frame` is called
/// after each.
pub fn compare(
    f32_engine: &dyn Engine,
    int8_engine: &dyn Engine,
    ds: &SegDataset,
    cfg: &InferenceConfig,
    device: &Device,
    mut on_frame: impl FnMut(),
) -> Result<Agreement> {
    let classes = ds.num_classes();
    let mut out = Agreement {
        f32: ConfusionMatrix::new(classes),
        int8: ConfusionMatrix::new(classes),
        equal_pixels: 0,
        pixels: 0,
    };
    for i in 0..ds.len() {
        let (a, gt, ..) = predict_with(f32_engine, ds, i, cfg, None, device)?;
        let (b, ..) = predict_with(int8_engine, ds, i, cfg, None, device)?;
        out.f32.add(&gt, &a);
        out.int8.add(&gt, &b);
        out.equal_pixels += a.iter().zip(&b).filter(|(x, y)| x == y).count() as u64;
        out.pixels += a.len() as u64;
        on_frame();
    }
    Ok(out)
}
