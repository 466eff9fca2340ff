//! `memseg train` data-parallel from the command line: two ranks as threads (`--device cpu,cpu`)
//! and two MPI processes (`mpirun -np 2`, loopback only), each writing one run folder from rank 0;
//! a stop and a resume under MPI; a clean error, not a hang, when the batch cannot be split.
//! Exactness against one process is `memseg-train`'s `tests/data_parallel.rs`.

use std::path::Path;
use std::process::Command;

fn synth(dir: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["synth", "--out", dir.join("data").to_str().unwrap()])
        .args(["--width", "48", "--height", "40", "--train-sequences", "1"])
        .args(["--val-sequences", "1", "--test-sequences", "1", "--frames", "4"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg = dir.join("cfg.toml");
    std::fs::write(
        &cfg,
        format!(
            "[data]\nroot = \"{}\"\n[model]\nname = \"mobilenetv2-os16-upsampling-mem\"\n[train]\nepochs = 2\nbatch_size = 2\ncrop = [32, 32]\nval_every = 1\n",
            dir.join("data").display()
        ),
    )
    .unwrap();
    cfg.to_string_lossy().into_owned()
}

fn check(cmd: &mut Command) -> String {
    let out = cmd.env("MEMSEG_LOG", "warn").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{cmd:?} failed: {err}");
    assert!(!err.contains("panicked"), "{err}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// One run folder, written by rank 0 alone: the log names both ranks, one metrics line per
/// iteration, one TensorBoard file per invocation, a final checkpoint.
fn assert_one_run(run: &Path, iterations: usize, event_files: usize) {
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(
        log.contains("over 2 data-parallel ranks (synchronised batch norm, global memory write)"),
        "{log}"
    );
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), iterations, "{metrics}");
    let events = std::fs::read_dir(run)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("events.out")
        })
        .count();
    assert_eq!(events, event_files, "one TensorBoard file per invocation, from rank 0");
    assert!(run.join("checkpoint/model.bpk").exists());
}

#[test]
fn two_thread_ranks_train_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = synth(dir.path());
    let run = dir.path().join("run");
    let out = check(Command::new(env!("CARGO_BIN_EXE_memseg")).args([
        "train",
        "--config",
        &cfg,
        "--run",
        run.to_str().unwrap(),
        "--device",
        "cpu,cpu",
    ]));
    assert!(
        out.contains("trained mobilenetv2-os16-upsampling-mem for 4 iterations"),
        "{out}"
    );
    assert_one_run(&run, 4, 1);
}

#[test]
fn more_ranks_than_images_per_batch_is_a_clean_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = synth(dir.path());
    let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args([
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ])
        .args(["--device", "cpu,cpu,cpu"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains("train.batch_size = 2 is smaller than the 3 data-parallel ranks"),
        "{err}"
    );
}

fn mpirun() -> Option<Command> {
    if Command::new("mpirun").arg("--version").output().is_err() {
        assert!(
            std::env::var("MEMSEG_REQUIRE_MPI").is_err(),
            "MEMSEG_REQUIRE_MPI is set but mpirun is not installed"
        );
        eprintln!("skipped: mpirun not found (Debian: apt install openmpi-bin)");
        return None;
    }
    let mut cmd = Command::new("mpirun");
    cmd.args(["-np", "2", "--oversubscribe", "--allow-run-as-root"])
        .args(["--mca", "btl", "self,vader", "--mca", "oob_tcp_if_include", "lo"])
        .args(["-x", "MEMSEG_LOG", "-x", "RAYON_NUM_THREADS"])
        .env("RAYON_NUM_THREADS", "1")
        .arg(env!("CARGO_BIN_EXE_memseg"));
    Some(cmd)
}

#[test]
fn two_mpi_processes_train_stop_and_resume_one_run() {
    let Some(mut first) = mpirun() else { return };
    let dir = tempfile::tempdir().unwrap();
    let cfg = synth(dir.path());
    let run = dir.path().join("run");
    let out = check(first.args([
        "train",
        "--config",
        &cfg,
        "--run",
        run.to_str().unwrap(),
        "--stop-after",
        "2",
    ]));
    assert!(
        out.contains("stopped mobilenetv2-os16-upsampling-mem at iteration 2"),
        "{out}"
    );
    // Every rank resumes from the checkpoint rank 0 wrote.
    let out = check(mpirun().unwrap().args(["train", "--resume", run.to_str().unwrap()]));
    assert!(
        out.contains("trained mobilenetv2-os16-upsampling-mem for 4 iterations"),
        "{out}"
    );
    assert_eq!(
        out.lines().filter(|l| l.starts_with("trained")).count(),
        1,
        "rank 0 alone reports: {out}"
    );
    assert_one_run(&run, 4, 2);
}
