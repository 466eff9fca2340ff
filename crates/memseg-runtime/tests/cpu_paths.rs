//! The runtime's GEMM picks its kernels at run time from the CPU's features (AVX-512, AVX2+FMA,
//! or the SSE2 baseline every x86-64 has), so one binary runs on any x86-64. This machine has
//! AVX-512, so the other two paths are forced by running this test binary again under
//! qemu-x86_64 with an older CPU model (Haswell: AVX2 without AVX-512; qemu64: SSE2 only). Each
//! run checks which features the process sees and that the runtime still matches Burn.

use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::formula::fill_by_formula;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::agreement;
use memseg_runtime::{FastModel, Feat};
use std::process::Command;

/// About 20x the worst measured on any path (5.3e-7, docs/runtime.md).
const TOL: f64 = 1e-5;
/// Convolutions of every kind: depthwise, 1x1 on the row-chunk path, dilated im2col tiles.
const MODELS: [&str; 2] = ["mobilenetv2-os16-upsampling-mem", "resnet18-os8-deeplabv3-mem"];

fn features() -> (bool, bool, bool) {
    (
        std::arch::is_x86_feature_detected!("avx512f"),
        std::arch::is_x86_feature_detected!("avx2"),
        std::arch::is_x86_feature_detected!("fma"),
    )
}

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
    let (avx512, avx2, fma) = features();
    println!("features: avx512f={avx512} avx2={avx2} fma={fma}");
    match std::env::var("MEMSEG_EXPECT_CPU").as_deref() {
        Ok("avx2") => assert!(avx2 && fma && !avx512, "expected AVX2+FMA without AVX-512"),
        Ok("baseline") => assert!(!avx2 && !fma && !avx512, "expected the SSE2 baseline only"),
        _ => {}
    }
    for name in MODELS {
        let rel = matches_burn(name);
        println!("{name}: relative difference {rel:.2e}");
        assert!(rel <= TOL, "{name}: {rel:.2e}");
    }
}

fn qemu() -> Option<&'static str> {
    let found = Command::new("qemu-x86_64")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    found.then_some("qemu-x86_64")
}

#[test]
fn forced_cpu_paths() {
    // The native run: this machine's widest path.
    let (avx512, ..) = features();
    for name in MODELS {
        assert!(matches_burn(name) <= TOL, "{name} on the native CPU");
    }
    let Some(qemu) = qemu() else {
        // CI installs qemu-user and sets MEMSEG_REQUIRE_QEMU, so there this cannot be skipped.
        assert!(
            std::env::var_os("MEMSEG_REQUIRE_QEMU").is_none(),
            "qemu-x86_64 not found (apt install qemu-user)"
        );
        eprintln!("SKIPPED the AVX2 and SSE2 paths: qemu-x86_64 not found (apt install qemu-user)");
        return;
    };
    eprintln!("native: avx512f={avx512}");
    let exe = std::env::current_exe().unwrap();
    for (cpu, expect) in [("Haswell", "avx2"), ("qemu64", "baseline")] {
        let out = Command::new(qemu)
            .args(["-cpu", cpu])
            .arg(&exe)
            .args([
                "--exact",
                "runtime_matches_burn_on_this_cpu",
                "--ignored",
                "--nocapture",
            ])
            .env("MEMSEG_EXPECT_CPU", expect)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("--- qemu -cpu {cpu}:\n{text}");
        assert!(out.status.success(), "qemu -cpu {cpu} ({expect}) failed:\n{text}");
        assert!(
            text.contains("1 passed"),
            "qemu -cpu {cpu}: the emulated test did not run:\n{text}"
        );
    }
}
