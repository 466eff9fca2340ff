//! Inference on dataset images and evaluation over a split.

use crate::inference::{
    Engine, InferenceConfig, argmax_planes, infer_probabilities, infer_probabilities_and_addressing, native_addressing,
};
use crate::metrics::ConfusionMatrix;
use crate::shifts::ShiftKind;
use anyhow::Result;
use burn::tensor::Device;
use memseg_data::dataset::SegDataset;

/// Prediction for one dataset image at its native size, whole image with optional flip:
/// (prediction, ground truth, H, W).
pub fn predict_sample(
    model: &dyn Engine,
    ds: &SegDataset,
    i: usize,
    flip: bool,
    device: &Device,
) -> Result<(Vec<u8>, Vec<u8>, usize, usize)> {
    let cfg = InferenceConfig::whole(flip);
    predict_with(model, ds, i, &cfg, None, device)
}

/// Prediction for one dataset image under an inference protocol and an optional illumination
/// shift (kind, strength), at the label's size.
pub fn predict_with(
    model: &dyn Engine,
    ds: &SegDataset,
    i: usize,
    cfg: &InferenceConfig,
    shift: Option<(ShiftKind, f32)>,
    device: &Device,
) -> Result<(Vec<u8>, Vec<u8>, usize, usize)> {
    let mut d = ds.load(i)?;
    if let Some((kind, strength)) = shift {
        kind.apply(&mut d.image, strength);
    }
    let (h, w) = (d.image.height() as usize, d.image.width() as usize);
    let p = infer_probabilities(model, &d.image, cfg, device);
    Ok((argmax_planes(&p, model.classes(), h, w, device), d.labels, h, w))
}

/// Confusion matrix of `model` (in eval mode) over every image of `ds`, whole images.
pub fn evaluate(model: &dyn Engine, ds: &SegDataset, flip: bool, device: &Device) -> Result<ConfusionMatrix> {
    evaluate_with(model, ds, &InferenceConfig::whole(flip), None, device)
}

/// Confusion matrix over every image of `ds` under a protocol and an optional shift.
pub fn evaluate_with(
    model: &dyn Engine,
    ds: &SegDataset,
    cfg: &InferenceConfig,
    shift: Option<(ShiftKind, f32)>,
    device: &Device,
) -> Result<ConfusionMatrix> {
    let mut cm = ConfusionMatrix::new(ds.num_classes());
    for frame in evaluate_frames(model, ds, cfg, shift, device)? {
        cm.merge(&frame);
    }
    Ok(cm)
}

/// One confusion matrix per image of `ds`, in the split's order (for statistics over frames,
/// such as a paired bootstrap); their sum is [`evaluate_with`]'s matrix.
pub fn evaluate_frames(
    model: &dyn Engine,
    ds: &SegDataset,
    cfg: &InferenceConfig,
    shift: Option<(ShiftKind, f32)>,
    device: &Device,
) -> Result<Vec<ConfusionMatrix>> {
    let pb = crate::progress::bar(ds.len() as u64, "evaluating");
    let frames = (0..ds.len())
        .map(|i| {
            let (pred, gt, _, _) = predict_with(model, ds, i, cfg, shift, device)?;
            let mut cm = ConfusionMatrix::new(ds.num_classes());
            cm.add(&gt, &pred);
            pb.inc(1);
            Ok(cm)
        })
        .collect();
    pb.finish_and_clear();
    frames
}

/// [`evaluate_with`] (no shift) and, for a network with `items` memory items, how many encoder
/// positions over the split address each item most, every image at its native size: taken from
/// the protocol's own native-size pass where it runs one, else from one extra encoder pass.
pub fn evaluate_with_item_usage(
    model: &dyn Engine,
    ds: &SegDataset,
    cfg: &InferenceConfig,
    items: usize,
    device: &Device,
) -> Result<(ConfusionMatrix, Vec<u64>)> {
    let mut cm = ConfusionMatrix::new(ds.num_classes());
    let mut usage = vec![0u64; items];
    let pb = crate::progress::bar(ds.len() as u64, "validating");
    for i in 0..ds.len() {
        let d = ds.load(i)?;
        let (h, w) = (d.image.height() as usize, d.image.width() as usize);
        let (p, addressing) = infer_probabilities_and_addressing(model, &d.image, cfg, device);
        let addressing = addressing.or_else(|| native_addressing(model, &d.image, device));
        for id in addressing.into_iter().flatten() {
            usage[id as usize] += 1;
        }
        cm.add(&d.labels, &argmax_planes(&p, model.classes(), h, w, device));
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok((cm, usage))
}

/// The majority-class baseline: predict the most frequent class of `train` everywhere, scored on
/// `test` (same confusion-matrix convention as a model).
pub fn majority_baseline(train: &SegDataset, test: &SegDataset) -> Result<(u8, ConfusionMatrix)> {
    let k = train.num_classes();
    let mut freq = vec![0u64; k];
    for i in 0..train.len() {
        for &l in &train.load(i)?.labels {
            if (l as usize) < k {
                freq[l as usize] += 1;
            }
        }
    }
    let major = (0..k).max_by_key(|&c| freq[c]).unwrap_or(0) as u8;
    let mut cm = ConfusionMatrix::new(k);
    for i in 0..test.len() {
        let gt = test.load(i)?.labels;
        cm.add(&gt, &vec![major; gt.len()]);
    }
    Ok((major, cm))
}
