//! `memseg demo`: the README's main job. Generates the synthetic off-road set, trains one compact
//! network with and without memory (several seeds), evaluates every run on the held-out
//! harsh-light test sequences and on the normally lit validation sequences, and writes a
//! Markdown report with the figures, per-class IoU, curves and prediction pictures.

use anyhow::Result;
use burn::module::Module;
use burn::tensor::Device;
use clap::Args;
use memseg_data::io::{atomic_write, write_png_rgb};
use memseg_models::Segmentor;
use memseg_train::bootstrap::paired_miou_difference;
use memseg_train::data::{Splits, open_splits};
use memseg_train::evaluate::{evaluate, evaluate_frames, majority_baseline, predict_sample};
use memseg_train::inference::{InferenceConfig, Net};
use memseg_train::metrics::mean_sd;
use memseg_train::quantize;
use memseg_train::{Config, ConfusionMatrix, MiouConvention, Scores, checkpoint, plot, trainer, visual};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder for data, runs and the report.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Registry model (the memory arm adds `-mem`).
    #[arg(long, default_value = "mobilenetv2-os16-upsampling")]
    pub model: String,
    /// Training seeds per arm.
    #[arg(long, default_value_t = 3)]
    pub seeds: usize,
    /// Epochs per run.
    #[arg(long, default_value_t = 14)]
    pub epochs: usize,
    /// A much smaller run (a smoke test: minutes become seconds, figures become meaningless).
    #[arg(long)]
    pub quick: bool,
}

struct RunResult {
    arm: &'static str,
    seed: u64,
    test: Scores,
    /// One confusion matrix per test frame, for the paired bootstrap.
    test_frames: Vec<ConfusionMatrix>,
    test_official: f64,
    val: Option<Scores>,
    seconds: f64,
    run_dir: PathBuf,
    item_similarity: Option<f64>,
    int8: Int8Result,
}

/// The run's network quantised to int8 (calibrated on the val split), beside the f32 runtime,
/// on the test split.
struct Int8Result {
    f32_miou: f64,
    int8_miou: f64,
    equal_pixels: f64,
}

/// Images of the val split the demo calibrates each run's int8 network on.
const CALIBRATION_IMAGES: usize = 32;

/// Calibrates `model` on the val split (the train split where there is none), writes the
/// calibration beside the run's final checkpoint and compares the int8 runtime with the f32 one
/// on the test split.
fn quantize_run(
    model: &Segmentor,
    cfg: &Config,
    splits: &Splits,
    run_dir: &Path,
    device: &Device,
) -> Result<Int8Result> {
    let (name, flip) = (&cfg.model.name, cfg.eval.flip);
    let calibrate_on = splits.val.as_ref().unwrap_or(&splits.train);
    let calibration = quantize::calibrate(model, calibrate_on, CALIBRATION_IMAGES, || {})?;
    let path = quantize::calibration_path(run_dir);
    let source = format!(
        "{} images of the {} split",
        calibration.images,
        if splits.val.is_some() { "val" } else { "train" }
    );
    quantize::save(&calibration, name, &source, &path)?;
    let f32_net = Net::new(model, "fast", memseg_runtime::WinogradPolicy::Auto)?;
    let int8_net = Net::Fast(Box::new(quantize::compile(
        model,
        &calibration,
        &path,
        crate::settings::winograd(),
    )?));
    let cmp = quantize::compare(
        &f32_net,
        &int8_net,
        &splits.test,
        &InferenceConfig::whole(flip),
        device,
        || {},
    )?;
    Ok(Int8Result {
        f32_miou: cmp.f32.miou(MiouConvention::Present),
        int8_miou: cmp.int8.miou(MiouConvention::Present),
        equal_pixels: cmp.equal_share(),
    })
}

fn base_config(a: &DemoArgs) -> Config {
    let mut cfg = Config::default();
    cfg.data.root = a.out.join("data");
    if a.quick {
        cfg.data.synth.train_sequences = 2;
        cfg.data.synth.val_sequences = 1;
        cfg.data.synth.test_sequences = 3;
        cfg.data.synth.frames_per_sequence = 4;
        cfg.data.synth.width = 96;
        cfg.data.synth.height = 80;
    }
    cfg.model.name = a.model.clone();
    cfg.train.epochs = if a.quick { 1 } else { a.epochs };
    cfg.train.batch_size = 8;
    // The demo scores val and test itself after training (the timing in the README was measured
    // that way); validating during training as well would only repeat that work.
    cfg.train.val_every = 0;
    cfg.train.crop = if a.quick { [64, 64] } else { [112, 112] };
    // The frames are small, so the paper's 0.5-2.0 scale range would crop mostly padding.
    cfg.train.scale_min = 0.75;
    cfg.train.scale_max = 1.5;
    // The demo's reported figures were measured with scale, flip and crop only.
    cfg.train.rotate_prob = 0.0;
    cfg.train.blur_prob = 0.0;
    cfg.train.log_every = 20;
    cfg
}

pub fn run(a: DemoArgs) -> Result<()> {
    let started = Instant::now();
    let device = Device::flex();
    let base = base_config(&a);
    memseg_train::data::ensure_dataset(&base)?;
    let splits = open_splits(&base)?;
    let (major, major_cm) = majority_baseline(&splits.train, &splits.test)?;
    let convention = MiouConvention::Present;
    let names: Vec<String> = splits.train.palette.classes.iter().map(|c| c.name.clone()).collect();
    let mut results = Vec::new();
    for seed in 0..a.seeds as u64 {
        for (arm, name) in [("baseline", a.model.clone()), ("memory", format!("{}-mem", a.model))] {
            let mut cfg = base.clone();
            cfg.model.name = name;
            cfg.train.seed = seed;
            let run_dir = a.out.join("runs").join(format!("{arm}-seed{seed}"));
            tracing::info!("demo: training {arm} seed {seed}");
            // The demo owns its output folder and replaces earlier results in it.
            let r = trainer::train(
                &cfg,
                &run_dir,
                &trainer::TrainOptions {
                    force: true,
                    ..Default::default()
                },
            )?;
            let model = r.model.valid();
            let test_frames = evaluate_frames(
                &model,
                &splits.test,
                &InferenceConfig::whole(cfg.eval.flip),
                None,
                &device,
            )?;
            let mut cm = ConfusionMatrix::new(splits.test.num_classes());
            test_frames.iter().for_each(|f| cm.merge(f));
            let val = match &splits.val {
                Some(v) => Some(Scores::from_matrix(
                    &evaluate(&model, v, cfg.eval.flip, &device)?,
                    convention,
                    names.clone(),
                )),
                None => None,
            };
            let int8 = quantize_run(&model, &cfg, &splits, &run_dir, &device)?;
            let item_similarity = model
                .memory
                .as_ref()
                .map(|m| memseg_nn::memory::item_similarity(&m.items.val()).0);
            results.push(RunResult {
                arm,
                seed,
                test: Scores::from_matrix(&cm, convention, names.clone()),
                test_frames,
                test_official: cm.miou(MiouConvention::Official),
                val,
                seconds: r.seconds,
                run_dir,
                item_similarity,
                int8,
            });
        }
    }
    write_report(
        &a,
        &base,
        &splits,
        &results,
        major,
        &major_cm,
        started.elapsed().as_secs_f64(),
    )
}

fn write_report(
    a: &DemoArgs,
    base: &Config,
    splits: &Splits,
    results: &[RunResult],
    major: u8,
    major_cm: &ConfusionMatrix,
    total_s: f64,
) -> Result<()> {
    let palette = &splits.train.palette;
    let device = Device::flex();
    let mut md = String::new();
    let s = &base.data.synth;
    writeln!(md, "# memseg demo report\n")?;
    writeln!(
        md,
        "Synthetic off-road set (seed {}): {} train, {} val and {} test sequences of {} frames at {}x{} (WxH). \
         Test sequences are lit more harshly than any training sequence (dusk, glare, deep shade); val sequences are lit like training.\n",
        s.seed, s.train_sequences, s.val_sequences, s.test_sequences, s.frames_per_sequence, s.width, s.height
    )?;
    writeln!(
        md,
        "Model `{}` trained from scratch (no pretrained weights can be downloaded here) for {} epochs, batch {}, crop {:?}, \
         SGD lr {} (heads x{}), poly 0.9, augmentation: scale {}-{}, flip, crop (rotation and blur off), memory variant `{}`, K = {}. Evaluation: whole image, flip averaging {}. \
         mIoU convention: **{}**; the official 24-class mean (absent classes = 0) is shown beside it.\n",
        a.model,
        base.train.epochs,
        base.train.batch_size,
        base.train.crop,
        base.train.base_lr,
        base.train.head_lr_mult,
        base.train.scale_min,
        base.train.scale_max,
        base.model.memory_variant,
        base.model.memory_items,
        if base.eval.flip { "on" } else { "off" },
        MiouConvention::Present.describe()
    )?;
    writeln!(md, "## Results\n")?;
    writeln!(
        md,
        "| arm | seed | test mIoU (%) | test mIoU, official 24-class (%) | test aAcc (%) | val mIoU (%) | item cos-sim | train time (s) |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|")?;
    for r in results {
        writeln!(
            md,
            "| {} | {} | {:.2} | {:.2} | {:.2} | {} | {} | {:.0} |",
            r.arm,
            r.seed,
            100.0 * r.test.miou,
            100.0 * r.test_official,
            100.0 * r.test.aacc,
            r.val
                .as_ref()
                .map(|v| format!("{:.2}", 100.0 * v.miou))
                .unwrap_or("-".into()),
            r.item_similarity.map(|v| format!("{v:.3}")).unwrap_or("-".into()),
            r.seconds
        )?;
    }
    writeln!(
        md,
        "| majority class ({}) | - | {:.2} | {:.2} | {:.2} | - | - | - |\n",
        palette.classes[major as usize].name,
        100.0 * major_cm.miou(MiouConvention::Present),
        100.0 * major_cm.miou(MiouConvention::Official),
        100.0 * major_cm.aacc()
    )?;
    let arm_stats = |arm: &str, f: &dyn Fn(&RunResult) -> Option<f64>| {
        let v: Vec<f64> = results.iter().filter(|r| r.arm == arm).filter_map(f).collect();
        mean_sd(&v)
    };
    writeln!(
        md,
        "| arm | runs | test mIoU mean ± sd (%) | val mIoU mean ± sd (%) |\n|---|---|---|---|"
    )?;
    for arm in ["baseline", "memory"] {
        let n = results.iter().filter(|r| r.arm == arm).count();
        let (tm, ts) = arm_stats(arm, &|r| Some(100.0 * r.test.miou));
        let (vm, vs) = arm_stats(arm, &|r| r.val.as_ref().map(|v| 100.0 * v.miou));
        writeln!(md, "| {arm} | {n} | {tm:.2} ± {ts:.2} | {vm:.2} ± {vs:.2} |")?;
    }
    let (_, bs) = arm_stats("baseline", &|r| Some(100.0 * r.test.miou));
    let (_, ms) = arm_stats("memory", &|r| Some(100.0 * r.test.miou));
    writeln!(md, "{}", difference_paragraph(results, splits.test.len(), bs, ms))?;
    writeln!(md, "{}", int8_section(results))?;
    writeln!(md, "## Per-class IoU on the test split (seed 0)\n")?;
    writeln!(md, "| class | baseline | memory |\n|---|---|---|")?;
    let first = |arm: &str| results.iter().find(|r| r.arm == arm && r.seed == 0);
    if let (Some(b), Some(m)) = (first("baseline"), first("memory")) {
        for (c, name) in palette.classes.iter().map(|c| &c.name).enumerate() {
            let f = |s: &Scores| {
                s.per_class_iou[c]
                    .map(|v| format!("{:.2}", 100.0 * v))
                    .unwrap_or("-".into())
            };
            if b.test.per_class_iou[c].is_some() || m.test.per_class_iou[c].is_some() {
                writeln!(md, "| {name} | {} | {} |", f(&b.test), f(&m.test))?;
            }
        }
        writeln!(
            md,
            "\nClasses with no pixel in ground truth or prediction are left out.\n"
        )?;
        writeln!(
            md,
            "## Predictions on held-out frames\n\nEach row: image | ground truth | baseline | memory.\n"
        )?;
        let (bm_model, meta) = checkpoint::load(&b.run_dir, &device)?;
        let (mm_model, _) = checkpoint::load(&m.run_dir, &device)?;
        let pal = meta.palette()?;
        let n = splits.test.len();
        for (k, i) in [0, n / 3, 2 * n / 3].into_iter().enumerate() {
            let img = memseg_data::io::read_rgb(&splits.test.samples[i].image)?;
            let (pb, gt, h, w) = predict_sample(&bm_model, &splits.test, i, true, &device)?;
            let (pm, _, _, _) = predict_sample(&mm_model, &splits.test, i, true, &device)?;
            let row = visual::hstack(&[
                &img,
                &visual::color_mask(&gt, w, h, &pal),
                &visual::color_mask(&pb, w, h, &pal),
                &visual::color_mask(&pm, w, h, &pal),
            ]);
            let file = format!("prediction-{k}.png");
            write_png_rgb(&a.out.join(&file), &row)?;
            writeln!(
                md,
                "![{}]({file})\n",
                splits.test.samples[i].image.file_name().unwrap().to_string_lossy()
            )?;
        }
    }
    write_charts(a, results)?;
    writeln!(
        md,
        "## Training loss and test mIoU\n\n![training loss](loss.png)\n\n![test mIoU per seed](miou.png)\n\n\
         The loss curves are each arm's mean over its seeds of the main cross entropy, per iteration (SVG beside each PNG).\n"
    )?;
    writeln!(
        md,
        "Total demo time: {:.0} s ({} threads).",
        total_s,
        rayon::current_num_threads()
    )?;
    atomic_write(&a.out.join("report.md"), md.as_bytes())?;
    println!("{md}");
    println!("report written to {}", a.out.join("report.md").display());
    Ok(())
}

/// Resamples of the paired bootstrap, and its seed (fixed, so the report is reproducible).
const BOOTSTRAP_RESAMPLES: usize = 2000;
const BOOTSTRAP_SEED: u64 = 0;

/// The report's verdict: memory minus baseline on the test split, with a paired bootstrap 95%
/// interval over the test frames (the same resampled frames for both arms), said plainly.
/// Every run's int8 network beside its f32 one on the test split.
fn int8_section(results: &[RunResult]) -> String {
    let isa = memseg_runtime::quant::Isa::in_use();
    let thin = if isa.thin_blocks_pay() { "int8" } else { "f32" };
    let mut md = format!(
        "## int8 (post-training quantisation)\n\n\
         Each run's network, its dense convolutions quantised to int8 (`memseg quantize`: weights per \
         output channel, input ranges from 32 val images; the depthwise convolutions between two int8 \
         layers and the memory read's two products int8 too; MobileNetV2's thin blocks {thin} on this \
         CPU's int8 path, {isa}), against the same network in the f32 runtime, on the test split \
         (whole images, as above). The calibration is in each run's `final/int8-calibration.json`, \
         for `--engine int8`.\n\n\
         | arm | seed | f32 runtime test mIoU (%) | int8 test mIoU (%) | int8 - f32 (points) | mask pixels equal (%) |\n\
         |---|---|---|---|---|---|\n",
    );
    let mut diffs = Vec::new();
    for r in results {
        let q = &r.int8;
        let d = 100.0 * (q.int8_miou - q.f32_miou);
        diffs.push(d);
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {:.2} | {d:+.2} | {:.2} |",
            r.arm,
            r.seed,
            100.0 * q.f32_miou,
            100.0 * q.int8_miou,
            100.0 * q.equal_pixels
        );
    }
    let (mean, _) = mean_sd(&diffs);
    let worst = diffs
        .iter()
        .copied()
        .fold(0.0f64, |w, d| if d.abs() > w.abs() { d } else { w });
    let _ = writeln!(
        md,
        "\nint8 minus f32 over the {} runs: mean {mean:+.2} points, largest {worst:+.2}.\n",
        diffs.len()
    );
    md
}

fn difference_paragraph(results: &[RunResult], frames: usize, baseline_sd: f64, memory_sd: f64) -> String {
    let arm = |name: &str| -> Vec<Vec<ConfusionMatrix>> {
        results
            .iter()
            .filter(|r| r.arm == name)
            .map(|r| r.test_frames.clone())
            .collect()
    };
    let (base, mem) = (arm("baseline"), arm("memory"));
    if base.is_empty() || mem.is_empty() {
        return "Memory minus baseline: one arm has no runs.\n".into();
    }
    let r = paired_miou_difference(
        &base,
        &mem,
        MiouConvention::Present,
        BOOTSTRAP_RESAMPLES,
        0.95,
        BOOTSTRAP_SEED,
    );
    let seeds = base.len().min(mem.len());
    let seed_sd = baseline_sd.max(memory_sd);
    let spread = if seeds > 1 {
        let within = if (100.0 * r.difference).abs() < seed_sd {
            "; the difference is smaller than that, so other seeds could change its sign"
        } else {
            ""
        };
        format!(
            "over seeds the test mIoU varies by ± {baseline_sd:.2} (baseline) and ± {memory_sd:.2} (memory), one standard deviation{within}"
        )
    } else {
        "with one seed per arm, how much training seeds move the result is not known".into()
    };
    let verdict = if r.low > 0.0 {
        "The interval lies above zero: on these test frames the memory arm scored higher."
    } else if r.high < 0.0 {
        "The interval lies below zero: on these test frames the memory arm scored lower."
    } else {
        "The interval includes zero: these test frames do not show a difference between the arms."
    };
    format!(
        "\nMemory minus baseline on the held-out test split (each arm's mean mIoU over its {seeds} seeds): **{:+.2} mIoU points**, \
         paired bootstrap 95% interval **[{:+.2}, {:+.2}]** ({} resamples of the {frames} test frames, the same frames for both arms). \
         {verdict} The interval covers which frames were tested, not which seeds trained; {spread}.\n",
        100.0 * r.difference,
        100.0 * r.low,
        100.0 * r.high,
        r.resamples
    )
}

/// Per-iteration values of `key` from a run's log.
fn run_curve(r: &RunResult, key: &str) -> Vec<(f64, f64)> {
    plot::read_metrics(&r.run_dir)
        .map(|rows| plot::series_of(&rows, "iteration", key))
        .unwrap_or_default()
}

/// The mean over runs of curves logged at the same iterations (runs of one arm share the
/// recipe, so their iterations match; a run that logged fewer points shortens the mean).
fn mean_curve(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64)> {
    let n = curves.iter().map(Vec::len).min().unwrap_or(0);
    (0..n)
        .map(|i| {
            let y = curves.iter().map(|c| c[i].1).sum::<f64>() / curves.len() as f64;
            (curves[0][i].0, y)
        })
        .collect()
}

/// `loss.png` (each arm's mean main cross entropy per iteration) and `miou.png` (each run's test
/// mIoU against its seed), with SVG beside them.
fn write_charts(a: &DemoArgs, results: &[RunResult]) -> Result<()> {
    let mut loss = plot::Chart::new(
        "Training loss on the synthetic set",
        "iteration",
        "main cross entropy (nats per pixel)",
    );
    let mut miou = plot::Chart::new("Test mIoU per training seed", "training seed", "test mIoU (%)")
        .x_ticks((0..a.seeds).map(|s| s as f64).collect());
    for (k, arm) in ["baseline", "memory"].into_iter().enumerate() {
        let runs: Vec<&RunResult> = results.iter().filter(|r| r.arm == arm).collect();
        let curves: Vec<_> = runs.iter().map(|r| run_curve(r, "main")).collect();
        let name = format!("{arm} (mean of {} seeds)", runs.len());
        loss = loss.series(plot::Series::new(name, mean_curve(&curves), plot::COLORS[k]));
        let points = runs.iter().map(|r| (r.seed as f64, 100.0 * r.test.miou)).collect();
        miou = miou.series(plot::Series::new(arm, points, plot::COLORS[k]).points_only());
    }
    plot::write_chart(&loss, &a.out.join("loss.png"), true)?;
    plot::write_chart(&miou, &a.out.join("miou.png"), true)
}
