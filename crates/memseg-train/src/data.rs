//! Opening the dataset a config names.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use memseg_data::DatasetKind;
use memseg_data::dataset::{LabelEncoding, SegDataset};
use memseg_data::folder::{self, ClassFile};
use memseg_data::palette::Palette;
use memseg_data::rellis::{self, RellisMapping};
use memseg_data::rugd::{self, RugdSplit};
use memseg_data::synth::{self, COLORMAP_FILE};
use std::sync::Arc;

pub struct Splits {
    pub train: SegDataset,
    pub val: Option<SegDataset>,
    pub test: SegDataset,
}

impl Splits {
    /// The split a `--split`-style flag names: `train`, `val` or `test`.
    pub fn take(self, name: &str) -> Result<SegDataset> {
        match name {
            "train" => Ok(self.train),
            "val" => self.val.context("this dataset has no val list"),
            "test" => Ok(self.test),
            other => bail!("split {other}: expected train, val or test"),
        }
    }
}

/// One split as listed, with the faults found while listing it (see `memseg data check`).
pub struct ScannedSplit {
    pub name: &'static str,
    pub dataset: SegDataset,
    pub faults: Vec<String>,
}

fn rellis_mapping(cfg: &Config) -> RellisMapping {
    RellisMapping::parse(&cfg.data.rellis_mapping).expect("validated")
}

/// The class table: RELLIS-3D's 19 classes, the folder dataset's class file, or RUGD's (the
/// colormap file shipped in the dataset root when present).
pub fn palette_for(cfg: &Config) -> Result<Palette> {
    match cfg.data.dataset {
        DatasetKind::Rellis => return Ok(rellis::palette(rellis_mapping(cfg))),
        DatasetKind::Folder => return Ok(folder_classes(cfg)?.palette),
        DatasetKind::Synthetic | DatasetKind::Rugd | DatasetKind::RugdList => {}
    }
    let cmap = cfg.data.root.join(COLORMAP_FILE);
    if cmap.exists() {
        let text = std::fs::read_to_string(&cmap)?;
        Palette::from_rugd_colormap(&text).map_err(|e| anyhow::anyhow!("{}: {e}", cmap.display()))
    } else {
        Ok(Palette::rugd())
    }
}

fn folder_classes(cfg: &Config) -> Result<ClassFile> {
    let mut cf = ClassFile::load(&folder::class_file_path(&cfg.data.root, &cfg.data.classes_file))?;
    if let LabelEncoding::Remap(m) = &cf.encoding {
        let mut m = (**m).clone();
        m.unknown_to_ignore = cfg.data.unknown_ids_to_ignore;
        cf.encoding = LabelEncoding::Remap(Arc::new(m));
    }
    Ok(cf)
}

/// Generates the synthetic set when it is the configured dataset and not there yet.
pub fn ensure_dataset(cfg: &Config) -> Result<()> {
    if cfg.data.dataset == DatasetKind::Synthetic && !cfg.data.root.join(&cfg.data.train_list).exists() {
        tracing::info!("generating the synthetic dataset under {}", cfg.data.root.display());
        synth::generate(&cfg.data.root, &cfg.data.synth)?;
    }
    Ok(())
}

/// Lists one split (`None`: an optional val split that is not there) with its listing faults.
fn scan_split(cfg: &Config, palette: &Palette, name: &'static str) -> Result<Option<ScannedSplit>> {
    let root = &cfg.data.root;
    let make = |samples, encoding, faults| {
        Some(ScannedSplit {
            name,
            dataset: SegDataset {
                root: root.clone(),
                samples,
                palette: palette.clone(),
                encoding,
            },
            faults,
        })
    };
    Ok(match cfg.data.dataset {
        DatasetKind::Rugd => {
            let variant = RugdSplit::parse(&cfg.data.rugd_split).expect("validated");
            let (samples, faults) = rugd::scan(root, name, variant)?;
            make(samples, LabelEncoding::Color, faults)
        }
        DatasetKind::Rellis => {
            // The official quirk concerns evaluation only: training always ignores void.
            let void_as_dirt = cfg.data.rellis_eval_void_as_dirt && name != "train";
            let map = rellis::id_map(rellis_mapping(cfg), void_as_dirt, cfg.data.unknown_ids_to_ignore)?;
            let (samples, faults) = rellis::scan(root, name)?;
            make(samples, LabelEncoding::Remap(Arc::new(map)), faults)
        }
        DatasetKind::Folder => {
            let encoding = folder_classes(cfg)?.encoding;
            match folder::scan(root, name)? {
                Some((samples, faults)) if !samples.is_empty() || !faults.is_empty() || name != "val" => {
                    make(samples, encoding, faults)
                }
                _ => None,
            }
        }
        DatasetKind::Synthetic | DatasetKind::RugdList => {
            let list = match name {
                "train" => &cfg.data.train_list,
                "val" => &cfg.data.val_list,
                _ => &cfg.data.test_list,
            };
            if name == "val" && !root.join(list).exists() {
                None
            } else {
                let ds = SegDataset::from_list(root, &root.join(list), palette.clone(), LabelEncoding::Color)?;
                make(ds.samples, LabelEncoding::Color, Vec::new())
            }
        }
    })
}

/// Every split the dataset has (train, val when present, test), each with the faults found while
/// listing it; missing or corrupt files show when the pairs are read.
pub fn scan_splits(cfg: &Config) -> Result<Vec<ScannedSplit>> {
    ensure_dataset(cfg)?;
    let palette = palette_for(cfg)?;
    let mut out = Vec::new();
    for name in ["train", "val", "test"] {
        out.extend(scan_split(cfg, &palette, name)?);
    }
    Ok(out)
}

pub fn open_splits(cfg: &Config) -> Result<Splits> {
    ensure_dataset(cfg)?;
    let palette = palette_for(cfg)?;
    if palette.num_classes() != cfg.model.classes {
        bail!(
            "the dataset's class table has {} classes but model.classes = {}",
            palette.num_classes(),
            cfg.model.classes
        );
    }
    let open = |name: &'static str| -> Result<Option<SegDataset>> {
        let Some(s) = scan_split(cfg, &palette, name)? else {
            return Ok(None);
        };
        if let Some(f) = s.faults.first() {
            if s.faults.len() > 1 {
                bail!(
                    "{f} (and {} more faults; `memseg data check` lists them all)",
                    s.faults.len() - 1
                );
            }
            bail!("{f}");
        }
        if s.dataset.is_empty() {
            bail!(
                "{}: the {name} split has no samples{}",
                cfg.data.root.display(),
                if cfg.data.dataset == DatasetKind::Folder {
                    " (without train.txt / val.txt / test.txt the split is by a hash of the file stem: add lists)"
                } else {
                    ""
                }
            );
        }
        Ok(Some(s.dataset))
    };
    let required = |name: &'static str| -> Result<SegDataset> {
        open(name)?.ok_or_else(|| anyhow::anyhow!("{}: no {name} split", cfg.data.root.display()))
    };
    Ok(Splits {
        train: required("train")?,
        val: open("val")?,
        test: required("test")?,
    })
}
