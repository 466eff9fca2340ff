//! Helpers shared by memseg's tests: reading the golden fixtures the scripts of
//! `tools/reference/` write, and the values of tensors. Comparisons themselves are
//! `memseg_nn::compare` (relative norm of the difference and the largest absolute one).

use burn::tensor::Tensor;
use serde_json::Value;

/// A golden fixture's JSON text, parsed; `what` names it in the panic of a bad file.
pub fn parse_fixture(text: &str, what: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{what}: the fixture does not parse: {e}"))
}

/// A JSON array of numbers.
pub fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array of numbers, got {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or_else(|| panic!("expected a number, got {x}")))
        .collect()
}

/// The values of a tensor as f32, in row-major order.
pub fn f32_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("a float tensor")
}

/// The values of a tensor as f64, in row-major order.
pub fn f64_values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("a float tensor")
}

/// The older x86-64 CPU models the SIMD paths are forced on, each with the path it must take:
/// Haswell has AVX2 and FMA without AVX-512, qemu64 only the SSE2 baseline. (This project's
/// machines have AVX2 or AVX-512 natively; qemu's emulator offers no AVX-512 model, so that
/// path runs only where the CPU has it.)
pub const OLDER_CPUS: [(&str, &str); 2] = [("Haswell", "avx2"), ("qemu64", "baseline")];

/// The variable that tells a test in an emulated process which path the CPU model gives it.
pub const EXPECT_CPU: &str = "MEMSEG_EXPECT_CPU";

/// In a process started by [`rerun_on_older_cpus`]: asserts that the CPU has the features of the
/// model it was started under (a no-op in a plain run); returns what it found, for the log.
pub fn assert_expected_cpu() -> String {
    let (avx512, avx2, fma) = (
        std::arch::is_x86_feature_detected!("avx512f"),
        std::arch::is_x86_feature_detected!("avx2"),
        std::arch::is_x86_feature_detected!("fma"),
    );
    match std::env::var(EXPECT_CPU).as_deref() {
        Ok("avx2") => assert!(avx2 && fma && !avx512, "expected AVX2+FMA without AVX-512"),
        Ok("baseline") => assert!(!avx2 && !fma && !avx512, "expected the SSE2 baseline only"),
        _ => {}
    }
    format!("avx512f={avx512} avx2={avx2} fma={fma}")
}

/// Runs this test binary again under qemu-x86_64 for each of [`OLDER_CPUS`], with [`EXPECT_CPU`]
/// set and the libtest arguments `args` (test name filters, `--exact`, `--ignored`, `--skip`),
/// and asserts that every test those arguments select (as `--list` counts them natively) ran
/// there and passed. Skips when qemu-x86_64 is missing, unless `MEMSEG_REQUIRE_QEMU` is set (CI
/// sets it).
pub fn rerun_on_older_cpus(args: &[&str]) {
    use std::process::Command;
    let found = Command::new("qemu-x86_64")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        assert!(
            std::env::var_os("MEMSEG_REQUIRE_QEMU").is_none(),
            "qemu-x86_64 not found (apt install qemu-user)"
        );
        eprintln!("SKIPPED the AVX2 and SSE2 paths: qemu-x86_64 not found (apt install qemu-user)");
        return;
    }
    let exe = std::env::current_exe().expect("the test binary's path");
    let selected = count_selected(&exe, args);
    for (cpu, expect) in OLDER_CPUS {
        let mut cmd = Command::new("qemu-x86_64");
        cmd.args(["-cpu", cpu])
            .arg(&exe)
            .args(args)
            .arg("--nocapture")
            .env(EXPECT_CPU, expect);
        run_selected(cmd, &format!("qemu -cpu {cpu} ({expect})"), selected);
    }
}

/// Runs this test binary again natively with the environment `vars` and the libtest arguments
/// `args`, and asserts that every test those arguments select ran and passed: for tests that
/// must start in a fresh process (a kernel path chosen before any kernel runs).
pub fn rerun_with_env(args: &[&str], vars: &[(&str, &str)]) {
    let exe = std::env::current_exe().expect("the test binary's path");
    let selected = count_selected(&exe, args);
    let mut cmd = std::process::Command::new(&exe);
    cmd.args(args).arg("--nocapture").envs(vars.iter().copied());
    run_selected(cmd, &format!("{vars:?}"), selected);
}

/// How many tests the libtest arguments `args` select to run in the binary `exe` (`--list`
/// names the ignored ones too, which run only with `--ignored`).
fn count_selected(exe: &std::path::Path, args: &[&str]) -> usize {
    let listed = |extra: &[&str]| {
        let out = std::process::Command::new(exe)
            .args(args)
            .args(extra)
            .arg("--list")
            .output()
            .expect("listing this binary's tests");
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| l.ends_with(": test"))
            .count()
    };
    let selected = if args.contains(&"--ignored") {
        listed(&[])
    } else {
        listed(&[]) - listed(&["--ignored"])
    };
    assert!(selected > 0, "{args:?} selects no test");
    selected
}

/// Runs `cmd` (a test binary with its arguments) and asserts that it passed `selected` tests;
/// `what` names the run in the log and the panic.
fn run_selected(mut cmd: std::process::Command, what: &str, selected: usize) {
    let out = cmd.output().unwrap_or_else(|e| panic!("running {what}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("--- {what}:\n{text}");
    assert!(out.status.success(), "{what} failed:\n{text}");
    let passed = text
        .lines()
        .find_map(|l| l.strip_prefix("test result: ok. "))
        .and_then(|rest| rest.split(' ').next()?.parse::<usize>().ok())
        .unwrap_or(0);
    assert_eq!(
        passed, selected,
        "{what}: {passed} tests passed of the {selected} selected:\n{text}"
    );
}

/// Defines, in a test binary (or a unit-test module), the two tests that run its other tests
/// again on the AVX2 and the SSE2 path: `the_cpu_is_the_expected_one` (which the emulated runs
/// include, so they check the features they see) and `every_simd_path_passes_these_tests`
/// (which starts them, [`rerun_on_older_cpus`]).
#[macro_export]
macro_rules! every_simd_path {
    () => {
        /// In the processes `every_simd_path_passes_these_tests` starts: the CPU model gives
        /// the path it should.
        #[test]
        fn the_cpu_is_the_expected_one() {
            println!("features: {}", $crate::assert_expected_cpu());
        }

        /// The loops are compiled for AVX-512, AVX2+FMA and SSE2 and picked at run time: every
        /// other test here again on the AVX2 and the SSE2 path (under qemu-x86_64).
        #[test]
        fn every_simd_path_passes_these_tests() {
            $crate::rerun_on_older_cpus(&["--skip", "every_simd_path_passes_these_tests"]);
        }
    };
}
