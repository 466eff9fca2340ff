//! `memseg`: train, evaluate and run memory-augmented segmentation networks.

mod analysis;
mod bench;
mod commands;
#[cfg(all(feature = "cuda", unix))]
mod cuda_check;
mod data_cmd;
mod demo;
mod device;
mod export_cmd;
mod peers;
mod quantize_cmd;
mod ros_cmd;
mod settings;
mod sustained;
mod train_bench;
mod weights_cmd;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "memseg",
    version,
    about = "Memory-augmented semantic segmentation for off-road robots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate the synthetic off-road dataset (RUGD layout).
    Synth(commands::SynthArgs),
    /// Train a network from a TOML config.
    Train(commands::TrainArgs),
    /// List run folders with their state and best validation mIoU.
    Runs(commands::RunsArgs),
    /// Evaluate a checkpoint on a split: mIoU, mAcc, aAcc, per-class IoU.
    Eval(commands::EvalArgs),
    /// Write colour masks, overlays and id PNGs for an image, a folder or a list file.
    Predict(commands::PredictArgs),
    /// Parameter counts of every registered network beside the paper's Table I.
    Stats(commands::StatsArgs),
    /// Generate data, train with and without memory, evaluate both, write a report.
    Demo(demo::DemoArgs),
    /// mIoU of one or more checkpoints under gamma, brightness, contrast and colour-temperature shifts.
    Robustness(analysis::RobustnessArgs),
    /// Memory items: the K x K cosine-similarity heatmap, and which item each pixel of an image addresses.
    Memory(analysis::MemoryArgs),
    /// Inference latency (median, p90), frames per second and peak memory, with and without memory.
    Bench(bench::BenchArgs),
    /// Training throughput (images/s, step time, peak memory) with and without memory, beside
    /// PyTorch's same steps (--vs-pytorch).
    BenchTrain(train_bench::TrainBenchArgs),
    /// Datasets: check every pair, convert labels between colours and ids, loader throughput.
    Data(data_cmd::DataArgs),
    /// Pretrained weights: import torchvision / semseg / HRNet / official MemSeg / mmseg checkpoints, export to safetensors.
    Weights(weights_cmd::WeightsArgs),
    /// Post-training int8 quantisation: calibrate a checkpoint on images of a split (for `--engine int8`).
    Quantize(quantize_cmd::QuantizeArgs),
    /// Deployment formats: ONNX (for TensorRT, OpenVINO, ONNX Runtime, tract).
    Export(export_cmd::ExportArgs),
    /// ROS 2 segmentation node over Zenoh (rmw_zenoh conventions, no ROS install); --bench for its latency.
    Ros(ros_cmd::RosArgs),
}

fn main() -> ExitCode {
    // Behave like a Unix tool when the reader goes away (`memseg stats | head`): exit quietly
    // instead of panicking on a broken pipe.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Before any thread or tensor exists: freed tensors stay in the heap for the next step or
    // forward (memseg_nn::alloc), for every command, bench-train's steps included.
    memseg_nn::alloc::keep_freed_memory();
    // Colour only on a terminal, and never where NO_COLOR is set (https://no-color.org): a log
    // written to a file or a pipe stays plain text.
    use std::io::IsTerminal;
    let colour = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("MEMSEG_LOG").unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(colour)
        .with_target(false)
        .init();
    let cli = Cli::parse();
    // Settings from the environment are read here, before any work: a bad value is an error
    // now rather than deep inside a command.
    if let Err(e) = settings::init() {
        eprintln!("error: {e:#}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Synth(a) => commands::synth(a),
        Command::Train(a) => commands::train(a),
        Command::Runs(a) => commands::runs(a),
        Command::Eval(a) => commands::eval(a),
        Command::Predict(a) => commands::predict(a),
        Command::Stats(a) => commands::stats(a),
        Command::Demo(a) => demo::run(a),
        Command::Robustness(a) => analysis::robustness(a),
        Command::Memory(a) => analysis::memory(a),
        Command::Bench(a) => bench::bench(a),
        Command::BenchTrain(a) => train_bench::run(a),
        Command::Data(a) => data_cmd::run(a),
        Command::Weights(a) => weights_cmd::run(a),
        Command::Quantize(a) => quantize_cmd::run(a),
        Command::Export(a) => export_cmd::run(a),
        Command::Ros(a) => ros_cmd::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}

/// Default output folder of commands that write files.
pub fn default_out(name: &str) -> PathBuf {
    PathBuf::from("out").join(name)
}
