//! The binary on bad input: a one-line error naming the file and the problem, a non-zero exit,
//! never a panic. And the commands a README reader runs first.

use std::path::Path;
use std::process::Command;

fn memseg(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(args)
        .env("MEMSEG_LOG", "warn")
        .output()
        .expect("binary runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn assert_clean_failure(args: &[&str], must_contain: &[&str]) {
    let (ok, _, err) = memseg(args);
    assert!(!ok, "{args:?} should fail");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("error:"))
        .unwrap_or_else(|| panic!("no error line in {err}"));
    for m in must_contain {
        assert!(line.contains(m), "{args:?}: '{line}' lacks '{m}'");
    }
}

fn write_config(dir: &Path, body: &str) -> String {
    let p = dir.join("cfg.toml");
    std::fs::write(&p, body).unwrap();
    p.to_string_lossy().into_owned()
}

#[test]
fn stats_prints_the_paper_parameter_counts() {
    let (ok, out, err) = memseg(&["stats"]);
    assert!(ok, "{err}");
    for (name, m) in [
        ("resnet18-os16-upsampling", "12.9593"),
        ("resnet18-os16-deeplabv3", "16.5014"),
        ("mobilenetv2-os16-upsampling", "2.6411"),
    ] {
        let line = out
            .lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} missing:\n{out}"));
        assert!(line.contains(m), "{line}");
    }
}

#[test]
fn missing_config_file() {
    assert_clean_failure(
        &["train", "--config", "/nonexistent/x.toml", "--run", "/tmp/never"],
        &["/nonexistent/x.toml", "cannot read config"],
    );
}

#[test]
fn wrong_config_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(dir.path(), "[train]\nepochz = 3\n");
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["cfg.toml", "epochz", "did you mean `epochs`?"],
    );
    let cfg = write_config(dir.path(), "[model]\nname = \"resnet99-os16-upsampling\"\n");
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["unknown model", "resnet18-os16-upsampling"],
    );
    let cfg = write_config(dir.path(), "[train]\nepochs = 1\n");
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--set",
            "train.bacth_size=2",
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["bacth_size", "did you mean `batch_size`?"],
    );
}

/// A RUGD-layout tree of one frame, with a label the test then corrupts.
fn tiny_tree(dir: &Path) -> String {
    let (ok, _, err) = memseg(&[
        "synth",
        "--out",
        dir.join("data").to_str().unwrap(),
        "--width",
        "48",
        "--height",
        "40",
        "--train-sequences",
        "1",
        "--val-sequences",
        "0",
        "--test-sequences",
        "1",
        "--frames",
        "1",
    ]);
    assert!(ok, "{err}");
    write_config(
        dir,
        &format!(
            "[data]\nroot = \"{}\"\n[train]\nepochs = 1\nbatch_size = 1\ncrop = [32, 32]\n",
            dir.join("data").display()
        ),
    )
}

/// [`tiny_tree`] plus one trained run of `model` in `dir/run`.
fn tiny_run(dir: &Path, model: &str) -> std::path::PathBuf {
    let cfg = tiny_tree(dir);
    let run = dir.join("run");
    let set = format!("model.name={model}");
    let (ok, _, err) = memseg(&["train", "--config", &cfg, "--set", &set, "--run", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    run
}

fn label_path(dir: &Path) -> std::path::PathBuf {
    dir.join("data/RUGD_annotations/train-00-day/train-00-day_00000.png")
}

#[test]
fn corrupt_png_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_tree(dir.path());
    std::fs::write(label_path(dir.path()), b"\x89PNG garbage").unwrap();
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["train-00-day_00000.png", "not a readable"],
    );
}

#[test]
fn unknown_label_colour_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_tree(dir.path());
    let mut img = image::open(label_path(dir.path())).unwrap().to_rgb8();
    img.put_pixel(3, 4, image::Rgb([1, 2, 3]));
    img.save(label_path(dir.path())).unwrap();
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["train-00-day_00000.png", "(1, 2, 3)", "x=3, y=4"],
    );
}

#[test]
fn missing_image_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_tree(dir.path());
    std::fs::remove_file(
        dir.path()
            .join("data/RUGD_frames-with-annotations/train-00-day/train-00-day_00000.png"),
    )
    .unwrap();
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run").to_str().unwrap(),
        ],
        &["train-00-day_00000.png", "cannot read image"],
    );
}

#[test]
fn missing_checkpoint_is_named() {
    assert_clean_failure(
        &["eval", "--checkpoint", "/nonexistent/run"],
        &["/nonexistent/run", "no checkpoint"],
    );
}

#[test]
fn train_eval_predict_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_tree(dir.path());
    let run = dir.path().join("run");
    let (ok, out, err) = memseg(&["train", "--config", &cfg, "--run", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("checkpoint"), "{out}");
    let (ok, out, err) = memseg(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("mIoU") && run.join("checkpoint/eval-test/scores.json").exists(),
        "{out}"
    );
    let pred = dir.path().join("pred");
    let input = dir.path().join("data/RUGD_frames-with-annotations/test-00-dusk");
    let (ok, out, err) = memseg(&[
        "predict",
        "--checkpoint",
        run.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("frames/s"), "{out}");
    let mask = image::open(pred.join("test-00-dusk_00000_mask.png")).unwrap();
    assert_eq!((mask.width(), mask.height()), (48, 40));
    let ids = image::open(pred.join("test-00-dusk_00000_ids.png")).unwrap().to_luma8();
    assert!(ids.pixels().all(|p| p.0[0] < 24));
    assert!(pred.join("test-00-dusk_00000_overlay.png").exists());
}

#[test]
fn robustness_memory_and_bench_on_a_tiny_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), "mobilenetv2-os16-upsampling-mem");
    let out = dir.path().join("rob");
    let (ok, stdout, err) = memseg(&[
        "robustness",
        "--checkpoint",
        run.to_str().unwrap(),
        "--split",
        "test",
        "--shift",
        "gamma",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("gamma"), "{stdout}");
    assert!(out.join("gamma.png").exists() && out.join("robustness.json").exists());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("robustness.json")).unwrap()).unwrap();
    assert_eq!(json["gamma"][run.to_str().unwrap()].as_array().unwrap().len(), 5);

    let mem = dir.path().join("mem");
    let image = dir
        .path()
        .join("data/RUGD_frames-with-annotations/test-00-dusk/test-00-dusk_00000.png");
    let (ok, stdout, err) = memseg(&[
        "memory",
        "--checkpoint",
        run.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--out",
        mem.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("mean pairwise cosine similarity"), "{stdout}");
    let heat = image::open(mem.join("item_similarity.png")).unwrap();
    assert_eq!((heat.width(), heat.height()), (24 * 16, 24 * 16));
    assert!(mem.join("test-00-dusk_00000_addressing.png").exists());

    let (ok, stdout, err) = memseg(&[
        "bench",
        "--model",
        "mobilenetv2-os16-upsampling",
        "--input",
        "64x64",
        "--iters",
        "2",
        "--warmup",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 2);
    assert!(rows[1]["model"].as_str().unwrap().ends_with("-mem"));
    assert!(rows[0]["median_ms"].as_f64().unwrap() > 0.0);
}

#[test]
fn memory_command_rejects_a_model_without_memory() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), "mobilenetv2-os16-upsampling");
    assert_clean_failure(
        &["memory", "--checkpoint", run.to_str().unwrap()],
        &["has no memory module"],
    );
}

#[test]
fn batched_prediction_equals_one_image_at_a_time() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), "mobilenetv2-os16-upsampling-mem");
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let src = image::open(
        dir.path()
            .join("data/RUGD_frames-with-annotations/test-00-dusk/test-00-dusk_00000.png"),
    )
    .unwrap()
    .to_rgb8();
    for (i, f) in ["a", "b", "c"].iter().enumerate() {
        let mut img = src.clone();
        img.put_pixel(i as u32, 0, image::Rgb([255, 0, 0]));
        img.save(frames.join(format!("{f}.png"))).unwrap();
    }
    // A frame of another size between them.
    image::imageops::crop_imm(&src, 0, 0, 40, 32)
        .to_image()
        .save(frames.join("b2.png"))
        .unwrap();
    let mut outputs = Vec::new();
    for batch in ["1", "3"] {
        let out = dir.path().join(format!("pred{batch}"));
        let (ok, stdout, err) = memseg(&[
            "predict",
            "--checkpoint",
            run.to_str().unwrap(),
            "--input",
            frames.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--batch",
            batch,
            "--flip",
        ]);
        assert!(ok, "{err}");
        assert!(stdout.contains("4 images"), "{stdout}");
        let ids: Vec<Vec<u8>> = ["a", "b", "b2", "c"]
            .iter()
            .map(|f| {
                image::open(out.join(format!("{f}_ids.png")))
                    .unwrap()
                    .to_luma8()
                    .into_raw()
            })
            .collect();
        outputs.push(ids);
    }
    assert_eq!(outputs[0], outputs[1]);
}

#[test]
fn quick_demo_writes_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let (ok, stdout, err) = memseg(&["demo", "--quick", "--seeds", "1", "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "| baseline | 0 |",
        "| memory | 0 |",
        "majority class",
        "Memory minus baseline",
        "prediction-0.png",
    ] {
        assert!(report.contains(needle), "report lacks {needle}");
    }
    assert!(out.join("prediction-0.png").exists() && out.join("loss.png").exists());
    assert!(stdout.contains("report written"));
}

/// Ctrl-C during `memseg train` writes a checkpoint and exits cleanly; `--resume` finishes the
/// run with the same per-iteration losses as an uninterrupted one; `memseg runs` lists both.
#[cfg(unix)]
#[test]
fn ctrl_c_checkpoints_and_resume_matches_the_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = memseg(&[
        "synth",
        "--out",
        dir.path().join("data").to_str().unwrap(),
        "--width",
        "48",
        "--height",
        "40",
        "--train-sequences",
        "1",
        "--val-sequences",
        "1",
        "--test-sequences",
        "1",
        "--frames",
        "4",
    ]);
    assert!(ok, "{err}");
    let cfg = write_config(
        dir.path(),
        &format!(
            "[data]\nroot = \"{}\"\n[model]\nname = \"mobilenetv2-os16-upsampling-mem\"\n[train]\nepochs = 30\nbatch_size = 2\ncrop = [32, 32]\nval_every = 10\n",
            dir.path().join("data").display()
        ),
    );
    let (straight, split) = (dir.path().join("runs/straight"), dir.path().join("runs/split"));
    let (ok, _, err) = memseg(&["train", "--config", &cfg, "--run", straight.to_str().unwrap()]);
    assert!(ok, "{err}");

    let child = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["train", "--config", &cfg, "--run", split.to_str().unwrap()])
        .env("MEMSEG_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = split.join("metrics.jsonl");
    let lines = || {
        std::fs::read_to_string(&metrics)
            .map(|t| t.lines().count())
            .unwrap_or(0)
    };
    let t0 = std::time::Instant::now();
    while lines() < 3 {
        assert!(t0.elapsed().as_secs() < 120, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("memseg train --resume"), "{stdout}");
    let stopped_at = lines();
    assert!(stopped_at < 60, "the interrupt arrived after the run finished");

    let (ok, listing, err) = memseg(&["runs", dir.path().join("runs").to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        listing.lines().any(|l| l.contains("split") && l.contains("stopped")),
        "{listing}"
    );
    assert!(
        listing
            .lines()
            .any(|l| l.contains("straight") && l.contains("finished")),
        "{listing}"
    );

    let (ok, out, err) = memseg(&["train", "--resume", split.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("trained"), "{out}");
    let losses = |run: &Path| std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let strip = |t: String| -> Vec<(u64, f64)> {
        t.lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (v["iteration"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
            })
            .collect()
    };
    assert_eq!(strip(losses(&straight)), strip(losses(&split)));
    for f in [
        "checkpoint/model.bpk",
        "best/model.bpk",
        "loss.png",
        "lr.png",
        "miou.png",
        "validation.jsonl",
    ] {
        assert!(split.join(f).exists(), "{f} missing");
    }
}

#[test]
fn unwritable_run_folder_fails_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_tree(dir.path());
    // A run folder below a regular file cannot be created, whoever runs the test.
    std::fs::write(dir.path().join("file"), b"x").unwrap();
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("file/run").to_str().unwrap(),
        ],
        &["file/run", "cannot create run folder"],
    );
    assert_clean_failure(
        &["train", "--resume", dir.path().to_str().unwrap()],
        &["not a run folder"],
    );
}
