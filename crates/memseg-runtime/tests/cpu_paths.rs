//! The runtime's GEMM picks its kernels at run time from the CPU's features (AVX-512, AVX2+FMA,
//! or the SSE2 baseline every x86-64 has), so one binary runs on any x86-64. The native run takes
//! this machine's widest path; the older ones are forced by running this test binary again under
//! qemu-x86_64 with an older CPU model (Haswell: AVX2 without AVX-512; qemu64: SSE2 only). Each
//! run checks which features the process sees and that the runtime still matches Burn.

use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::formula::fill_by_formula;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::agreement;
use memseg_runtime::{FastModel, Feat};
use memseg_test_support::{assert_expected_cpu, rerun_on_older_cpus};

/// About 20x the worst measured on any path (5.3e-7, docs/runtime.md).
const TOL: f64 = 1e-5;
/// Convolutions of every kind: depthwise, 1x1 on the row-chunk path, dilated im2col tiles.
const MODELS: [&str; 2] = ["mobilenetv2-os16-upsampling-mem", "resnet18-os8-deeplabv3-mem"];

fn matches_burn(name: &str) -> f64 {
    let device = Device::flex();
    let (spec, _) = lookup(name).unwrap();
    let mut options = BuildOptions::new(5);
    options.memory_items = 6;
    let model = fill_by_formula(Segmentor::new(spec, &options, &device));
    let (h, w) = (33, 45);
    let x: Vec<f32> = (0..3 * h * w).map(|i| (i as f32 * 0.11 + 0.3).sin()).collect();
    let reference: Vec<f64> = model
        .forward(Tensor::<4>::from_data(
            TensorData::new(x.clone(), [1, 3, h, w]),
            &device,
        ))
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .unwrap()
        .iter()
        .map(|&v| v as f64)
        .collect();
    let ours = FastModel::compile(&model)
        .logits(&Feat::from_nchw(1, 3, h, w, &x))
        .to_nchw();
    agreement(&ours, &reference).relative
}

/// Run by [`forced_cpu_paths`] in the emulated process.
#[test]
#[ignore = "run by forced_cpu_paths under qemu-x86_64"]
fn runtime_matches_burn_on_this_cpu() {
    println!("features: {}", assert_expected_cpu());
    for name in MODELS {
        let rel = matches_burn(name);
        println!("{name}: relative difference {rel:.2e}");
        assert!(rel <= TOL, "{name}: {rel:.2e}");
    }
}

#[test]
fn forced_cpu_paths() {
    // The native run: this machine's widest path.
    for name in MODELS {
        assert!(matches_burn(name) <= TOL, "{name} on the native CPU");
    }
    rerun_on_older_cpus(&["--exact", "runtime_matches_burn_on_this_cpu", "--ignored"]);
}
