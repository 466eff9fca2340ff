//! The state a run starts from: a resumed training state, or fresh weights with the pretrained
//! encoder and the warm-started memory items the config asks for.

use super::{TrainOptions, run_dir};
use crate::checkpoint::{self, CheckpointMeta};
use crate::config::Config;
use crate::step::{Optimizer, optimizer};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::Segmentor;
use std::path::{Path, PathBuf};

pub(super) struct Start {
    pub model: Segmentor,
    pub optim: Optimizer,
    /// The resumed checkpoint's metadata (its position in the run).
    pub resumed: Option<CheckpointMeta>,
    /// What was loaded, for the run log.
    pub notes: Vec<String>,
}

/// The model a run starts from, before the run folder is touched: a loaded training state, or
/// the freshly built network.
// One per run, moved twice: boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
pub(super) enum Initial {
    Resumed {
        model: Segmentor,
        optim: Optimizer,
        meta: CheckpointMeta,
        from: PathBuf,
    },
    Fresh(Segmentor),
}

impl Initial {
    /// Loads the training state `resume_from`, or builds the network `cfg` names.
    pub(super) fn new(cfg: &Config, resume_from: Option<&Path>, device: &Device) -> Result<Self> {
        Ok(match resume_from {
            Some(dir) => {
                let (model, optim, meta) = checkpoint::load_state(dir, device, optimizer(cfg))?;
                Initial::Resumed {
                    model,
                    optim,
                    meta,
                    from: dir.to_path_buf(),
                }
            }
            None => Initial::Fresh(checkpoint::build_model(cfg, device)?),
        })
    }

    pub(super) fn num_params(&self) -> usize {
        match self {
            Initial::Resumed { model, .. } | Initial::Fresh(model) => model.num_params(),
        }
    }
}

/// The state a run starts from. A fresh start clears the folder and writes its config (rank 0,
/// `lead`), then applies the pretrained weights and memory items.
pub(super) fn starting_state(
    cfg: &Config,
    run_dir: &Path,
    opts: &TrainOptions,
    initial: Initial,
    device: &Device,
    lead: bool,
) -> Result<Start> {
    let mut model = match initial {
        Initial::Resumed {
            model,
            optim,
            meta,
            from,
        } => {
            let note = format!(
                "resuming {} from {} (epoch {}, iteration {}): weights, BN statistics, memory items, momentum buffers",
                run_dir.display(),
                from.display(),
                meta.epoch,
                meta.iteration
            );
            return Ok(Start {
                model,
                optim,
                resumed: Some(meta),
                notes: vec![note],
            });
        }
        Initial::Fresh(model) => model,
    };
    if lead {
        run_dir::start_fresh(run_dir, cfg, opts.force)?;
    }
    let mut notes = Vec::new();
    if let Some(p) = &cfg.model.pretrained {
        let (m, report) = memseg_models::import::apply_pretrained(model, p, cfg.model.pretrained_format.as_deref())
            .with_context(|| format!("model.pretrained = {}", p.display()))?;
        model = m;
        notes.push(format!("pretrained weights: {report}"));
    }
    if let Some(p) = &cfg.model.memory_init {
        notes.push(warm_start_memory(&mut model, p, device)?);
    }
    Ok(Start {
        model,
        optim: optimizer(cfg),
        resumed: None,
        notes,
    })
}

/// Installs the items of another run's memory (`model.memory_init`) into a fresh model.
fn warm_start_memory(model: &mut Segmentor, path: &Path, device: &Device) -> Result<String> {
    let Some(mem) = model.memory.as_mut() else {
        bail!("model.memory_init = {}: the model has no memory module", path.display());
    };
    // A run or checkpoint folder, or an items file (the official `memory_{epoch}.pt`, a
    // safetensors file with one K x D tensor).
    let (items, source) = if path.is_dir() {
        let (other, meta) = checkpoint::load(path, device)
            .with_context(|| format!("model.memory_init = {}: cannot load its items", path.display()))?;
        let Some(items) = other.memory.map(|m| m.items.val()) else {
            bail!(
                "model.memory_init = {}: model '{}' there has no memory",
                path.display(),
                meta.config.model.name
            );
        };
        (
            items,
            format!("{} (iteration {})", checkpoint::resolve(path).display(), meta.iteration),
        )
    } else {
        let (values, [k, d]) = memseg_models::import::read_memory_items(path)
            .with_context(|| format!("model.memory_init = {}", path.display()))?;
        (
            Tensor::<2>::from_data(TensorData::new(values, [k, d]), device),
            path.display().to_string(),
        )
    };
    let (want, got) = ([mem.num_items(), mem.dim()], items.dims());
    if want != got {
        bail!(
            "model.memory_init = {}: items are {}x{}, this model needs {}x{}",
            path.display(),
            got[0],
            got[1],
            want[0],
            want[1]
        );
    }
    mem.set_items(items);
    Ok(format!(
        "memory items ({}x{}) warm-started from {source}",
        want[0], want[1]
    ))
}
