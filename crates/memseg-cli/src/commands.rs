//! The subcommands other than `demo`.

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::Args;
use memseg_data::io::{atomic_write, encode_png_gray, read_rgb, write_png_rgb};
use memseg_data::palette::{ClassInfo, Palette};
use memseg_data::synth::{self, SynthConfig};
use memseg_models::registry::REGISTRY;
use memseg_models::{BuildOptions, Segmentor};
use memseg_train::checkpoint;
use memseg_train::data::open_splits;
use memseg_train::evaluate::{argmax_ids, evaluate, probabilities};
use memseg_train::{Config, MiouConvention, Scores, visual};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct SynthArgs {
    /// Output folder.
    #[arg(long, default_value = "data/synthetic")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 160)]
    pub width: usize,
    #[arg(long, default_value_t = 128)]
    pub height: usize,
    #[arg(long, default_value_t = 8)]
    pub train_sequences: usize,
    #[arg(long, default_value_t = 2)]
    pub val_sequences: usize,
    #[arg(long, default_value_t = 3)]
    pub test_sequences: usize,
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
}

pub fn synth(a: SynthArgs) -> Result<()> {
    let cfg = SynthConfig {
        seed: a.seed,
        width: a.width,
        height: a.height,
        train_sequences: a.train_sequences,
        val_sequences: a.val_sequences,
        test_sequences: a.test_sequences,
        frames_per_sequence: a.frames,
    };
    let s = synth::generate(&a.out, &cfg)?;
    for q in &s.sequences {
        println!(
            "{:<22} {:<5} {} frames  exposure {:.2} gamma {:.2} temperature {:+.2} shadows {:.0}%",
            q.name,
            q.split,
            q.frames,
            q.lighting.exposure,
            q.lighting.gamma,
            q.lighting.temperature,
            100.0 * q.lighting.shadow_prob
        );
    }
    println!(
        "wrote {} sequences to {}",
        s.sequences.len(),
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config (presets in configs/).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a key, e.g. --set train.epochs=2 (repeatable).
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Run folder (config, metrics, curves, checkpoint).
    #[arg(long)]
    pub run: PathBuf,
    /// Overwrite an existing run folder.
    #[arg(long)]
    pub force: bool,
}

pub fn train(a: TrainArgs) -> Result<()> {
    let cfg = Config::load(&a.config)?.with_overrides(&a.overrides)?;
    let r = memseg_train::trainer::train(&cfg, &a.run, a.force)?;
    println!(
        "trained {} for {} iterations in {:.1}s, final loss {:.4}; checkpoint in {}",
        cfg.model.name,
        r.iterations,
        r.seconds,
        r.final_loss,
        r.run_dir.join("checkpoint").display()
    );
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {
    /// Run folder or checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Split: train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// mIoU convention: official (absent classes count 0) or present (skipped).
    #[arg(long)]
    pub miou: Option<String>,
    /// Disable horizontal-flip averaging.
    #[arg(long)]
    pub no_flip: bool,
    /// Folder for scores.json and per_class.md (default: <checkpoint>/eval-<split>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let device = Device::flex();
    let (model, meta) = checkpoint::load(&a.checkpoint, &device)?;
    let splits = open_splits(&meta.config)?;
    let ds = match a.split.as_str() {
        "train" => splits.train,
        "val" => splits.val.context("this dataset has no val list")?,
        "test" => splits.test,
        other => bail!("--split {other}: expected train, val or test"),
    };
    let conv_name = a.miou.unwrap_or(meta.config.eval.miou.clone());
    let convention = MiouConvention::parse(&conv_name)
        .with_context(|| format!("--miou {conv_name}: expected official or present"))?;
    let cm = evaluate(&model, &ds, !a.no_flip && meta.config.eval.flip, &device)?;
    let scores = Scores::from_matrix(&cm, convention, meta.class_names.clone());
    println!(
        "{} on {} ({} images), mIoU convention: {}",
        meta.config.model.name,
        a.split,
        ds.len(),
        convention.describe()
    );
    println!(
        "mIoU {:.2}  mAcc {:.2}  aAcc {:.2}",
        100.0 * scores.miou,
        100.0 * scores.macc,
        100.0 * scores.aacc
    );
    println!("{}", scores.class_table());
    let out = a
        .out
        .unwrap_or_else(|| checkpoint::resolve(&a.checkpoint).join(format!("eval-{}", a.split)));
    atomic_write(
        &out.join("scores.json"),
        serde_json::to_string_pretty(&scores)?.as_bytes(),
    )?;
    atomic_write(
        &out.join("confusion.json"),
        serde_json::to_string(&cm)?.as_bytes(),
    )?;
    atomic_write(&out.join("per_class.md"), scores.class_table().as_bytes())?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(Args)]
pub struct PredictArgs {
    /// Run folder or checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// An image, a folder of images, or a list file ("image [label]" per line).
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder (colour masks, overlays, id PNGs).
    #[arg(long, default_value = "out/predict")]
    pub out: PathBuf,
    /// Average with the mirrored image.
    #[arg(long)]
    pub flip: bool,
}

fn collect_inputs(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(input)
            .with_context(|| format!("{}: cannot list folder", input.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|e| {
                    ["png", "jpg", "jpeg"].contains(&e.to_string_lossy().to_lowercase().as_str())
                })
            })
            .collect();
        v.sort();
        if v.is_empty() {
            bail!("{}: no PNG or JPEG images in folder", input.display());
        }
        Ok(v)
    } else if input.extension().is_some_and(|e| e == "txt" || e == "lst") {
        let text = std::fs::read_to_string(input)
            .with_context(|| format!("{}: cannot read list", input.display()))?;
        let base = input.parent().unwrap_or(Path::new("."));
        Ok(text
            .lines()
            .filter_map(|l| l.split_whitespace().next())
            .map(|p| base.join(p))
            .collect())
    } else if input.exists() {
        Ok(vec![input.to_path_buf()])
    } else {
        bail!("{}: no such file or folder", input.display())
    }
}

pub fn palette_of(meta: &checkpoint::CheckpointMeta) -> Result<Palette> {
    let classes = meta
        .class_names
        .iter()
        .zip(&meta.class_colors)
        .map(|(n, c)| ClassInfo {
            name: n.clone(),
            color: *c,
        })
        .collect();
    Palette::new(classes, vec![]).map_err(anyhow::Error::msg)
}

pub fn predict(a: PredictArgs) -> Result<()> {
    let device = Device::flex();
    let (model, meta) = checkpoint::load(&a.checkpoint, &device)?;
    let palette = palette_of(&meta)?;
    let inputs = collect_inputs(&a.input)?;
    let start = Instant::now();
    for path in &inputs {
        let img = read_rgb(path)?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        let ex = memseg_data::augment::Example::from_rgb(&img, vec![0; w * h]);
        let p = probabilities(
            &model,
            memseg_data::augment::normalize_chw(&ex),
            h,
            w,
            a.flip,
            &device,
        );
        let ids = argmax_ids(p);
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "image".into());
        let mask = visual::color_mask(&ids, w, h, &palette);
        write_png_rgb(&a.out.join(format!("{stem}_mask.png")), &mask)?;
        write_png_rgb(
            &a.out.join(format!("{stem}_overlay.png")),
            &visual::overlay(&img, &mask, 0.5),
        )?;
        atomic_write(
            &a.out.join(format!("{stem}_ids.png")),
            &encode_png_gray(w as u32, h as u32, &ids)?,
        )?;
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{} images in {:.2}s ({:.2} frames/s, decode and PNG writing included); outputs in {}",
        inputs.len(),
        secs,
        inputs.len() as f64 / secs.max(1e-9),
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct StatsArgs {
    /// Number of classes (24 for RUGD, as Table I).
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn stats(a: StatsArgs) -> Result<()> {
    let device = Device::flex();
    let mut rows = Vec::new();
    for entry in REGISTRY {
        let count = |memory: bool| {
            let spec = entry.spec(memory);
            let m = Segmentor::new(spec, &BuildOptions::new(a.classes), &device);
            (spec.to_string(), m.num_trainable_params())
        };
        let (name, base) = count(false);
        let (_, with_mem) = count(true);
        rows.push(serde_json::json!({
            "model": name,
            "params": base,
            "params_with_memory": with_mem,
            "paper_row": entry.paper_row,
            "paper_params_m": entry.paper_params_m,
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "#Param (M) with {} classes, aux head included; memory items are state, so memory adds only gamma.",
        a.classes
    );
    println!(
        "{:<32} {:>10} {:>12} {:>8} {:>8}  paper row",
        "model", "#Param", "+memory", "paper", "diff"
    );
    for r in rows {
        let p = r["params"].as_u64().unwrap() as f64 / 1e6;
        let pm = r["params_with_memory"].as_u64().unwrap() as f64 / 1e6;
        let (paper, diff) = match r["paper_params_m"].as_f64() {
            Some(v) => (format!("{v:.2}"), format!("{:+.3}", p - v)),
            None => ("-".into(), "-".into()),
        };
        println!(
            "{:<32} {:>10.4} {:>12.6} {:>8} {:>8}  {}",
            r["model"].as_str().unwrap(),
            p,
            pm,
            paper,
            diff,
            r["paper_row"].as_str().unwrap_or("")
        );
    }
    Ok(())
}
