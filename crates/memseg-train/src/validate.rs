//! Validation during training: mIoU and per-class IoU on the val split under the configured
//! protocol, and the memory statistics the paper discusses (mean pairwise cosine similarity of
//! the items: 0.50 without the triplet loss, 0.19 with it; how many feature positions address
//! each item).

use crate::config::Config;
use crate::evaluate::{evaluate_with, evaluate_with_item_usage};
use crate::inference::Net;
use crate::metrics::MiouConvention;
use anyhow::Result;
use burn::tensor::Device;
use memseg_data::dataset::SegDataset;
use memseg_models::Segmentor;
use serde::{Deserialize, Serialize};
use std::time::Instant;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Validation {
    /// Epochs completed when this validation ran.
    pub epoch: usize,
    /// Iterations completed when this validation ran.
    pub iteration: usize,
    pub convention: String,
    pub miou: f64,
    pub macc: f64,
    pub aacc: f64,
    /// IoU per class (null: the class is absent from ground truth and prediction).
    pub class_iou: Vec<Option<f64>>,
    /// Mean cosine similarity over all pairs of distinct items.
    pub item_similarity: Option<f64>,
    /// Encoder feature positions, over the whole split, whose top-1 item is each item.
    pub item_positions: Option<Vec<u64>>,
    pub seconds: f64,
}

/// Validates `model` (in eval mode, on `device`) over `ds`.
pub fn validate(
    model: &Segmentor,
    ds: &SegDataset,
    cfg: &Config,
    epoch: usize,
    iteration: usize,
    device: &Device,
) -> Result<Validation> {
    let start = Instant::now();
    let convention = MiouConvention::parse(&cfg.eval.miou).expect("validated config");
    // On the CPU, score with memseg's runtime (the engine `memseg eval` uses there, about 3x
    // Burn's speed); elsewhere with the Burn model itself.
    let engine = Net::new(
        model,
        if *device == Device::flex() { "fast" } else { "burn" },
        memseg_runtime::WinogradPolicy::Auto,
    )?;
    let protocol = cfg.eval.inference();
    let (cm, item_similarity, item_positions) = match &model.memory {
        Some(m) => {
            let (cm, usage) = evaluate_with_item_usage(&engine, ds, &protocol, m.num_items(), device)?;
            let (mean, _) = memseg_nn::memory::item_similarity(&m.items.val());
            (cm, Some(mean), Some(usage))
        }
        None => (evaluate_with(&engine, ds, &protocol, None, device)?, None, None),
    };
    Ok(Validation {
        epoch,
        iteration,
        convention: cfg.eval.miou.clone(),
        miou: cm.miou(convention),
        macc: cm.macc(convention),
        aacc: cm.aacc(),
        class_iou: cm.iou(),
        item_similarity,
        item_positions,
        seconds: start.elapsed().as_secs_f64(),
    })
}
