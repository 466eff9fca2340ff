//! `memseg data`: check a dataset, convert label PNGs between colours and ids, and measure the
//! training loader's throughput.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use memseg_data::DatasetKind;
use memseg_data::augment::AugmentConfig;
use memseg_data::check::{check_split, class_weights_toml, enet_class_weights};
use memseg_data::convert::{LabelTarget, convert_label, label_files, named_palette, rellis_raw_ids};
use memseg_data::folder::ClassFile;
use memseg_data::layout_frames::{FrameLayout, write_frames};
use memseg_data::loader::TrainLoader;
use memseg_data::rellis;
use memseg_train::Config;
use memseg_train::data::{palette_for, scan_splits};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Subcommand)]
pub enum DataCommand {
    /// Read every pair of every split: list all faults, class pixel frequencies and suggested class weights.
    Check(CheckArgs),
    /// Convert label PNGs from colours to train ids or back (a file or every PNG under a folder).
    Convert(ConvertArgs),
    /// Images per second through the training loader (decode, augmentation, normalisation).
    Bench(BenchDataArgs),
}

pub fn run(a: DataArgs) -> Result<()> {
    match a.command {
        DataCommand::Check(a) => check(a),
        DataCommand::Convert(a) => convert(a),
        DataCommand::Bench(a) => bench(a),
    }
}

/// Which dataset, from a config or from the command line.
#[derive(Args)]
pub struct DatasetArgs {
    /// A TOML config whose [data] section names the dataset.
    #[arg(long, conflicts_with_all = ["dataset", "root"])]
    pub config: Option<PathBuf>,
    /// Override a config key (repeatable), e.g. --set data.root=/data/rugd.
    #[arg(long = "set", requires = "config")]
    pub overrides: Vec<String>,
    /// Without --config: rugd, rellis or folder.
    #[arg(long, requires = "root")]
    pub dataset: Option<String>,
    /// Without --config: the dataset root.
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Folder dataset: the class file (default: classes.toml in the root).
    #[arg(long)]
    pub classes: Option<PathBuf>,
    /// RELLIS-3D: memseg or benchmark.
    #[arg(long)]
    pub rellis_mapping: Option<String>,
}

impl DatasetArgs {
    fn config(&self) -> Result<Config> {
        if let Some(p) = &self.config {
            return Config::load(p)?.with_overrides(&self.overrides);
        }
        let (Some(dataset), Some(root)) = (&self.dataset, &self.root) else {
            bail!("give --config CFG, or --dataset rugd|rellis|folder with --root DIR");
        };
        // The kinds a root alone describes; the others need list files or generator settings.
        let direct = [DatasetKind::Rugd, DatasetKind::Rellis, DatasetKind::Folder];
        let kind = dataset
            .parse::<DatasetKind>()
            .ok()
            .filter(|k| direct.contains(k))
            .with_context(|| {
                format!(
                    "--dataset {dataset}: expected {} (other kinds through --config)",
                    DatasetKind::expected(&direct)
                )
            })?;
        let mut cfg = Config::default();
        cfg.data.dataset = kind;
        cfg.data.root = root.clone();
        if let Some(c) = &self.classes {
            cfg.data.classes_file = std::path::absolute(c).with_context(|| format!("{}: bad path", c.display()))?;
        }
        if let Some(m) = &self.rellis_mapping {
            cfg.data.rellis_mapping = m.clone();
        }
        if kind == DatasetKind::Rellis {
            cfg.model.classes = rellis::CLASSES.len();
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

#[derive(Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
}

pub fn check(a: CheckArgs) -> Result<()> {
    let cfg = a.dataset.config()?;
    let splits = scan_splits(&cfg)?;
    let mut faults = 0usize;
    let mut reports = Vec::new();
    for s in splits {
        let t = Instant::now();
        let r = check_split(s.name, &s.dataset, s.faults);
        let all = r.all_faults(&s.dataset.table_name());
        println!(
            "{}: {} pairs, {} without fault, {} faults ({:.1} s)",
            r.name,
            r.pairs,
            r.good_pairs,
            all.len(),
            t.elapsed().as_secs_f64()
        );
        for f in &all {
            println!("  fault: {f}");
        }
        faults += all.len();
        reports.push((r, s.dataset.palette.clone()));
    }
    let Some((_, palette)) = reports.first() else {
        bail!("{}: no split found", cfg.data.root.display());
    };
    let palette = palette.clone();
    if let Some(path) = &a.dataset.config
        && palette.num_classes() != cfg.model.classes
    {
        println!(
            "  fault: {}: model.classes = {} but the dataset's class table has {} classes",
            path.display(),
            cfg.model.classes,
            palette.num_classes()
        );
        faults += 1;
    }
    println!("\nclass pixel frequencies (percent of the labelled pixels of each split):");
    print!("{:<3} {:<26}", "id", "class");
    for (r, _) in &reports {
        print!(" {:>9}", r.name);
    }
    println!();
    let freqs: Vec<Vec<f64>> = reports.iter().map(|(r, _)| r.frequencies()).collect();
    for (c, info) in palette.classes.iter().enumerate() {
        print!("{c:<3} {:<26}", info.name);
        for f in &freqs {
            print!(" {:>8.4}%", 100.0 * f[c]);
        }
        println!();
    }
    print!("{:<30}", "ignored pixels (255)");
    for (r, _) in &reports {
        print!(" {:>9}", r.ignored);
    }
    println!();
    let (basis, _) = reports.iter().find(|(r, _)| r.name == "train").unwrap_or(&reports[0]);
    let weights = enet_class_weights(&basis.pixels);
    let empty: Vec<&str> = palette
        .classes
        .iter()
        .zip(&basis.pixels)
        .filter(|(_, n)| **n == 0)
        .map(|(c, _)| c.name.as_str())
        .collect();
    println!(
        "\nsuggested class weights (ENet: 1 / ln(1.02 + p), p = class pixels / labelled pixels of the {} split), for [train]:",
        basis.name
    );
    println!("{}", class_weights_toml(&weights));
    if !empty.is_empty() {
        println!(
            "(no pixels in {}: {}; their weight is the bound 1/ln(1.02) and has no effect)",
            basis.name,
            empty.join(", ")
        );
    }
    if faults > 0 {
        bail!("{faults} faults in {} (listed above)", cfg.data.root.display());
    }
    println!("no faults");
    Ok(())
}

#[derive(Args)]
pub struct ConvertArgs {
    /// `ids` (colour PNGs to train-id PNGs) or `colors` (train-id PNGs to colour PNGs).
    #[arg(long)]
    pub to: String,
    /// A label PNG or a folder (every PNG under it, recursively).
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder (the input's relative paths are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// The class table: rugd, rellis or rellis-benchmark (ignored with --classes or --config).
    #[arg(long, default_value = "rugd")]
    pub palette: String,
    /// A folder-dataset class file giving the class table.
    #[arg(long)]
    pub classes: Option<PathBuf>,
    /// A config whose dataset gives the class table.
    #[arg(long, conflicts_with = "classes")]
    pub config: Option<PathBuf>,
    /// The inputs are RELLIS-3D raw-id PNGs, mapped by the table of --palette (rellis: MemSeg's,
    /// rellis-benchmark: the benchmark's) to train ids or colours.
    #[arg(long, conflicts_with_all = ["classes", "config"])]
    pub rellis_raw: bool,
}

pub fn convert(a: ConvertArgs) -> Result<()> {
    let to_ids = match a.to.as_str() {
        "ids" => true,
        "colors" | "colours" => false,
        other => bail!("--to {other}: expected ids or colors"),
    };
    let palette = if let Some(c) = &a.config {
        palette_for(&Config::load(c)?)?
    } else if let Some(c) = &a.classes {
        ClassFile::load(c)?.palette
    } else {
        named_palette(&a.palette).context("--palette")?
    };
    let raw = if a.rellis_raw {
        Some(rellis_raw_ids(&a.palette).context("--rellis-raw")?)
    } else {
        None
    };
    let files = label_files(&a.input, &a.out)?;
    let target = if to_ids { LabelTarget::Ids } else { LabelTarget::Colors };
    let mut failed = Vec::new();
    for (src, dst) in &files {
        if let Err(e) = convert_label(src, dst, target, &palette, raw.as_ref()) {
            println!("  failed: {e:#}");
            failed.push(src);
        }
    }
    println!(
        "converted {} of {} label files to {} under {}",
        files.len() - failed.len(),
        files.len(),
        if to_ids { "train ids" } else { "colours" },
        a.out.display()
    );
    if let Some(first) = failed.first() {
        bail!("{} files failed, the first {}", failed.len(), first.display());
    }
    Ok(())
}

#[derive(Args)]
pub struct BenchDataArgs {
    /// Frames generated per size (one epoch over them is timed).
    #[arg(long, default_value_t = 32)]
    pub frames: usize,
    /// Batch size (the official recipe's 8).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// The thread count besides 1 (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Crop (square).
    #[arg(long, default_value_t = 512)]
    pub crop: usize,
    /// Print the rows as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct BenchRow {
    layout: String,
    width: usize,
    height: usize,
    threads: usize,
    images: usize,
    seconds: f64,
    images_per_s: f64,
    /// Process CPU time over wall time during the run (Linux), e.g. 1.9 with two busy cores.
    cpu_utilisation: Option<f64>,
}

/// User plus system CPU seconds of this process so far (Linux `/proc/self/stat`).
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the 14th and 15th.
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    #[cfg(unix)]
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    #[cfg(not(unix))]
    let hz = 100.0;
    (hz > 0.0).then(|| ticks / hz)
}

/// Writes `n` generated frames in the RUGD layout (PNG images, colour labels) or the RELLIS one
/// (JPEG images, raw-id labels) and returns the dataset over them.
pub fn bench(a: BenchDataArgs) -> Result<()> {
    if a.frames < a.batch || a.batch == 0 {
        bail!("--frames must be at least --batch (and --batch at least 1)");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut counts = vec![1, a.threads.unwrap_or(cores).max(1)];
    counts.dedup();
    let tmp = std::env::temp_dir().join(format!("memseg-bench-data-{}", std::process::id()));
    let aug = AugmentConfig {
        crop: [a.crop, a.crop],
        ..AugmentConfig::default()
    };
    let mut rows = Vec::new();
    let result = (|| -> Result<()> {
        for (layout, w, h) in [(FrameLayout::Rugd, 688, 550), (FrameLayout::Rellis, 1920, 1200)] {
            let ds = Arc::new(write_frames(&tmp.join(layout.name()), layout, w, h, a.frames)?);
            // One untimed pass: the files are in the page cache and every pair is known to load.
            for i in 0..ds.len() {
                ds.load(i)?;
            }
            for &threads in &counts {
                let pool = Arc::new(
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .context("cannot start the thread pool")?,
                );
                let cpu0 = cpu_seconds();
                let t = Instant::now();
                let loader = TrainLoader::spawn_in(Some(pool), ds.clone(), aug.clone(), a.batch, 0, 0, 0, 2);
                let mut images = 0;
                while let Some(b) = loader.next_batch() {
                    images += b?.batch;
                }
                let seconds = t.elapsed().as_secs_f64();
                let cpu_utilisation = cpu0.zip(cpu_seconds()).map(|(a, b)| (b - a) / seconds);
                rows.push(BenchRow {
                    layout: layout.name().into(),
                    width: w,
                    height: h,
                    threads,
                    images,
                    seconds,
                    images_per_s: images as f64 / seconds,
                    cpu_utilisation,
                });
            }
        }
        Ok(())
    })();
    std::fs::remove_dir_all(&tmp).ok();
    result?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "training loader: decode + scale/rotate/blur/flip/crop {}x{} + normalise, batch {}, {} cores",
        a.crop, a.crop, a.batch, cores
    );
    println!(
        "{:<10} {:>10} {:>8} {:>7} {:>9} {:>9} {:>9}",
        "layout", "size", "threads", "images", "seconds", "images/s", "cpu/wall"
    );
    for r in &rows {
        println!(
            "{:<10} {:>10} {:>8} {:>7} {:>9.2} {:>9.2} {:>9}",
            r.layout,
            format!("{}x{}", r.width, r.height),
            r.threads,
            r.images,
            r.seconds,
            r.images_per_s,
            r.cpu_utilisation.map_or("-".into(), |u| format!("{u:.2}"))
        );
    }
    Ok(())
}
