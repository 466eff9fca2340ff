//! Opening the dataset a config names.

use crate::config::Config;
use anyhow::{Result, bail};
use memseg_data::dataset::{LabelEncoding, SegDataset};
use memseg_data::palette::Palette;
use memseg_data::rugd::{self, RugdSplit};
use memseg_data::synth::{self, COLORMAP_FILE};

pub struct Splits {
    pub train: SegDataset,
    pub val: Option<SegDataset>,
    pub test: SegDataset,
}

/// The class table: RUGD's, or the colormap file shipped in the dataset root when present.
pub fn palette_for(cfg: &Config) -> Result<Palette> {
    let cmap = cfg.data.root.join(COLORMAP_FILE);
    if cmap.exists() {
        let text = std::fs::read_to_string(&cmap)?;
        Palette::from_rugd_colormap(&text).map_err(|e| anyhow::anyhow!("{}: {e}", cmap.display()))
    } else {
        Ok(Palette::rugd())
    }
}

/// Generates the synthetic set when it is the configured dataset and not there yet.
pub fn ensure_dataset(cfg: &Config) -> Result<()> {
    if cfg.data.dataset == "synthetic" && !cfg.data.root.join(&cfg.data.train_list).exists() {
        tracing::info!("generating the synthetic dataset under {}", cfg.data.root.display());
        synth::generate(&cfg.data.root, &cfg.data.synth)?;
    }
    Ok(())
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
    let root = &cfg.data.root;
    if cfg.data.dataset == "rugd" {
        let variant = RugdSplit::parse(&cfg.data.rugd_split).expect("validated");
        let split = |name: &str| -> Result<SegDataset> {
            Ok(SegDataset {
                root: root.clone(),
                samples: rugd::samples(root, name, variant)?,
                palette: palette.clone(),
                encoding: LabelEncoding::Color,
            })
        };
        return Ok(Splits {
            train: split("train")?,
            val: Some(split("val")?),
            test: split("test")?,
        });
    }
    let open =
        |list: &std::path::Path| SegDataset::from_list(root, &root.join(list), palette.clone(), LabelEncoding::Color);
    let val_path = root.join(&cfg.data.val_list);
    Ok(Splits {
        train: open(&cfg.data.train_list)?,
        val: if val_path.exists() {
            Some(open(&cfg.data.val_list)?)
        } else {
            None
        },
        test: open(&cfg.data.test_list)?,
    })
}
