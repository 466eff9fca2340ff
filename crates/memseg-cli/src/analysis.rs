//! `robustness`, `memory` and `bench`: measuring the paper's claims on trained checkpoints.

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor};
use clap::Args;
use image::{Rgb, RgbImage};
use memseg_data::io::{atomic_write, read_rgb, write_png_rgb};
use memseg_train::data::open_splits;
use memseg_train::evaluate::evaluate_with;
use memseg_train::inference::InferenceConfig;
use memseg_train::metrics::mean_sd;
use memseg_train::shifts::ShiftKind;
use memseg_train::{MiouConvention, checkpoint, plot};
use std::path::PathBuf;

#[derive(Args)]
pub struct RobustnessArgs {
    /// Checkpoints (run folders) to compare, e.g. a baseline and a memory run.
    #[arg(long = "checkpoint", required = true)]
    pub checkpoints: Vec<PathBuf>,
    /// Split to evaluate.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Shift kinds (gamma, brightness, contrast, temperature); all when omitted.
    #[arg(long = "shift")]
    pub shifts: Vec<String>,
    /// mIoU convention: official or present.
    #[arg(long, default_value = "present")]
    pub miou: String,
    /// Average with the mirrored image.
    #[arg(long)]
    pub flip: bool,
    /// `fast` (memseg's CPU runtime), `int8` (quantised by `memseg quantize`) or `burn`.
    #[arg(long, default_value = "fast")]
    pub engine: String,
    #[arg(long, default_value = "out/robustness")]
    pub out: PathBuf,
}

/// The x axis of a sweep: what the strength is, and where the image is unchanged.
fn strength_axis(kind: ShiftKind) -> &'static str {
    match kind {
        ShiftKind::Gamma => "gamma exponent s, v -> v^s (1 = unchanged)",
        ShiftKind::Brightness => "brightness factor (1 = unchanged)",
        ShiftKind::Contrast => "contrast factor about mid-grey (1 = unchanged)",
        ShiftKind::Temperature => "colour temperature shift (0 = unchanged, > 0 warmer)",
    }
}

pub fn robustness(a: RobustnessArgs) -> Result<()> {
    let device = Device::flex();
    let convention =
        MiouConvention::parse(&a.miou).with_context(|| format!("--miou {}: expected official or present", a.miou))?;
    let kinds: Vec<ShiftKind> = if a.shifts.is_empty() {
        ShiftKind::ALL.to_vec()
    } else {
        a.shifts
            .iter()
            .map(|s| {
                ShiftKind::parse(s)
                    .with_context(|| format!("--shift {s}: expected gamma, brightness, contrast or temperature"))
            })
            .collect::<Result<_>>()?
    };
    let mut models = Vec::new();
    for c in &a.checkpoints {
        let (m, meta) = checkpoint::load(c, &device)?;
        models.push((c.clone(), m, meta));
    }
    let ds = open_splits(&models[0].2.config)?.take(&a.split)?;
    // Runs of the same model are one arm: its mean is plotted and its spread printed.
    let mut arms: Vec<String> = Vec::new();
    for (_, _, meta) in &models {
        if !arms.contains(&meta.config.model.name) {
            arms.push(meta.config.model.name.clone());
        }
    }
    let width = models
        .iter()
        .map(|(p, _, _)| label(p).len())
        .chain(arms.iter().map(|a| a.len() + 7))
        .max()
        .unwrap_or(12)
        .max(12);
    let mut report = serde_json::Map::new();
    println!(
        "mIoU (%) on {} ({} images) under illumination shifts; convention: {}",
        a.split,
        ds.len(),
        convention.describe()
    );
    for kind in kinds {
        let strengths = kind.default_strengths();
        println!(
            "\n{:<width$} {}",
            kind.name(),
            strengths.iter().map(|s| format!("{s:>8.2}")).collect::<String>()
        );
        let mut per_model = serde_json::Map::new();
        let mut results: Vec<(String, Vec<f64>)> = Vec::new();
        for (path, model, meta) in &models {
            let engine = crate::device::engine(&a.engine, "cpu")?;
            let net = crate::device::net(model, engine, path, &meta.config.model.name)?;
            let mut values = Vec::new();
            for &s in &strengths {
                let cm = evaluate_with(&net, &ds, &InferenceConfig::whole(a.flip), Some((kind, s)), &device)?;
                values.push(100.0 * cm.miou(convention));
            }
            println!(
                "{:<width$} {}",
                label(path),
                values.iter().map(|v| format!("{v:>8.2}")).collect::<String>()
            );
            per_model.insert(path.display().to_string(), serde_json::json!(values));
            results.push((meta.config.model.name.clone(), values));
        }
        let mut chart = plot::Chart::new(
            format!(
                "Robustness to {} on the {} split ({} images)",
                kind.name(),
                a.split,
                ds.len()
            ),
            strength_axis(kind),
            "mIoU (%)",
        )
        .x_ticks(strengths.iter().map(|&s| s as f64).collect());
        for (k, arm) in arms.iter().enumerate() {
            let runs: Vec<&Vec<f64>> = results.iter().filter(|(m, _)| m == arm).map(|(_, v)| v).collect();
            let stats: Vec<(f64, f64)> = (0..strengths.len())
                .map(|j| mean_sd(&runs.iter().map(|v| v[j]).collect::<Vec<_>>()))
                .collect();
            if runs.len() > 1 {
                println!(
                    "{:<width$} {}",
                    format!("{arm} (mean)"),
                    stats.iter().map(|(m, _)| format!("{m:>8.2}")).collect::<String>()
                );
                println!(
                    "{:<width$} {}",
                    format!("{arm} (sd)"),
                    stats.iter().map(|(_, s)| format!("{s:>8.2}")).collect::<String>()
                );
            }
            let points = strengths
                .iter()
                .zip(&stats)
                .map(|(&s, (m, _))| (s as f64, *m))
                .collect();
            let name = if runs.len() > 1 {
                format!("{arm} (mean of {} runs)", runs.len())
            } else {
                arm.clone()
            };
            chart = chart.series(plot::Series::new(name, points, plot::COLORS[k % plot::COLORS.len()]).with_markers());
            per_model.insert(format!("{arm} (mean, sd)"), serde_json::json!(stats));
        }
        plot::write_chart(&chart, &a.out.join(format!("{}.png", kind.name())), true)?;
        per_model.insert("strengths".into(), serde_json::json!(strengths));
        report.insert(kind.name().into(), serde_json::Value::Object(per_model));
    }
    atomic_write(
        &a.out.join("robustness.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    println!(
        "\nplots (<shift>.png and .svg: mIoU per model against shift strength) and robustness.json in {}",
        a.out.display()
    );
    Ok(())
}

fn label(p: &std::path::Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

#[derive(Args)]
pub struct MemoryArgs {
    /// Run folder or checkpoint of a model with memory.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// An image whose per-pixel item addressing to draw.
    #[arg(long)]
    pub image: Option<PathBuf>,
    #[arg(long, default_value = "out/memory")]
    pub out: PathBuf,
}

/// A distinct colour per item index.
fn item_color(k: usize) -> [u8; 3] {
    let h = (k as f32 * 0.618_034) % 1.0 * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as usize {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let v = if k.is_multiple_of(2) { 230.0 } else { 160.0 };
    [(r * v) as u8, (g * v) as u8, (b * v) as u8]
}

pub fn memory(a: MemoryArgs) -> Result<()> {
    let device = Device::flex();
    let (model, meta) = checkpoint::load(&a.checkpoint, &device)?;
    let Some(mem) = &model.memory else {
        bail!(
            "{}: model '{}' has no memory module",
            a.checkpoint.display(),
            meta.config.model.name
        );
    };
    let (mean, sim) = memseg_nn::memory::item_similarity(&mem.items.val());
    let k = mem.num_items();
    let img = memseg_train::visual::heatmap(&sim, k, -1.0, 1.0, 16);
    write_png_rgb(&a.out.join("item_similarity.png"), &img)?;
    let min = sim
        .iter()
        .enumerate()
        .filter(|(n, _)| n / k != n % k)
        .map(|(_, v)| *v)
        .fold(f32::MAX, f32::min);
    let max = sim
        .iter()
        .enumerate()
        .filter(|(n, _)| n / k != n % k)
        .map(|(_, v)| *v)
        .fold(f32::MIN, f32::max);
    println!(
        "{k} items of dimension {}; gamma = {:.4}",
        mem.dim(),
        mem.gamma
            .val()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap()[0]
    );
    println!(
        "mean pairwise cosine similarity {mean:.4} (off-diagonal min {min:.4}, max {max:.4}); the paper reports 0.50 without and 0.19 with the triplet loss"
    );
    atomic_write(
        &a.out.join("item_similarity.json"),
        serde_json::to_string(&serde_json::json!({"items": k, "mean_pairwise": mean, "matrix": sim}))?.as_bytes(),
    )?;
    if let Some(path) = &a.image {
        let rgb = read_rgb(path)?;
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let x = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(memseg_data::augment::normalize_rgb(&rgb), [1, 3, h, w]),
            &device,
        );
        let addr = model.addressing(x).expect("model has memory");
        let [_, fh, fw] = addr.dims();
        let ids: Vec<i64> = addr.into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
        let mut counts = vec![0usize; k];
        let mut map = RgbImage::new(w as u32, h as u32);
        for (px, py, p) in map.enumerate_pixels_mut() {
            let (fy, fx) = ((py as usize * fh / h).min(fh - 1), (px as usize * fw / w).min(fw - 1));
            *p = Rgb(item_color(ids[fy * fw + fx] as usize));
        }
        for &i in &ids {
            counts[i as usize] += 1;
        }
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "image".into());
        write_png_rgb(
            &a.out.join(format!("{stem}_addressing.png")),
            &memseg_train::visual::hstack(&[&rgb, &map]),
        )?;
        let used = counts.iter().filter(|&&c| c > 0).count();
        println!(
            "{}: {fh}x{fw} feature positions address {used} of {k} items; positions per item {counts:?}",
            path.display()
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}
