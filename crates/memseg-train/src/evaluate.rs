//! Whole-image inference and evaluation over a dataset split.

use crate::metrics::ConfusionMatrix;
use anyhow::Result;
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use memseg_data::dataset::SegDataset;
use memseg_data::loader::make_eval_example;
use memseg_models::Segmentor;

/// Class probabilities (1 x K x H x W) of one normalised CHW image; with `flip`, the average of
/// the image's and its mirror's softmax (the official evaluation).
pub fn probabilities(
    model: &Segmentor,
    chw: Vec<f32>,
    height: usize,
    width: usize,
    flip: bool,
    device: &Device,
) -> Tensor<4> {
    let x = Tensor::<4>::from_data(TensorData::new(chw, [1, 3, height, width]), device);
    let p = softmax(model.forward(x.clone()), 1);
    if !flip {
        return p;
    }
    let pf = softmax(model.forward(x.flip([3])), 1).flip([3]);
    (p + pf).div_scalar(2.0)
}

/// Arg-max class per pixel of a 1 x K x H x W tensor.
pub fn argmax_ids(p: Tensor<4>) -> Vec<u8> {
    let data = p.argmax(1).into_data();
    data.convert::<i64>()
        .try_to_vec::<i64>()
        .expect("argmax gives integers")
        .into_iter()
        .map(|v| v as u8)
        .collect()
}

/// Prediction for one dataset image at its native size.
pub fn predict_sample(
    model: &Segmentor,
    ds: &SegDataset,
    i: usize,
    flip: bool,
    device: &Device,
) -> Result<(Vec<u8>, Vec<u8>, usize, usize)> {
    let b = make_eval_example(ds, i)?;
    let p = probabilities(model, b.images, b.height, b.width, flip, device);
    Ok((argmax_ids(p), b.labels, b.height, b.width))
}

/// Confusion matrix of `model` (in eval mode) over every image of `ds`.
pub fn evaluate(model: &Segmentor, ds: &SegDataset, flip: bool, device: &Device) -> Result<ConfusionMatrix> {
    let mut cm = ConfusionMatrix::new(ds.num_classes());
    let pb = crate::progress::bar(ds.len() as u64, "evaluating");
    for i in 0..ds.len() {
        let (pred, gt, _, _) = predict_sample(model, ds, i, flip, device)?;
        cm.add(&gt, &pred);
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(cm)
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
