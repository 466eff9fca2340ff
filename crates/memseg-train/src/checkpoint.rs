//! Checkpoints: the model (weights, BN statistics and memory items) as a burnpack file, and a
//! JSON file with everything needed to rebuild it. Both are written atomically.

use crate::config::Config;
use anyhow::{Context, Result};
use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use memseg_data::io::atomic_write;
use memseg_models::{BuildOptions, Segmentor, lookup};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const MODEL_FILE: &str = "model.bpk";
pub const META_FILE: &str = "checkpoint.json";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub config: Config,
    pub epoch: usize,
    pub iteration: usize,
    pub class_names: Vec<String>,
    pub class_colors: Vec<[u8; 3]>,
}

/// Builds the network a config describes (fresh weights, seeded memory items).
pub fn build_model(cfg: &Config, device: &Device) -> Result<Segmentor> {
    let (spec, _) = lookup(&cfg.model.name).map_err(anyhow::Error::msg)?;
    let options = BuildOptions {
        classes: cfg.model.classes,
        memory_items: cfg.model.memory_items,
        memory_options: cfg.model.memory_options()?,
        aux_head: cfg.model.aux_head,
        seed: cfg.train.seed,
    };
    Ok(Segmentor::new(spec, &options, device))
}

/// Writes `dir/model.bpk` and `dir/checkpoint.json`.
pub fn save(dir: &Path, model: &Segmentor, meta: &CheckpointMeta) -> Result<()> {
    let bytes = model
        .valid()
        .into_record()
        .into_bytes()
        .context("serialising the model")?;
    atomic_write(&dir.join(MODEL_FILE), &bytes)?;
    let json = serde_json::to_string_pretty(meta).context("checkpoint metadata to JSON")?;
    atomic_write(&dir.join(META_FILE), json.as_bytes())?;
    Ok(())
}

/// Where a checkpoint lives: a run folder (its `checkpoint/` subfolder) or a checkpoint folder.
pub fn resolve(path: &Path) -> PathBuf {
    if path.join(META_FILE).exists() {
        path.to_path_buf()
    } else {
        path.join("checkpoint")
    }
}

pub fn load_meta(path: &Path) -> Result<CheckpointMeta> {
    let dir = resolve(path);
    let meta_path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&meta_path)
        .with_context(|| format!("{}: no checkpoint here (expected {META_FILE})", path.display()))?;
    serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: corrupt checkpoint metadata ({e})", meta_path.display()))
}

/// Loads a checkpoint onto `device`.
pub fn load(path: &Path, device: &Device) -> Result<(Segmentor, CheckpointMeta)> {
    let meta = load_meta(path)?;
    let dir = resolve(path);
    let model_path = dir.join(MODEL_FILE);
    let bytes =
        std::fs::read(&model_path).with_context(|| format!("{}: cannot read model weights", model_path.display()))?;
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{}: not a memseg model file ({e:?})", model_path.display()))?;
    let model = build_model(&meta.config, device)?
        .try_load_record(record)
        .map_err(|e| {
            anyhow::anyhow!(
                "{}: weights do not fit model '{}' ({e:?})",
                model_path.display(),
                meta.config.model.name
            )
        })?;
    Ok((model, meta))
}
