//! The subcommands other than `demo`.

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::Args;
use memseg_data::synth::{self, SynthConfig};
use memseg_models::cost::CostScope;
use memseg_models::registry::REGISTRY;
use memseg_models::{BuildOptions, Segmentor};
use memseg_train::checkpoint;
use memseg_train::data::open_splits;
use memseg_train::evaluate::evaluate_with;
use memseg_train::metrics::mean_sd;
use memseg_train::predict::{PredictJob, collect_inputs, predict_images};
use memseg_train::trainer::TrainOptions;
use memseg_train::{Config, MiouConvention, Scores};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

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
    println!("wrote {} sequences to {}", s.sequences.len(), a.out.display());
    Ok(())
}

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config (presets in configs/); not with --resume, which uses the run's own.
    #[arg(long, required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Override a key, e.g. --set train.epochs=2 (repeatable).
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Run folder (config, metrics, curves, checkpoints).
    #[arg(long, required_unless_present = "resume")]
    pub run: Option<PathBuf>,
    /// Continue the run in this folder from its newest checkpoint, exactly.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "run", "overrides", "force"])]
    pub resume: Option<PathBuf>,
    /// Overwrite an existing run folder.
    #[arg(long)]
    pub force: bool,
    /// Stop with a checkpoint once this many iterations are done in all (resume later).
    #[arg(long, value_name = "N")]
    pub stop_after: Option<usize>,
    /// `cpu` or `cuda[:N]` (a build with `--features cuda`); several, comma-separated
    /// (`cuda:0,cuda:1`), train data-parallel with one thread per device; under `mpirun`,
    /// `cuda:local` is the GPU numbered by the process's rank on its machine.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn train(a: TrainArgs) -> Result<()> {
    let (cfg, run, resume) = match &a.resume {
        Some(dir) => {
            let path = dir.join("config.toml");
            if !path.exists() {
                bail!("{}: not a run folder (no config.toml)", dir.display());
            }
            (Config::load_resolved(&path)?, dir.clone(), true)
        }
        None => {
            let config = a.config.as_ref().expect("clap requires --config");
            (
                Config::load(config)?.with_overrides(&a.overrides)?,
                a.run.clone().expect("clap requires --run"),
                false,
            )
        }
    };
    // Ctrl-C once: checkpoint after the current step and exit cleanly; twice: exit at once.
    let stop = Arc::new(AtomicBool::new(false));
    #[cfg(unix)]
    {
        signal_hook::flag::register_conditional_shutdown(signal_hook::consts::SIGINT, 130, stop.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    }
    let devices: Vec<String> = a.device.split(',').map(|d| d.trim().to_string()).collect();
    let options = |device: &str, local_rank: usize| -> Result<TrainOptions> {
        Ok(TrainOptions {
            force: a.force,
            resume,
            stop_after: a.stop_after,
            stop: Some(stop.clone()),
            batch_hook: None,
            device: Some(crate::device::parse_for_rank(device, local_rank)?),
            collective: None,
        })
    };
    let r = if devices.len() > 1 {
        // Several devices of this machine: one thread per device, reductions through the host.
        if memseg_dist::mpi::launched_size().is_some_and(|n| n > 1) {
            bail!(
                "--device {}: under mpirun give each process one device (e.g. cuda:local)",
                a.device
            );
        }
        let per_rank = devices
            .iter()
            .map(|device| options(device, 0))
            .collect::<Result<Vec<_>>>()?;
        memseg_train::launch::train_data_parallel(&cfg, &run, per_rank)?
    } else {
        // Under `mpirun`/`srun` with several processes: data-parallel over MPI.
        let (collective, local_rank) = crate::device::distributed()?;
        let rank = collective.as_ref().map_or(0, |c| c.rank());
        let opts = TrainOptions {
            collective,
            ..options(&devices[0], local_rank)?
        };
        let r = memseg_train::trainer::train(&cfg, &run, &opts)?;
        if rank != 0 {
            return Ok(());
        }
        r
    };
    let best = r
        .best_miou
        .map(|m| format!(", best validation mIoU {:.2}", 100.0 * m))
        .unwrap_or_default();
    if r.finished {
        println!(
            "trained {} for {} iterations in {:.1}s, final loss {:.4}{best}; model in {}",
            cfg.model.name,
            r.iterations,
            r.seconds,
            r.final_loss,
            r.run_dir.join(memseg_train::checkpoint::FINAL_DIR).display()
        );
    } else {
        println!(
            "stopped {} at iteration {}{best}; continue with: memseg train --resume {}",
            cfg.model.name,
            r.iterations,
            r.run_dir.display()
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct RunsArgs {
    /// A run folder, or a folder holding run folders (searched 3 levels deep).
    #[arg(default_value = "runs")]
    pub dir: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn runs(a: RunsArgs) -> Result<()> {
    let runs = memseg_train::runs::list_runs(&a.dir, 3);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&runs)?);
        return Ok(());
    }
    if runs.is_empty() {
        bail!("{}: no run folders here", a.dir.display());
    }
    println!(
        "{:<40} {:<40} {:<13} {:>9} {:>9} {:>9} {:>9}",
        "run", "model", "status", "epoch", "iter", "best mIoU", "loss"
    );
    for r in runs {
        println!(
            "{:<40} {:<40} {:<13} {:>9} {:>9} {:>9} {:>9}",
            r.dir.display().to_string(),
            r.model,
            r.status,
            format!("{}/{}", r.epoch, r.epochs),
            r.iteration,
            r.best_miou
                .map(|m| format!("{:.2}", 100.0 * m))
                .unwrap_or_else(|| "-".into()),
            r.last_loss.map(|l| format!("{l:.4}")).unwrap_or_else(|| "-".into()),
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {
    /// Run folder or checkpoint folder; repeat to compare runs (grouped by model, mean ± sd).
    #[arg(long = "checkpoint", required = true)]
    pub checkpoints: Vec<PathBuf>,
    /// Split: train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// mIoU convention: official, present, rellis19 or rellis18 (default: the run's config).
    #[arg(long)]
    pub miou: Option<String>,
    /// Disable horizontal-flip averaging.
    #[arg(long)]
    pub no_flip: bool,
    /// Resize the long side to this before inference (688 RUGD, 960 RELLIS).
    #[arg(long)]
    pub long_side: Option<usize>,
    /// Test scales, comma-separated (e.g. 0.75,1,1.25).
    #[arg(long, value_delimiter = ',')]
    pub scales: Option<Vec<f32>>,
    /// Sliding-window inference with windows of HxW.
    #[arg(long)]
    pub slide: Option<String>,
    /// Window stride as a fraction of the window.
    #[arg(long)]
    pub stride_rate: Option<f32>,
    /// Folder for the report files (default: <checkpoint>/eval-<split>; with several
    /// checkpoints, a subfolder per checkpoint).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `auto` (memseg's fast runtime on the CPU, Burn on a GPU), `fast`, `int8` (the fast runtime
    /// quantised by `memseg quantize`) or `burn` (to compare).
    #[arg(long, default_value = "auto")]
    pub engine: String,
    /// `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let device = crate::device::parse(&a.device)?;
    let engine = crate::device::engine(&a.engine, &a.device)?;
    let mut groups: Vec<(String, Vec<f64>)> = Vec::new();
    for (n, ckpt) in a.checkpoints.iter().enumerate() {
        let (model, meta) = checkpoint::load(ckpt, &device)?;
        let ds = open_splits(&meta.config)?.take(&a.split)?;
        let conv_name = a.miou.clone().unwrap_or(meta.config.eval.miou.clone());
        let convention = MiouConvention::parse(&conv_name)
            .with_context(|| format!("--miou {conv_name}: expected official, present, rellis19 or rellis18"))?;
        let mut icfg = meta.config.eval.inference();
        icfg.flip &= !a.no_flip;
        if a.long_side.is_some() {
            icfg.long_side = a.long_side;
        }
        if let Some(s) = &a.scales {
            icfg.scales = s.clone();
        }
        if let Some(s) = &a.slide {
            icfg.mode = "slide".into();
            icfg.crop = parse_hw("--slide", s)?;
        }
        if let Some(r) = a.stride_rate {
            icfg.stride_rate = r;
        }
        icfg.validate()?;
        let cm = evaluate_with(
            &crate::device::net(&model, engine, ckpt, &meta.config.model.name)?,
            &ds,
            &icfg,
            None,
            &device,
        )?;
        let scores = Scores::from_matrix(&cm, convention, meta.class_names.clone());
        println!(
            "{} ({}) on {} ({} images); {}; mIoU convention: {}",
            meta.config.model.name,
            ckpt.display(),
            a.split,
            ds.len(),
            icfg.describe(),
            convention.describe()
        );
        println!(
            "mIoU {:.2}  mAcc {:.2}  aAcc {:.2}",
            100.0 * scores.miou,
            100.0 * scores.macc,
            100.0 * scores.aacc
        );
        let out = match (&a.out, a.checkpoints.len()) {
            (Some(o), 1) => o.clone(),
            (Some(o), _) => o.join(format!(
                "{n}-{}",
                ckpt.file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_default()
            )),
            (None, _) => checkpoint::resolve(ckpt).join(format!("eval-{}", a.split)),
        };
        if a.checkpoints.len() == 1 {
            println!("{}", scores.class_table());
        }
        memseg_train::report::write_eval_report(&out, &scores, &cm, &meta.class_names, &meta.class_colors)?;
        println!("wrote {}", out.display());
        match groups.iter_mut().find(|(m, _)| *m == meta.config.model.name) {
            Some((_, v)) => v.push(100.0 * scores.miou),
            None => groups.push((meta.config.model.name.clone(), vec![100.0 * scores.miou])),
        }
    }
    if a.checkpoints.len() > 1 {
        println!("\n{:<40} {:>5} {:>20}", "model", "runs", "mIoU mean ± sd (%)");
        for (m, v) in &groups {
            let (mean, sd) = mean_sd(v);
            println!("{m:<40} {:>5} {:>12.2} ± {sd:<6.2}", v.len(), mean);
        }
    }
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
    /// Images per forward pass (consecutive images of the same size are batched).
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// `auto` (memseg's fast runtime on the CPU, its final upsampling fused with the argmax;
    /// Burn on a GPU), `fast`, `int8` (quantised by `memseg quantize`) or `burn`.
    #[arg(long, default_value = "auto")]
    pub engine: String,
    /// `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn predict(a: PredictArgs) -> Result<()> {
    let device = crate::device::parse(&a.device)?;
    let (model, meta) = checkpoint::load(&a.checkpoint, &device)?;
    let engine = crate::device::engine(&a.engine, &a.device)?;
    let net = crate::device::net(&model, engine, &a.checkpoint, &meta.config.model.name)?;
    let palette = meta.palette()?;
    let inputs = collect_inputs(&a.input)?;
    let job = PredictJob {
        inputs: &inputs,
        out: &a.out,
        palette: &palette,
        batch: a.batch,
        flip: a.flip,
    };
    let pb = memseg_train::progress::bar(inputs.len() as u64, "predicting");
    let t = predict_images(&net, &job, &device, || pb.inc(1))?;
    pb.finish_and_clear();
    println!(
        "{} images in {:.2}s: {:.2} frames/s end to end (decode and PNG writing included), {:.2} frames/s in the network (batch {}); outputs in {}",
        t.images,
        t.seconds,
        t.images as f64 / t.seconds.max(1e-9),
        t.images as f64 / t.network_seconds.max(1e-9),
        a.batch,
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct StatsArgs {
    /// Number of classes (24 for RUGD, as Table I).
    #[arg(long, default_value_t = 24)]
    pub classes: usize,
    /// `all` (every registered network) or `paper` (Table I rows beside the paper and the
    /// official code's figures).
    #[arg(long, default_value = "all")]
    pub table: String,
    /// Input size HxW for the multiply-accumulate count (the paper's figures reproduce at 688x512).
    #[arg(long, default_value = "688x512")]
    pub input: String,
    /// Print the per-layer count of one model.
    #[arg(long)]
    pub detail: Option<String>,
    /// Number of memory items K for the memory variants.
    #[arg(long, default_value_t = 24)]
    pub items: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// An `HxW` size flag (`550x688`); both sides at least 16, the smallest input every network
/// down-samples cleanly. `flag` names the option in the error.
pub fn parse_hw(flag: &str, s: &str) -> Result<[usize; 2]> {
    let p = |v: &str| v.trim().parse::<usize>().ok().filter(|&n| n >= 16);
    match s.split_once(['x', 'X']).map(|(h, w)| (p(h), p(w))) {
        Some((Some(h), Some(w))) => Ok([h, w]),
        _ => bail!("{flag} {s}: expected HxW, e.g. 550x688, both at least 16"),
    }
}

/// GMAC in the official code's scope (what the paper's figures count).
fn gmacs(m: &Segmentor, hw: [usize; 2]) -> f64 {
    m.cost_in(hw, CostScope::Official).total() as f64 / 1e9
}

fn pct(ours: f64, theirs: f64) -> String {
    format!("{:+.1}%", 100.0 * (ours - theirs) / theirs)
}

fn opt2(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into())
}

/// One network's size and cost, as `memseg stats --json` prints it.
#[derive(serde::Serialize)]
struct StatsRow {
    model: String,
    params: usize,
    params_with_memory: usize,
    input: [usize; 2],
    gmacs: f64,
    gmacs_with_memory: f64,
    gmacs_inference: f64,
    gmacs_inference_with_memory: f64,
    memory_gmacs_full: f64,
    memory_gmacs_paper_convention: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    paper: Option<PaperStats>,
}

/// The paper's Table I row and the official code's figures beside ours.
#[derive(serde::Serialize)]
struct PaperStats {
    row: &'static str,
    params_m: f64,
    gflops: (f64, Option<f64>),
    official_688x512: (f64, Option<f64>),
    official_550x688: (f64, Option<f64>),
    compare_at: [usize; 2],
    ours_550x688: [f64; 2],
    ours_at_compare: f64,
}

pub fn stats(a: StatsArgs) -> Result<()> {
    let device = Device::flex();
    let hw = parse_hw("--input", &a.input)?;
    let build = |spec: memseg_models::ModelSpec| {
        let mut o = BuildOptions::new(a.classes);
        o.memory_items = a.items;
        Segmentor::new(spec, &o, &device)
    };
    if let Some(name) = &a.detail {
        let (spec, _) = memseg_models::lookup(name).map_err(anyhow::Error::msg)?;
        let cost = build(spec).cost(hw);
        if a.json {
            println!("{}", serde_json::to_string_pretty(&cost.layers)?);
            return Ok(());
        }
        println!("{name} at {}x{}: {:.3} GMAC", hw[0], hw[1], cost.total() as f64 / 1e9);
        for l in &cost.layers {
            println!("{:<48} {:<11} {:>14} {:?}", l.path, l.op, l.macs, l.output);
        }
        return Ok(());
    }
    let mut rows = Vec::new();
    for entry in REGISTRY {
        if a.table == "paper" && entry.paper.is_none() {
            continue;
        }
        let base = build(entry.spec(false));
        let mem = build(entry.spec(true));
        let mem_cost = mem.cost_in(hw, CostScope::Official);
        let paper = entry.paper.map(|p| PaperStats {
            row: p.label,
            params_m: p.params_m,
            gflops: p.gflops,
            official_688x512: p.official_688x512,
            official_550x688: p.official_550x688,
            compare_at: p.compare_at,
            ours_550x688: [gmacs(&base, [550, 688]), gmacs(&mem, [550, 688])],
            ours_at_compare: gmacs(&base, p.compare_at),
        });
        let row = StatsRow {
            model: entry.spec(false).to_string(),
            params: base.num_trainable_params(),
            params_with_memory: mem.num_trainable_params(),
            input: hw,
            gmacs: gmacs(&base, hw),
            gmacs_with_memory: mem_cost.total() as f64 / 1e9,
            gmacs_inference: base.cost(hw).total() as f64 / 1e9,
            gmacs_inference_with_memory: mem.cost(hw).total() as f64 / 1e9,
            memory_gmacs_full: mem_cost.under("memory") as f64 / 1e9,
            memory_gmacs_paper_convention: mem_cost.memory_similarity as f64 / 1e9,
            paper,
        };
        rows.push(row);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "{} classes; #Param includes the aux head; memory adds only gamma to #Param (its items are state).",
        a.classes
    );
    println!(
        "GMAC = multiply-accumulates (ptflops convention, the paper's 'GFLOPs') at {}x{} (HxW), batch 1, in the official code's scope \
         (its DeepLabv3 class, used for the Upsampling rows too, runs the aux head at inference); 'infer' = what memseg runs (no aux head).",
        hw[0], hw[1]
    );
    if a.table == "paper" {
        println!(
            "\n{:<30} {:>8} {:>6} | {:>15} {:>15} {:>15} {:>7} {:>7} | {:>8} {:>8} | {:>9} {:>9}",
            "model",
            "#Param",
            "paper",
            "GMAC ours",
            "official code",
            "paper",
            "vs code",
            "vs paper",
            "550x688",
            "code",
            "mem full",
            "mem NxDxK"
        );
    } else {
        println!(
            "\n{:<40} {:>10} {:>10} {:>9} {:>10} {:>9} {:>9} {:>10}",
            "model", "#Param (M)", "+memory", "GMAC", "+memory", "infer", "mem full", "mem NxDxK"
        );
    }
    for r in &rows {
        let params = r.params as f64 / 1e6;
        match (&r.paper, a.table == "paper") {
            (Some(p), true) => {
                let (code0, code1) = match hw {
                    [688, 512] => p.official_688x512,
                    [550, 688] => p.official_550x688,
                    _ => (f64::NAN, None),
                };
                let (paper0, paper1) = p.gflops;
                println!(
                    "{:<30} {:>8.4} {:>6.2} | {:>7.2} / {:>5.2} {:>7.2} / {:>5} {:>7.2} / {:>5} {:>7} {:>8} | {:>8.2} {:>8.2} | {:>9.4} {:>9.4}",
                    r.model,
                    params,
                    p.params_m,
                    r.gmacs,
                    r.gmacs_with_memory,
                    code0,
                    opt2(code1),
                    paper0,
                    opt2(paper1),
                    pct(r.gmacs, code0),
                    pct(p.ours_at_compare, paper0),
                    p.ours_550x688[0],
                    p.official_550x688.0,
                    r.memory_gmacs_full,
                    r.memory_gmacs_paper_convention,
                );
            }
            _ => println!(
                "{:<40} {:>10.4} {:>10.6} {:>9.2} {:>10.2} {:>9.2} {:>9.4} {:>10.4}",
                r.model,
                params,
                r.params_with_memory as f64 / 1e6,
                r.gmacs,
                r.gmacs_with_memory,
                r.gmacs_inference,
                r.memory_gmacs_full,
                r.memory_gmacs_paper_convention,
            ),
        }
    }
    if a.table == "paper" {
        println!(
            "\nThe official code does not reproduce two paper figures: MobileNetV2 + Upsampling (8.17 measured vs 4.65 printed; memseg's \
             count of the network as described is near the paper's) and ResNet18 + DANet (23.87 vs 25.61; memseg matches the code). 'vs paper' is taken at the input \
             where the paper's figure reproduces: 688x512 for every row but HRNetV2-W48, whose figure matches 550x688."
        );
    }
    Ok(())
}
