//! Run configuration: TOML with defaults from the official code; unknown keys are rejected.

use crate::inference::InferenceConfig;
use anyhow::{Context, Result, bail};
use memseg_data::DatasetKind;
use memseg_data::augment::AugmentConfig;
use memseg_data::photometric::PhotometricConfig;
use memseg_data::synth::SynthConfig;
use memseg_nn::memory::MemoryOptions;
use memseg_nn::precision::Precision;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `"official"` (default: the values as written, which the presets copy from the official
    /// code) or `"paper"`: the paper's recipe applied over them (see [`Config::apply_variant`]).
    pub variant: String,
    pub data: DataConfig,
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            variant: "official".into(),
            data: DataConfig::default(),
            model: ModelConfig::default(),
            train: TrainConfig::default(),
            eval: EvalConfig::default(),
        }
    }
}

/// Which dataset and where.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// `"synthetic"` (generated under `root` when missing), `"rugd"` (the RUGD distribution
    /// unpacked under `root`, split by sequence), `"rugd-list"` (a RUGD-layout tree with
    /// "image label" list files), `"rellis"` (RELLIS-3D under `root`, split by its `.lst` files)
    /// or `"folder"` (`images/` and `masks/` under `root` with a class file).
    pub dataset: DatasetKind,
    /// For `dataset = "rugd"`: `"standard"` or `"ganav"` (GA-Nav's lists swap val and test).
    pub rugd_split: String,
    pub root: PathBuf,
    /// List files relative to `root`.
    pub train_list: PathBuf,
    pub val_list: PathBuf,
    pub test_list: PathBuf,
    /// Generator settings for `dataset = "synthetic"`.
    pub synth: SynthConfig,
    /// For `dataset = "rellis"`: `"memseg"` (MemSeg's table, void -> ignore) or `"benchmark"`
    /// (the RELLIS benchmark's: void and dirt merged into class 0 and ignored; see docs/datasets.md).
    pub rellis_mapping: String,
    /// For `dataset = "rellis"`: reproduce the official evaluation quirk, void scored as dirt in
    /// val and test (training still ignores void). Off by default.
    pub rellis_eval_void_as_dirt: bool,
    /// Map label ids outside the mapping (RELLIS raw ids, folder id masks) to ignore instead of
    /// failing.
    pub unknown_ids_to_ignore: bool,
    /// For `dataset = "folder"`: the class file (TOML), relative to `root` unless absolute.
    pub classes_file: PathBuf,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            dataset: DatasetKind::Synthetic,
            rugd_split: "standard".into(),
            root: PathBuf::from("data/synthetic"),
            train_list: PathBuf::from("list/train.txt"),
            val_list: PathBuf::from("list/val.txt"),
            test_list: PathBuf::from("list/test.txt"),
            synth: SynthConfig::default(),
            rellis_mapping: "memseg".into(),
            rellis_eval_void_as_dirt: false,
            unknown_ids_to_ignore: false,
            classes_file: PathBuf::from("classes.toml"),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// A registry name, e.g. `mobilenetv2-os16-upsampling-mem` (`memseg stats` lists them).
    pub name: String,
    /// Number of classes; 24 for RUGD.
    pub classes: usize,
    /// Number of memory items K.
    pub memory_items: usize,
    /// `"official"` (default: the code that produced the paper's numbers) or `"paper"`.
    pub memory_variant: String,
    /// Individual overrides of the variant's switches (see docs/fidelity.md).
    pub memory: Option<MemoryOptions>,
    /// Warm-start the memory items from another run (a run or checkpoint folder), as the official
    /// RELLIS PSPNet/DANet configs do with `mem_root`.
    pub memory_init: Option<PathBuf>,
    /// Whether gamma is updated by the optimiser (the official DeepLabv3 configs leave it out).
    pub train_gamma: bool,
    /// Build the auxiliary head (weight `train.aux_weight`).
    pub aux_head: bool,
    /// Pretrained weights applied after the model is built (docs/weights.md): a file written by
    /// `memseg weights import`, or a PyTorch / safetensors checkpoint named by `pretrained_format`.
    pub pretrained: Option<PathBuf>,
    /// The layout of `pretrained` (`memseg weights formats`); unset: a memseg file or detected.
    pub pretrained_format: Option<String>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            name: "mobilenetv2-os16-upsampling-mem".into(),
            classes: 24,
            memory_items: 24,
            memory_variant: "official".into(),
            memory: None,
            memory_init: None,
            train_gamma: false,
            aux_head: true,
            pretrained: None,
            pretrained_format: None,
        }
    }
}

impl ModelConfig {
    /// The memory switches in force: the variant's, unless given one by one.
    pub fn memory_options(&self) -> Result<MemoryOptions> {
        if let Some(m) = &self.memory {
            return Ok(m.clone());
        }
        MemoryOptions::from_variant(&self.memory_variant).with_context(|| {
            format!(
                "model.memory_variant = '{}': expected 'official' or 'paper'",
                self.memory_variant
            )
        })
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    /// Crop height and width.
    pub crop: [usize; 2],
    pub scale_min: f32,
    pub scale_max: f32,
    /// Random rotation within ±rotate_max_deg with probability rotate_prob (official: 10°, 0.5).
    pub rotate_max_deg: f32,
    pub rotate_prob: f32,
    /// Probability of the official 5x5 Gaussian blur (0.5).
    pub blur_prob: f32,
    pub flip_prob: f32,
    pub base_lr: f64,
    /// Decoder, aux head and memory gamma learn at `head_lr_mult` x the backbone's rate.
    pub head_lr_mult: f64,
    pub momentum: f64,
    pub weight_decay: f64,
    pub poly_power: f64,
    pub aux_weight: f64,
    pub triplet_weight: f64,
    pub compact_weight: f64,
    /// Optional per-class weights of the cross entropy.
    pub class_weights: Option<Vec<f32>>,
    /// Save a resumable training state every this many iterations (0: at each epoch end).
    pub checkpoint_every: usize,
    /// Training states kept in `checkpoints/` (older ones are deleted).
    pub keep_last: usize,
    /// Validate on the val split every this many epochs (0: never; the official code never does).
    pub val_every: usize,
    pub seed: u64,
    /// Batches decoded ahead of the trainer.
    pub prefetch: usize,
    /// Log a line every this many iterations.
    pub log_every: usize,
    /// Optional photometric augmentation (gamma, brightness, contrast, temperature), off by default.
    pub photometric: PhotometricConfig,
    /// Data-parallel runs only (`mpirun`): batch-norm statistics over the global batch (true)
    /// or over each rank's share, as each GPU of the paper's single-GPU recipe would (false).
    pub sync_batch_norm: bool,
    /// Data-parallel runs only: one memory write from the global batch, so that every rank
    /// holds the same items (true), or the official code's per-GPU writes, which diverge (false).
    pub sync_memory: bool,
    /// `"f32"`, or mixed precision: `"bf16"` or `"f16"` convolutions with f32 weights, batch
    /// norm, memory and losses (`memseg_nn::precision`); `"f16"` adds a dynamic loss scale.
    pub precision: Precision,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 150,
            batch_size: 8,
            crop: [512, 512],
            scale_min: 0.5,
            scale_max: 2.0,
            rotate_max_deg: 10.0,
            rotate_prob: 0.5,
            blur_prob: 0.5,
            flip_prob: 0.5,
            base_lr: 0.01,
            head_lr_mult: 10.0,
            momentum: 0.9,
            weight_decay: 1e-4,
            poly_power: 0.9,
            aux_weight: 0.4,
            triplet_weight: 0.05,
            compact_weight: 0.0,
            class_weights: None,
            checkpoint_every: 0,
            keep_last: 2,
            val_every: 5,
            seed: 0,
            prefetch: 2,
            log_every: 10,
            photometric: PhotometricConfig::default(),
            sync_batch_norm: true,
            sync_memory: true,
            precision: Precision::F32,
        }
    }
}

impl TrainConfig {
    /// What a data-parallel step synchronises.
    pub fn distributed(&self) -> memseg_nn::dist::Settings {
        memseg_nn::dist::Settings {
            sync_batch_norm: self.sync_batch_norm,
            sync_memory: self.sync_memory,
        }
    }

    pub fn augment(&self) -> AugmentConfig {
        AugmentConfig {
            scale_min: self.scale_min,
            scale_max: self.scale_max,
            rotate_max_deg: self.rotate_max_deg,
            rotate_prob: self.rotate_prob,
            blur_prob: self.blur_prob,
            flip_prob: self.flip_prob,
            crop: self.crop,
            photometric: self.photometric.clone(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Average the softmax of the image and its mirror (on in the official evaluation).
    pub flip: bool,
    /// `"official"` (a class absent from ground truth and prediction counts 0), `"present"`
    /// (such classes are skipped, as mmsegmentation's nanmean), `"rellis19"` / `"rellis18"`
    /// (the RELLIS-3D benchmark: class 0 ignored, mean over 19 rows with that row 0, or over 18).
    pub miou: String,
    /// Resize the long side to this before inference (688 RUGD, 960 RELLIS); none = native.
    pub long_side: Option<usize>,
    /// Test scales (multi-scale averages the probabilities).
    pub scales: Vec<f32>,
    /// `"whole"` or `"slide"`.
    pub mode: String,
    /// Sliding-window size (height, width) and stride as a fraction of it.
    pub crop: [usize; 2],
    pub stride_rate: f32,
}

impl Default for EvalConfig {
    fn default() -> Self {
        let i = InferenceConfig::default();
        Self {
            flip: i.flip,
            miou: "present".into(),
            long_side: i.long_side,
            scales: i.scales,
            mode: i.mode,
            crop: i.crop,
            stride_rate: i.stride_rate,
        }
    }
}

impl EvalConfig {
    pub fn inference(&self) -> InferenceConfig {
        InferenceConfig {
            long_side: self.long_side,
            scales: self.scales.clone(),
            flip: self.flip,
            mode: self.mode.clone(),
            crop: self.crop,
            stride_rate: self.stride_rate,
        }
    }
}

impl Config {
    /// Parses TOML; errors name the file and the offending key.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self> {
        let mut cfg: Config = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("{}: {}", origin.display(), with_suggestion(&one_line(&e.to_string()))))?;
        // RELLIS-3D has 19 classes: a config that names the dataset but leaves the class count
        // (and K) at RUGD's defaults gets the dataset's.
        if cfg.data.dataset == DatasetKind::Rellis {
            let model = toml::from_str::<toml::Table>(text)
                .ok()
                .and_then(|t| t.get("model").and_then(|m| m.as_table()).cloned())
                .unwrap_or_default();
            let classes = memseg_data::rellis::CLASSES.len();
            if !model.contains_key("classes") {
                cfg.model.classes = classes;
            }
            if !model.contains_key("memory_items") {
                cfg.model.memory_items = cfg.model.classes;
            }
        }
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", origin.display()))?;
        Ok(cfg)
    }

    /// Reads a config file and applies its `variant`.
    pub fn load(path: &Path) -> Result<Self> {
        let mut cfg = Self::load_resolved(path)?;
        cfg.apply_variant()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    /// Reads a resolved config (a run folder's `config.toml`) as written: its variant was
    /// applied when the run started.
    pub fn load_resolved(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read config", path.display()))?;
        Self::from_toml(&text, path)
    }

    /// `variant = "paper"`: the paper's recipe over the official one. Loss = CE + beta * triplet
    /// (Eq. 12: no aux head, no compactness), gamma trained, the memory equations of the paper,
    /// K = number of classes (Fig. 5: 24 on RUGD), batch 8 for every network (HRNet's official
    /// config uses 6). Everything else (SGD, poly LR, 10x heads, epochs, crop) is the same in both.
    pub fn apply_variant(&mut self) -> Result<()> {
        match self.variant.as_str() {
            "official" => {}
            "paper" => {
                self.model.memory_variant = "paper".into();
                self.model.memory = None;
                self.model.train_gamma = true;
                self.model.aux_head = false;
                self.model.memory_items = self.model.classes;
                self.train.aux_weight = 0.0;
                self.train.compact_weight = 0.0;
                self.train.batch_size = 8;
            }
            other => bail!("variant = '{other}': expected 'official' or 'paper'"),
        }
        self.validate()
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Applies `key=value` overrides (dotted keys, TOML values; bare words are strings). A
    /// `variant` override applies that variant first; the other overrides win over it.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Self> {
        let (variant, rest): (Vec<String>, Vec<String>) = overrides
            .iter()
            .cloned()
            .partition(|o| o.split_once('=').is_some_and(|(k, _)| k.trim() == "variant"));
        if variant.is_empty() {
            return self.merge_overrides(overrides);
        }
        let mut cfg = self.merge_overrides(&variant)?;
        cfg.apply_variant()
            .map_err(|e| anyhow::anyhow!("--set {}: {e}", variant.join(" ")))?;
        cfg.merge_overrides(&rest)
    }

    fn merge_overrides(&self, overrides: &[String]) -> Result<Self> {
        let mut value = toml::Value::try_from(self).context("config to TOML")?;
        for o in overrides {
            let (key, raw) = o
                .split_once('=')
                .with_context(|| format!("--set {o}: expected key=value"))?;
            let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
                .map(|mut t| t.remove("v").unwrap())
                .unwrap_or_else(|_| toml::Value::String(raw.to_string()));
            let mut node = &mut value;
            let parts: Vec<&str> = key.trim().split('.').collect();
            for (i, p) in parts.iter().enumerate() {
                let table = node
                    .as_table_mut()
                    .with_context(|| format!("--set {key}: '{p}' is not inside a table"))?;
                if i + 1 == parts.len() {
                    table.insert(p.to_string(), parsed.clone());
                    break;
                }
                node = table
                    .entry(p.to_string())
                    .or_insert_with(|| toml::Value::Table(Default::default()));
            }
        }
        let text = toml::to_string(&value).context("config to TOML")?;
        Self::from_toml(&text, Path::new("--set"))
    }

    pub fn validate(&self) -> Result<()> {
        memseg_models::lookup(&self.model.name).map_err(anyhow::Error::msg)?;
        if self.model.classes == 0 {
            bail!("model.classes must be at least 1");
        }
        self.model.memory_options()?;
        if let Some(f) = &self.model.pretrained_format {
            memseg_models::Format::parse(f).map_err(|e| anyhow::anyhow!("model.pretrained_format: {e}"))?;
        }
        if self.train.batch_size == 0 {
            bail!("train.batch_size must be at least 1");
        }
        if self.train.crop[0] < 16 || self.train.crop[1] < 16 {
            bail!("train.crop must be at least 16 x 16");
        }
        for (name, p) in [
            ("rotate_prob", self.train.rotate_prob),
            ("blur_prob", self.train.blur_prob),
            ("flip_prob", self.train.flip_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                bail!("train.{name} = {p}: expected a probability in [0, 1]");
            }
        }
        if !(self.train.scale_min > 0.0 && self.train.scale_max >= self.train.scale_min) {
            bail!("train.scale_min must be > 0 and <= train.scale_max");
        }
        if let Some(w) = &self.train.class_weights
            && w.len() != self.model.classes
        {
            bail!(
                "train.class_weights has {} values for {} classes",
                w.len(),
                self.model.classes
            );
        }
        if crate::metrics::MiouConvention::parse(&self.eval.miou).is_none() {
            bail!(
                "eval.miou = '{}': expected 'official', 'present', 'rellis19' or 'rellis18'",
                self.eval.miou
            );
        }
        self.eval.inference().validate()?;
        if !["official", "paper"].contains(&self.variant.as_str()) {
            bail!("variant = '{}': expected 'official' or 'paper'", self.variant);
        }
        self.train
            .photometric
            .validate("train.photometric")
            .map_err(anyhow::Error::msg)?;
        let mapping = memseg_data::rellis::RellisMapping::parse(&self.data.rellis_mapping).with_context(|| {
            format!(
                "data.rellis_mapping = '{}': expected 'memseg' or 'benchmark'",
                self.data.rellis_mapping
            )
        })?;
        let defaults = DataConfig::default();
        if self.data.dataset != DatasetKind::Rellis {
            if self.data.rellis_mapping != defaults.rellis_mapping {
                bail!("data.rellis_mapping applies to dataset = 'rellis' only");
            }
            if self.data.rellis_eval_void_as_dirt {
                bail!("data.rellis_eval_void_as_dirt applies to dataset = 'rellis' only");
            }
        } else {
            if self.data.rellis_eval_void_as_dirt && mapping != memseg_data::rellis::RellisMapping::Memseg {
                bail!(
                    "data.rellis_eval_void_as_dirt reproduces MemSeg's evaluation and applies to rellis_mapping = 'memseg' only"
                );
            }
            if self.model.classes != memseg_data::rellis::CLASSES.len() {
                bail!(
                    "data.dataset = 'rellis' has {} classes but model.classes = {}: set model.classes = {}",
                    memseg_data::rellis::CLASSES.len(),
                    self.model.classes,
                    memseg_data::rellis::CLASSES.len()
                );
            }
        }
        if self.data.dataset != DatasetKind::Folder && self.data.classes_file != defaults.classes_file {
            bail!("data.classes_file applies to dataset = 'folder' only");
        }
        if self.data.unknown_ids_to_ignore && !self.data.dataset.id_labels() {
            bail!("data.unknown_ids_to_ignore applies to dataset = 'rellis' or 'folder' (id labels) only");
        }
        if memseg_data::rugd::RugdSplit::parse(&self.data.rugd_split).is_none() {
            bail!(
                "data.rugd_split = '{}': expected 'standard' or 'ganav'",
                self.data.rugd_split
            );
        }
        Ok(())
    }
}

/// serde names the unknown field and lists the valid ones; add the nearest valid one.
fn with_suggestion(message: &str) -> String {
    let Some(rest) = message.split("unknown field `").nth(1) else {
        return message.to_string();
    };
    let Some(unknown) = rest.split('`').next() else {
        return message.to_string();
    };
    let expected: Vec<&str> = rest
        .split("expected ")
        .nth(1)
        .map(|e| e.split('`').skip(1).step_by(2).collect())
        .unwrap_or_default();
    match expected.iter().min_by_key(|k| edit_distance(unknown, k)) {
        Some(best) if edit_distance(unknown, best) <= 3 => format!("{message} (did you mean `{best}`?)"),
        _ => message.to_string(),
    }
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1];
        for (j, cb) in b.iter().enumerate() {
            cur.push((prev[j] + usize::from(ca != *cb)).min(prev[j + 1] + 1).min(cur[j] + 1));
        }
        prev = cur;
    }
    prev[b.len()]
}

fn one_line(s: &str) -> String {
    s.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}
