//! `memseg ros`: the segmentation node for ROS 2 over rmw_zenoh's conventions, with no ROS
//! install (crates/memseg-ros, docs/deployment.md), and `--bench`, its latency report.

use anyhow::{Result, bail};
use burn::tensor::Device;
use clap::Args;
use image::RgbImage;
use memseg_data::palette::Palette;
use memseg_ros::bench::BenchOptions;
use memseg_ros::node::{NodeOptions, Segmenter};
use memseg_ros::session::SessionOptions;
use memseg_ros::{RosContext, Stats};
use memseg_runtime::{FastModel, Feat};
use memseg_train::{Config, checkpoint, visual};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Args)]
pub struct RosArgs {
    /// Run folder or checkpoint folder (as for `memseg predict --checkpoint`).
    #[arg(long, required_unless_present = "config", conflicts_with = "config")]
    pub run: Option<PathBuf>,
    /// Instead of --run: a TOML config whose network is built with its seeded initial, untrained
    /// weights (for latency measurements and wiring checks; the labels mean nothing).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a key of --config, e.g. --set model.name=resnet18-os16-deeplabv3 (repeatable).
    #[arg(long = "set", requires = "config")]
    pub overrides: Vec<String>,
    /// `fast` (memseg's CPU runtime, f32) or `int8` (quantised by `memseg quantize`; needs --run).
    #[arg(long, default_value = "fast")]
    pub engine: String,
    /// Camera topic (sensor_msgs/msg/Image: rgb8, bgr8 or mono8).
    #[arg(long, default_value = "/camera/image_raw")]
    pub input: String,
    /// The input topic carries sensor_msgs/msg/CompressedImage (JPEG or PNG), e.g.
    /// /camera/image_raw/compressed.
    #[arg(long)]
    pub compressed: bool,
    /// Outputs: <prefix>/labels (mono8 class ids), <prefix>/overlay (rgb8), <prefix>/latency_ms
    /// (std_msgs/msg/Float32).
    #[arg(long, default_value = "/memseg")]
    pub output_prefix: String,
    /// ROS domain id (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    pub domain: Option<u32>,
    #[arg(long, default_value = "memseg")]
    pub node_name: String,
    #[arg(long, default_value = "/")]
    pub namespace: String,
    /// Zenoh session config (JSON5), e.g. one that connects to the robot's rmw_zenohd; default:
    /// $ZENOH_SESSION_CONFIG_URI, else a loopback-only peer that connects to tcp/127.0.0.1:7447.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh endpoints to connect to, replacing the config's (repeatable), e.g. tcp/10.0.0.2:7447.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on, replacing the config's (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Do not publish the colour overlay.
    #[arg(long)]
    pub no_overlay: bool,
    /// Instead of serving: run the node against a stand-in camera on a second Zenoh session
    /// (both in this process, loopback TCP on a private port), send this many frames, report
    /// latency and dropped frames, and exit.
    #[arg(long, value_name = "FRAMES")]
    pub bench: Option<usize>,
    /// Benchmark frame size HxW.
    #[arg(long, default_value = "550x688")]
    pub bench_size: String,
    /// Benchmark camera rate in frames/s; 0: the next frame when the previous labels are back.
    #[arg(long, default_value_t = 0.0)]
    pub bench_fps: f64,
    /// Benchmark warm-up frames (not measured).
    #[arg(long, default_value_t = 3)]
    pub bench_warmup: usize,
}

/// memseg's fast CPU runtime as the node's segmenter: the same normalisation and arg-max as
/// `memseg predict`, and its overlay (mask at alpha 0.5).
struct FastSegmenter {
    model: FastModel,
    palette: Palette,
}

impl Segmenter for FastSegmenter {
    fn labels(&mut self, frame: &RgbImage) -> Result<Vec<u8>> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if w < 16 || h < 16 {
            bail!("a {w}x{h} frame is too small for the network (at least 16x16)");
        }
        let x = memseg_data::augment::normalize_rgb(frame);
        // A frame size the network cannot take must cost one frame, not the node.
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.model.predict(&Feat::from_nchw(1, 3, h, w, &x))
        }))
        .map_err(|_| anyhow::anyhow!("the network failed on a {w}x{h} frame"))
    }

    fn overlay(&self, frame: &RgbImage, labels: &[u8]) -> RgbImage {
        let mask = visual::color_mask(labels, frame.width() as usize, frame.height() as usize, &self.palette);
        visual::overlay(frame, &mask, 0.5)
    }
}

fn load_segmenter(a: &RosArgs) -> Result<FastSegmenter> {
    let device = Device::flex();
    let int8 = match a.engine.as_str() {
        "fast" => false,
        "int8" => true,
        other => bail!("--engine {other}: expected fast or int8"),
    };
    let (model, palette, what) = match (&a.run, &a.config) {
        (Some(run), _) => {
            let (model, meta) = checkpoint::load(run, &device)?;
            let what = format!("{} from {}", meta.config.model.name, checkpoint::resolve(run).display());
            if int8 {
                let path = memseg_train::quantize::calibration_path(run);
                let calibration = memseg_train::quantize::load(&path, &meta.config.model.name)?;
                tracing::info!("compiling {what} for the int8 CPU runtime ({})", path.display());
                return Ok(FastSegmenter {
                    model: memseg_train::quantize::compile(&model, &calibration, &path, crate::settings::winograd())?,
                    palette: meta.palette()?,
                });
            }
            (model, meta.palette()?, what)
        }
        (None, Some(_)) if int8 => bail!("--engine int8 needs --run (a checkpoint calibrated by `memseg quantize`)"),
        (None, Some(cfg)) => {
            let cfg = Config::load(cfg)?.with_overrides(&a.overrides)?;
            let palette = memseg_train::data::palette_for(&cfg)?;
            if palette.num_classes() != cfg.model.classes {
                bail!(
                    "the config's dataset has {} classes but model.classes is {}",
                    palette.num_classes(),
                    cfg.model.classes
                );
            }
            let what = format!("{} with untrained (seeded) weights", cfg.model.name);
            (checkpoint::build_model(&cfg, &device)?, palette, what)
        }
        (None, None) => bail!("give --run RUN_DIR or --config FILE"),
    };
    tracing::info!("compiling {what} for the fast CPU runtime");
    Ok(FastSegmenter {
        model: FastModel::compile_with(&model, crate::settings::winograd()),
        palette,
    })
}

fn domain(a: &RosArgs) -> Result<u32> {
    match (a.domain, std::env::var("ROS_DOMAIN_ID")) {
        (Some(d), _) => Ok(d),
        (None, Ok(v)) if !v.trim().is_empty() => v
            .trim()
            .parse()
            .map_err(|_| anyhow::anyhow!("ROS_DOMAIN_ID={v}: not a number")),
        _ => Ok(0),
    }
}

fn print_stats(stats: &Stats) {
    println!("{}", stats.summary());
}

pub fn run(a: RosArgs) -> Result<()> {
    let domain = domain(&a)?;
    let opts = NodeOptions {
        namespace: a.namespace.clone(),
        name: a.node_name.clone(),
        input: a.input.clone(),
        compressed: a.compressed,
        output_prefix: a.output_prefix.clone(),
        overlay: !a.no_overlay,
    };
    // Check the names before the (slow) model load.
    memseg_ros::graph::resolve_name(&opts.namespace, &opts.input)?;
    memseg_ros::graph::resolve_name(&opts.namespace, &opts.output_prefix)?;
    if let Some(frames) = a.bench {
        if a.compressed {
            bail!("--bench sends raw rgb8 Images; drop --compressed");
        }
        let [height, width] = crate::commands::parse_hw("--bench-size", &a.bench_size)?.map(|v| v as u32);
        let mut seg = load_segmenter(&a)?;
        return bench(&opts, &mut seg, domain, frames, width, height, &a);
    }
    let mut seg = load_segmenter(&a)?;
    let session = memseg_ros::session::open(&SessionOptions {
        config_file: a.zenoh_config.clone(),
        connect: a.connect.clone(),
        listen: a.listen.clone(),
    })?;
    // Ctrl-C or SIGTERM once: finish the frame in hand, print the summary, exit; twice: at once.
    let stop = Arc::new(AtomicBool::new(false));
    #[cfg(unix)]
    {
        signal_hook::flag::register_conditional_shutdown(signal_hook::consts::SIGINT, 130, stop.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    }
    let ctx = RosContext::new(session, domain);
    let stats = memseg_ros::node::run(&ctx, &opts, &mut seg, &stop)?;
    print_stats(&stats);
    Ok(())
}

fn bench(
    opts: &NodeOptions,
    seg: &mut FastSegmenter,
    domain: u32,
    frames: usize,
    width: u32,
    height: u32,
    a: &RosArgs,
) -> Result<()> {
    if a.zenoh_config.is_some() || !a.connect.is_empty() || !a.listen.is_empty() {
        bail!("--bench uses two private loopback sessions; drop --zenoh-config, --connect and --listen");
    }
    let (node_session, camera_session) = memseg_ros::session::loopback_pair()?;
    let node_ctx = RosContext::new(node_session, domain);
    let camera_ctx = RosContext::new(camera_session, domain);
    let b = BenchOptions {
        frames,
        width,
        height,
        fps: a.bench_fps,
        warmup: a.bench_warmup,
    };
    let report = memseg_ros::bench::run(&node_ctx, &camera_ctx, opts, seg, &b)?;
    println!(
        "memseg ros --bench: {} rayon threads, node and camera in one process over loopback TCP",
        rayon::current_num_threads()
    );
    println!("{}", report.summary(&b));
    Ok(())
}
