//! Checkpoints. A checkpoint is a folder: the model (weights, BN statistics and memory items) as
//! a burnpack file, the optimiser state (momentum buffers) when training is to continue, and a
//! JSON file with the configuration, the position in the schedule and the validation results.
//! A folder is written under a temporary name and renamed into place, so a reader (or a resume
//! after a crash) never sees half of one.
//!
//! A run folder holds `checkpoints/iter-NNNNNNNN/` (the last few training states),
//! `best/` (the best model by validation mIoU) and `checkpoint/` (the final model).

use crate::config::Config;
use crate::loss_scale::LossScale;
use crate::step::Optimizer;
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use memseg_data::io::atomic_write;
use memseg_models::{BuildOptions, Segmentor, lookup};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const MODEL_FILE: &str = "model.bpk";
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";
pub const META_FILE: &str = "checkpoint.json";
/// Subfolders of a run folder.
pub const FINAL_DIR: &str = "checkpoint";
pub const BEST_DIR: &str = "best";
pub const STATES_DIR: &str = "checkpoints";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub config: Config,
    /// The epoch in progress (equal to `train.epochs` once training finished).
    pub epoch: usize,
    /// Iterations done in all.
    pub iteration: usize,
    /// Batches of `epoch` already done (a resume skips them).
    #[serde(default)]
    pub batch_in_epoch: usize,
    pub class_names: Vec<String>,
    pub class_colors: Vec<[u8; 3]>,
    /// mIoU of the latest validation at or before this point.
    #[serde(default)]
    pub val_miou: Option<f64>,
    /// Best validation mIoU so far and the iteration it was reached at.
    #[serde(default)]
    pub best_miou: Option<f64>,
    #[serde(default)]
    pub best_iteration: Option<usize>,
    /// Whether the run completed all its epochs.
    #[serde(default)]
    pub finished: bool,
    /// f16 training's loss scale at this point (training states only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scale: Option<LossScale>,
}

impl CheckpointMeta {
    /// The class table the model was trained with (names and colours as saved).
    pub fn palette(&self) -> Result<memseg_data::palette::Palette> {
        let classes = self
            .class_names
            .iter()
            .zip(&self.class_colors)
            .map(|(n, c)| memseg_data::palette::ClassInfo {
                name: n.clone(),
                color: *c,
            })
            .collect();
        memseg_data::palette::Palette::new(classes, vec![]).map_err(anyhow::Error::msg)
    }

    /// The metadata of an untrained model of `config`: iteration 0, no classes named, no
    /// validation (tests and tools that save a model outside a run).
    pub fn untrained(config: &Config) -> Self {
        Self {
            config: config.clone(),
            epoch: 0,
            iteration: 0,
            batch_in_epoch: 0,
            class_names: Vec::new(),
            class_colors: Vec::new(),
            val_miou: None,
            best_miou: None,
            best_iteration: None,
            finished: false,
            loss_scale: None,
        }
    }
}

/// Builds the network a config describes (fresh weights, seeded memory items), with every
/// parameter materialised: Burn initialises parameters lazily from the generator that also
/// draws dropout masks, and a training run must not depend on when the first forward happens.
pub fn build_model(cfg: &Config, device: &Device) -> Result<Segmentor> {
    let (spec, _) = lookup(&cfg.model.name).map_err(anyhow::Error::msg)?;
    let options = BuildOptions {
        classes: cfg.model.classes,
        memory_items: cfg.model.memory_items,
        memory_options: cfg.model.memory_options()?,
        aux_head: cfg.model.aux_head,
        seed: cfg.train.seed,
    };
    let model = Segmentor::new(spec, &options, device);
    model.visit(&mut Materialize);
    Ok(model)
}

struct Materialize;

impl burn::module::ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<burn::tensor::Tensor<D>>) {
        let _ = param.val();
    }
}

fn write_files(dir: &Path, model: &Segmentor, optim: Option<&Optimizer>, meta: &CheckpointMeta) -> Result<()> {
    let bytes = model
        .valid()
        .into_record()
        .into_bytes()
        .context("serialising the model")?;
    atomic_write(&dir.join(MODEL_FILE), &bytes)?;
    let mut meta = meta.clone();
    if let Some(o) = optim {
        meta.loss_scale = o.loss_scale.dynamic.then_some(o.loss_scale);
        let bytes = o
            .sgd
            .into_bytes()
            .map_err(|e| anyhow::anyhow!("serialising the optimiser state: {e:?}"))?;
        atomic_write(&dir.join(OPTIMIZER_FILE), &bytes)?;
    }
    let json = serde_json::to_string_pretty(&meta).context("checkpoint metadata to JSON")?;
    atomic_write(&dir.join(META_FILE), json.as_bytes())?;
    Ok(())
}

/// Writes a checkpoint folder `dir` (model, optimiser state if given, metadata) atomically: into
/// a temporary sibling first, then renamed over `dir`.
pub fn save_state(dir: &Path, model: &Segmentor, optim: Option<&Optimizer>, meta: &CheckpointMeta) -> Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    let name = dir
        .file_name()
        .with_context(|| format!("{}: not a folder path", dir.display()))?
        .to_string_lossy()
        .into_owned();
    std::fs::create_dir_all(parent).with_context(|| format!("{}: cannot create folder", parent.display()))?;
    let tmp = parent.join(format!(".{name}.tmp{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("{}: cannot remove", tmp.display()))?;
    }
    std::fs::create_dir(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    write_files(&tmp, model, optim, meta)?;
    let old = parent.join(format!(".{name}.old{}", std::process::id()));
    if dir.exists() {
        std::fs::rename(dir, &old).with_context(|| format!("{}: cannot move aside", dir.display()))?;
    }
    std::fs::rename(&tmp, dir).with_context(|| format!("{}: cannot move into place", dir.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).ok();
    }
    Ok(())
}

/// Writes a model-only checkpoint (`dir/model.bpk` and `dir/checkpoint.json`).
pub fn save(dir: &Path, model: &Segmentor, meta: &CheckpointMeta) -> Result<()> {
    save_state(dir, model, None, meta)
}

/// The training-state folder of iteration `iteration` in a run folder.
pub fn state_dir(run_dir: &Path, iteration: usize) -> PathBuf {
    run_dir.join(STATES_DIR).join(format!("iter-{iteration:08}"))
}

/// The training states of a run folder, oldest first, as (iteration, folder).
pub fn states(run_dir: &Path) -> Vec<(usize, PathBuf)> {
    let mut out: Vec<(usize, PathBuf)> = std::fs::read_dir(run_dir.join(STATES_DIR))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let it = name.strip_prefix("iter-")?.parse().ok()?;
            e.path().join(META_FILE).exists().then(|| (it, e.path()))
        })
        .collect();
    out.sort();
    out
}

/// Removes all but the newest `keep` training states.
pub fn prune_states(run_dir: &Path, keep: usize) -> Result<()> {
    let all = states(run_dir);
    for (_, dir) in all.iter().take(all.len().saturating_sub(keep.max(1))) {
        std::fs::remove_dir_all(dir).with_context(|| format!("{}: cannot remove old checkpoint", dir.display()))?;
    }
    Ok(())
}

/// Where a checkpoint lives, given a checkpoint folder or a run folder: the run's final model,
/// else its newest training state.
pub fn resolve(path: &Path) -> PathBuf {
    if path.join(META_FILE).exists() {
        return path.to_path_buf();
    }
    let fin = path.join(FINAL_DIR);
    if fin.join(META_FILE).exists() {
        return fin;
    }
    states(path).pop().map(|(_, d)| d).unwrap_or(fin)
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

/// Loads a training state: the model, the optimiser with its momentum buffers (and f16's loss
/// scale), the metadata. Parameter ids travel with the model file, so the buffers find their
/// parameters again.
pub fn load_state(dir: &Path, device: &Device, fresh: Optimizer) -> Result<(Segmentor, Optimizer, CheckpointMeta)> {
    let (model, meta) = load(dir, device)?;
    let path = dir.join(OPTIMIZER_FILE);
    if !path.exists() {
        bail!(
            "{}: no optimiser state here; a final or best model cannot be resumed, only a training state under {STATES_DIR}/",
            dir.display()
        );
    }
    let bytes = std::fs::read(&path).with_context(|| format!("{}: cannot read", path.display()))?;
    stage_optimizer_state_for(device);
    let sgd = fresh
        .sgd
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{}: corrupt optimiser state ({e:?})", path.display()))?;
    // A state saved at another precision resumes with this run's fresh scale.
    let loss_scale = match meta.loss_scale {
        Some(s) if fresh.loss_scale.dynamic => s,
        _ => fresh.loss_scale,
    };
    Ok((model, Optimizer { sgd, loss_scale }, meta))
}

/// Burn's optimiser loading creates the momentum buffers on `Device::default()` and moves them
/// to their parameters' device at the next step. In a build with the `cuda` feature that default
/// is the GPU, which a CPU run may not have: for a CPU run, make the default the CPU
/// (`BURN_DEVICE=flex`) unless the user chose one.
fn stage_optimizer_state_for(device: &Device) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    let on_cpu = matches!(
        device.clone().inner().as_dispatch(),
        burn::backend::DispatchDevice::Flex(_)
    );
    if on_cpu && std::env::var_os("BURN_DEVICE").is_none() {
        // SAFETY: std's environment functions take its environment lock, and Burn reads
        // BURN_DEVICE through them; nothing in this process reads it through libc's getenv.
        ONCE.call_once(|| unsafe { std::env::set_var("BURN_DEVICE", "flex") });
    }
}

/// One tensor of a burnpack file: name, parameter id, values.
pub type PackTensor = (String, Option<u64>, Vec<f64>);

/// The tensors of a burnpack file (a model or an optimiser state) as (name, parameter id,
/// values). Optimiser tensors are named `<param id>.<buffer>`, e.g. the momentum buffers.
pub fn pack_tensors(bytes: Vec<u8>) -> Result<Vec<PackTensor>> {
    let reader = burn_pack::Reader::from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("not a burnpack file ({e:?})"))?;
    let tensors = reader
        .into_tensors()
        .map_err(|e| anyhow::anyhow!("corrupt burnpack file ({e:?})"))?;
    tensors
        .into_iter()
        .map(|t| {
            let (name, dtype, _, id, bytes) = t.into_parts().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let values = match dtype {
                burn::tensor::DType::F32 => bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                    .collect(),
                burn::tensor::DType::F64 => bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect(),
                other => bail!("{name}: expected f32 or f64 values, found {other:?}"),
            };
            Ok((name, id, values))
        })
        .collect()
}
