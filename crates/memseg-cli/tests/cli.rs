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
    let rows = rows.as_array().unwrap();
    // Without and with memory, each on Burn and on the fast runtime.
    let seen: Vec<(bool, &str)> = rows
        .iter()
        .map(|r| {
            (
                r["model"].as_str().unwrap().ends_with("-mem"),
                r["engine"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        seen,
        vec![(false, "burn"), (false, "fast"), (true, "burn"), (true, "fast")]
    );
    assert!(rows.iter().all(|r| r["median_ms"].as_f64().unwrap() > 0.0));
    // The memory read timed by itself: on the fast runtime's variant with memory only, and a
    // part of its forward.
    for r in rows {
        let with_memory = r["model"].as_str().unwrap().ends_with("-mem") && r["engine"] == "fast";
        let read = r.get("memory_read_ms").and_then(|v| v.as_f64());
        assert_eq!(read.is_some(), with_memory, "{r}");
        if let Some(read) = read {
            assert!(read > 0.0 && read < r["median_ms"].as_f64().unwrap(), "{r}");
        }
    }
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
        "paired bootstrap 95% interval",
        "prediction-0.png",
    ] {
        assert!(report.contains(needle), "report lacks {needle}");
    }
    assert!(out.join("prediction-0.png").exists() && out.join("loss.png").exists());
    assert!(stdout.contains("report written"));
}

/// The RUGD distribution layout, one 8 x 6 frame in each of the 18 sequences, labels painted
/// with two RUGD colours (grass, sky) and void.
fn rugd_tree(root: &Path) {
    const SEQS: [&str; 18] = [
        "park-2", "trail", "trail-3", "trail-4", "trail-6", "trail-9", "trail-10", "trail-11", "trail-12", "trail-14",
        "trail-15", "village", "park-8", "trail-5", "creek", "park-1", "trail-7", "trail-13",
    ];
    for seq in SEQS {
        let name = format!("{seq}_00000.png");
        let fd = root.join("RUGD_frames-with-annotations").join(seq);
        let ld = root.join("RUGD_annotations").join(seq);
        std::fs::create_dir_all(&fd).unwrap();
        std::fs::create_dir_all(&ld).unwrap();
        image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 20, y as u8 * 30, 90]))
            .save(fd.join(&name))
            .unwrap();
        image::RgbImage::from_fn(8, 6, |x, _| {
            image::Rgb(match x {
                0..=3 => [0, 102, 0],
                4..=6 => [0, 0, 255],
                _ => [0, 0, 0],
            })
        })
        .save(ld.join(&name))
        .unwrap();
    }
}

#[test]
fn data_check_names_every_planted_fault_and_suggests_weights() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("RUGD");
    rugd_tree(&root);
    let root_s = root.to_str().unwrap();
    let (ok, out, err) = memseg(&["data", "check", "--dataset", "rugd", "--root", root_s]);
    assert!(ok, "{err}\n{out}");
    assert!(
        out.contains("no faults") && out.contains("train: 12 pairs, 12 without fault"),
        "{out}"
    );
    // grass 4/7 and sky 3/7 of the labelled pixels; the rest have none.
    let line = out.lines().find(|l| l.starts_with("class_weights = [")).unwrap();
    let grass = 1.0 / (1.02f64 + 4.0 / 7.0).ln();
    assert!(line.contains(&format!(", {grass:.4}, ")), "{line}");
    assert!(
        out.lines()
            .any(|l| l.starts_with("2   grass") && l.contains("57.1429%")),
        "{out}"
    );
    // The suggested line is one train.class_weights accepts.
    let cfg = write_config(
        dir.path(),
        &format!("[data]\ndataset = \"rugd\"\nroot = \"{root_s}\"\n[train]\n{line}\n"),
    );
    let (ok, _, err) = memseg(&["data", "check", "--config", &cfg]);
    assert!(ok, "{err}");
    // A config whose class count does not match the dataset is a fault too.
    let cfg19 = write_config(
        dir.path(),
        &format!("[data]\ndataset = \"rugd\"\nroot = \"{root_s}\"\n[model]\nclasses = 19\n"),
    );
    let (ok, out, _) = memseg(&["data", "check", "--config", &cfg19]);
    assert!(
        !ok && out.contains("model.classes = 19 but the dataset's class table has 24 classes"),
        "{out}"
    );

    // Plant faults: a wrong colour (twice, in two files), a missing label, a size mismatch, a
    // corrupt image, a label without its frame.
    let lab = |seq: &str| root.join("RUGD_annotations").join(seq).join(format!("{seq}_00000.png"));
    let frame = |seq: &str| {
        root.join("RUGD_frames-with-annotations")
            .join(seq)
            .join(format!("{seq}_00000.png"))
    };
    for seq in ["trail-3", "trail-9"] {
        let mut img = image::open(lab(seq)).unwrap().to_rgb8();
        img.put_pixel(2, 1, image::Rgb([1, 2, 3]));
        img.save(lab(seq)).unwrap();
    }
    std::fs::remove_file(lab("creek")).unwrap();
    image::RgbImage::new(5, 6).save(frame("park-8")).unwrap();
    std::fs::write(frame("village"), b"\x89PNG not really").unwrap();
    image::RgbImage::new(8, 6)
        .save(root.join("RUGD_annotations/trail-7/trail-7_00005.png"))
        .unwrap();
    let (ok, out, err) = memseg(&["data", "check", "--dataset", "rugd", "--root", root_s]);
    assert!(!ok, "planted faults must fail the check:\n{out}");
    assert!(!err.contains("panicked"), "{err}");
    let faults: Vec<&str> = out.lines().filter(|l| l.trim_start().starts_with("fault:")).collect();
    assert_eq!(faults.len(), 5, "{out}");
    for needle in [
        "trail-3_00000.png: colour (1, 2, 3) is not in the palette: 2 pixels in 2 files of train",
        "creek_00000.png: frame has no label",
        "park-8_00000.png: label is 8x6 but its image",
        "village_00000.png: not a readable image",
        "trail-7_00005.png: label has no frame",
    ] {
        assert!(
            faults.iter().any(|f| f.contains(needle)),
            "no fault '{needle}' in\n{out}"
        );
    }
    assert!(err.contains("5 faults"), "{err}");
    // Frequencies are still printed for what could be read.
    assert!(out.contains("class pixel frequencies"), "{out}");
}

#[test]
fn data_convert_round_trips_colours_and_ids() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("RUGD");
    rugd_tree(&root);
    let (ids, back) = (dir.path().join("ids"), dir.path().join("back"));
    let labels = root.join("RUGD_annotations");
    let (ok, out, err) = memseg(&[
        "data",
        "convert",
        "--to",
        "ids",
        "--input",
        labels.to_str().unwrap(),
        "--out",
        ids.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("converted 18 of 18"), "{out}");
    let id_img = image::open(ids.join("creek/creek_00000.png")).unwrap();
    assert_eq!(id_img.color(), image::ColorType::L8);
    assert_eq!(&id_img.to_luma8().into_raw()[..8], &[2, 2, 2, 2, 6, 6, 6, 255]);
    let (ok, _, err) = memseg(&[
        "data",
        "convert",
        "--to",
        "colors",
        "--input",
        ids.to_str().unwrap(),
        "--out",
        back.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    for seq in ["creek", "trail-13", "village"] {
        let rel = format!("{seq}/{seq}_00000.png");
        let a = image::open(labels.join(&rel)).unwrap().to_rgb8();
        let b = image::open(back.join(&rel)).unwrap().to_rgb8();
        assert_eq!(a, b, "{rel}");
    }
    // A colour outside the palette is named with its file; the other files still convert.
    let bad = labels.join("park-1/park-1_00000.png");
    image::RgbImage::from_pixel(8, 6, image::Rgb([9, 9, 9]))
        .save(&bad)
        .unwrap();
    let out_dir = dir.path().join("ids2");
    let args = [
        "data",
        "convert",
        "--to",
        "ids",
        "--input",
        labels.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ];
    let (ok, out, _) = memseg(&args);
    assert!(
        !ok && out.contains("park-1_00000.png: colour (9, 9, 9)") && out.contains("converted 17 of 18"),
        "{out}"
    );
    assert_clean_failure(&args, &["1 files failed", "park-1_00000.png"]);
}

/// A RELLIS-3D tree (`Rellis-3D/<seq>/pylon_camera_node{,_label_id}/`, `Rellis_3D_list/*.lst`)
/// of one 48 x 40 frame per split; labels hold void, dirt, grass, tree and sky raw ids.
fn rellis_tree(root: &Path) {
    let lists = root.join("Rellis_3D_list");
    std::fs::create_dir_all(&lists).unwrap();
    for (split, seq, n) in [("train", "00000", 400), ("val", "00001", 1100), ("test", "00002", 3000)] {
        let stem = format!("frame{n:06}-1581624652_750");
        let img = format!("{seq}/pylon_camera_node/{stem}.jpg");
        let lab = format!("{seq}/pylon_camera_node_label_id/{stem}.png");
        let base = root.join("Rellis-3D");
        std::fs::create_dir_all(base.join(&img).parent().unwrap()).unwrap();
        std::fs::create_dir_all(base.join(&lab).parent().unwrap()).unwrap();
        let raw = |y: u32| [7u8, 4, 3, 1, 0][(y / 8) as usize];
        image::RgbImage::from_fn(48, 40, |x, y| image::Rgb([raw(y) * 30, 100 + x as u8, 50]))
            .save(base.join(&img))
            .unwrap();
        image::GrayImage::from_fn(48, 40, |_, y| image::Luma([raw(y)]))
            .save(base.join(&lab))
            .unwrap();
        std::fs::write(lists.join(format!("{split}.lst")), format!("{img} {lab}\n")).unwrap();
    }
}

#[test]
fn rellis_trains_and_evaluates_with_only_root_set() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("rellis");
    rellis_tree(&root);
    let body = format!(
        "[data]\ndataset = \"rellis\"\nroot = \"{}\"\n[model]\nclasses = 19\n[train]\nepochs = 1\nbatch_size = 1\ncrop = [32, 32]\n",
        root.display()
    );
    let cfg = write_config(dir.path(), &body);
    let run = dir.path().join("run");
    let (ok, out, err) = memseg(&["train", "--config", &cfg, "--run", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("checkpoint"), "{out}");
    let (ok, out, err) = memseg(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("mIoU") && out.contains("rubble"), "{out}");
    let (ok, out, err) = memseg(&["data", "check", "--dataset", "rellis", "--root", root.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.lines().any(|l| l.starts_with("0   dirt") && l.contains("25.0000%")),
        "{out}"
    );
    // Raw ids convert to train ids and to colours through the mapping.
    let ids = dir.path().join("ids");
    let raw_dir = root.join("Rellis-3D/00000/pylon_camera_node_label_id");
    for (to, out) in [("ids", &ids), ("colors", &dir.path().join("colours"))] {
        let (ok, _, err) = memseg(&[
            "data",
            "convert",
            "--rellis-raw",
            "--palette",
            "rellis",
            "--to",
            to,
            "--input",
            raw_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
    }
    let g = image::open(ids.join("frame000400-1581624652_750.png"))
        .unwrap()
        .to_luma8();
    let col: Vec<u8> = (0..5).map(|r| g.get_pixel(0, r * 8).0[0]).collect();
    assert_eq!(col, vec![5, 2, 1, 0, 255]);
    let c = image::open(dir.path().join("colours/frame000400-1581624652_750.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!((c.get_pixel(0, 0).0, c.get_pixel(0, 39).0), ([0, 0, 255], [0, 0, 0]));
    // A raw id outside the table is named with its file; the option maps it to ignore.
    let lab = root.join("Rellis-3D/00000/pylon_camera_node_label_id/frame000400-1581624652_750.png");
    let mut g = image::open(&lab).unwrap().to_luma8();
    g.put_pixel(5, 6, image::Luma([2]));
    g.save(&lab).unwrap();
    let run2 = dir.path().join("run2");
    assert_clean_failure(
        &["train", "--config", &cfg, "--run", run2.to_str().unwrap()],
        &["frame000400-1581624652_750.png", "id 2", "x=5, y=6"],
    );
    let (ok, _, err) = memseg(&[
        "data",
        "check",
        "--config",
        &cfg,
        "--set",
        "data.unknown_ids_to_ignore=true",
    ]);
    assert!(ok, "{err}");
    // Wrong values are rejected by name.
    let bad = write_config(dir.path(), &format!("{body}\n"));
    for (set, needle) in [
        ("data.rellis_mapping=official", "expected 'memseg' or 'benchmark'"),
        ("model.classes=24", "set model.classes = 19"),
        (
            "data.dataset=rellys",
            "expected 'synthetic', 'rugd', 'rugd-list', 'rellis' or 'folder'",
        ),
    ] {
        assert_clean_failure(
            &["train", "--config", &bad, "--set", set, "--run", run2.to_str().unwrap()],
            &[needle],
        );
    }
    assert_clean_failure(
        &[
            "train",
            "--config",
            &bad,
            "--set",
            "data.rellis_mapping=benchmark",
            "--set",
            "data.rellis_eval_void_as_dirt=true",
            "--run",
            run2.to_str().unwrap(),
        ],
        &["rellis_eval_void_as_dirt", "'memseg' only"],
    );
}

#[test]
fn folder_dataset_trains_with_root_and_class_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mine");
    std::fs::create_dir_all(root.join("images")).unwrap();
    std::fs::create_dir_all(root.join("masks")).unwrap();
    std::fs::write(
        root.join("classes.toml"),
        "mask = \"colors\"\nignore_colors = [[0, 0, 0]]\n[[classes]]\nname = \"path\"\ncolor = [200, 200, 0]\n[[classes]]\nname = \"wall\"\ncolor = [0, 0, 200]\n",
    )
    .unwrap();
    for s in ["a", "b", "c"] {
        image::RgbImage::from_fn(40, 32, |x, _| {
            image::Rgb(if x < 20 { [180, 170, 20] } else { [20, 30, 160] })
        })
        .save(root.join(format!("images/{s}.jpg")))
        .unwrap();
        image::RgbImage::from_fn(40, 32, |x, y| {
            image::Rgb(match (x < 20, y == 0) {
                (_, true) => [0, 0, 0],
                (true, _) => [200, 200, 0],
                _ => [0, 0, 200],
            })
        })
        .save(root.join(format!("masks/{s}.png")))
        .unwrap();
    }
    std::fs::write(root.join("train.txt"), "a\nb\n").unwrap();
    std::fs::write(root.join("test.txt"), "c\n").unwrap();
    let cfg = write_config(
        dir.path(),
        &format!(
            "[data]\ndataset = \"folder\"\nroot = \"{}\"\n[model]\nclasses = 2\n[train]\nepochs = 1\nbatch_size = 1\ncrop = [32, 32]\n",
            root.display()
        ),
    );
    let run = dir.path().join("run");
    let (ok, out, err) = memseg(&["train", "--config", &cfg, "--run", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("checkpoint"), "{out}");
    let (ok, out, err) = memseg(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("wall"), "{out}");
    // A JPEG mask is refused with the reason.
    std::fs::remove_file(root.join("masks/c.png")).unwrap();
    image::RgbImage::new(40, 32).save(root.join("masks/c.jpg")).unwrap();
    assert_clean_failure(
        &[
            "train",
            "--config",
            &cfg,
            "--run",
            dir.path().join("run2").to_str().unwrap(),
        ],
        &["masks/c.jpg", "JPEG masks are lossy"],
    );
}

#[test]
fn data_bench_reports_images_per_second_for_both_sizes_and_thread_counts() {
    let (ok, out, err) = memseg(&[
        "data",
        "bench",
        "--frames",
        "2",
        "--batch",
        "1",
        "--threads",
        "2",
        "--crop",
        "64",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4, "{out}");
    for (r, (layout, w, threads)) in rows.iter().zip([
        ("RUGD", 688, 1),
        ("RUGD", 688, 2),
        ("RELLIS-3D", 1920, 1),
        ("RELLIS-3D", 1920, 2),
    ]) {
        assert_eq!(
            (r["layout"].as_str().unwrap(), r["width"].as_u64().unwrap()),
            (layout, w)
        );
        assert_eq!(
            (r["threads"].as_u64().unwrap(), r["images"].as_u64().unwrap()),
            (threads, 2)
        );
        assert!(r["images_per_s"].as_f64().unwrap() > 0.0);
    }
    assert_clean_failure(
        &["data", "bench", "--frames", "1", "--batch", "4"],
        &["--frames must be at least --batch"],
    );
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

/// The fast runtime (the default engine) and Burn's forward give the same masks on the synthetic
/// test frames of a trained run (at least 99.9% of pixels), and the same evaluation.
/// `memseg export onnx --mask --raw-rgb` of a trained run, run by tract on the test frames' raw
/// pixels, gives the masks `memseg predict` wrote.
fn onnx_mask_matches_predict(dir: &Path, run: &Path, test_dir: &Path, predicted: &[u8]) {
    use tract_onnx::prelude::*;
    let file = dir.join("model.onnx");
    let (ok, out, err) = memseg(&[
        "export",
        "onnx",
        "--checkpoint",
        run.to_str().unwrap(),
        "--out",
        file.to_str().unwrap(),
        "--mask",
        "--raw-rgb",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("mask uint8 [batch, height, width]"), "{out}");
    let plan = tract_onnx::onnx()
        .model_for_path(&file)
        .unwrap()
        .with_input_fact(0, f32::fact([1, 3, 40, 48]).into())
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let mut images: Vec<_> = std::fs::read_dir(test_dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    images.sort();
    let mut ids = Vec::new();
    for path in images {
        let rgb = image::open(&path).unwrap().to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let mut planar = vec![0f32; 3 * h * w];
        for (i, px) in rgb.pixels().enumerate() {
            for c in 0..3 {
                planar[c * h * w + i] = px[c] as f32;
            }
        }
        let t = Tensor::from_shape(&[1, 3, h, w], &planar).unwrap();
        let out = plan.run(tvec!(t.into())).unwrap();
        ids.extend(out[0].to_plain_array_view::<u8>().unwrap().iter().copied());
    }
    assert_eq!(ids.len(), predicted.len());
    let same = ids.iter().zip(predicted).filter(|(a, b)| a == b).count();
    assert!(
        same as f64 >= 0.999 * ids.len() as f64,
        "ONNX mask: {same} of {} pixels agree with predict",
        ids.len()
    );
    // --write-sample: tract on the sample input reproduces the sample output.
    let sample = dir.join("fresh.onnx");
    let (ok, _, err) = memseg(&[
        "export",
        "onnx",
        "--model",
        "mobilenetv2-os16-upsampling-mem",
        "--out",
        sample.to_str().unwrap(),
        "--size",
        "32x40",
        "--batch",
        "1",
        "--write-sample",
    ]);
    assert!(ok, "{err}");
    let read_npy = |suffix: &str| -> (Vec<usize>, Vec<f32>) {
        let bytes = std::fs::read(format!("{}{suffix}", sample.display())).unwrap();
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + len) % 64, 0, "npy header alignment");
        let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
        assert!(header.contains("'descr': '<f4'"), "{header}");
        let shape_text = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap();
        let shape: Vec<usize> = shape_text.split(',').filter_map(|d| d.trim().parse().ok()).collect();
        let values = bytes[10 + len..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (shape, values)
    };
    let (in_shape, x) = read_npy(".sample-input.npy");
    let (out_shape, want) = read_npy(".sample-output.npy");
    assert_eq!(in_shape, [1, 3, 32, 40]);
    assert_eq!(out_shape, [1, 24, 32, 40]);
    let plan = tract_onnx::onnx()
        .model_for_path(&sample)
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let out = plan
        .run(tvec!(Tensor::from_shape(&[1, 3, 32, 40], &x).unwrap().into()))
        .unwrap();
    let got: Vec<f32> = out[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect();
    let (diff, norm) = got.iter().zip(&want).fold((0.0f64, 0.0f64), |(d, n), (g, w)| {
        (d + ((g - w) as f64).powi(2), n + (*w as f64).powi(2))
    });
    assert!(
        (diff / norm).sqrt() < 1e-4,
        "sample output: relative {:.2e}",
        (diff / norm).sqrt()
    );
    assert_clean_failure(
        &[
            "export",
            "onnx",
            "--model",
            "resnet18-os8-pspnet",
            "--out",
            file.to_str().unwrap(),
        ],
        &["PSPNet", "fixed input size"],
    );
    assert_clean_failure(
        &[
            "export",
            "onnx",
            "--model",
            "resnet18-os8-upsampling",
            "--out",
            file.to_str().unwrap(),
            "--size",
            "12x40",
        ],
        &["--size 12x40", "at least 16"],
    );
    // Every HxW flag shares one parser and names itself in the error.
    assert_clean_failure(
        &["bench", "--model", "resnet18-os8-upsampling", "--input", "64by64"],
        &["--input 64by64", "expected HxW"],
    );
    assert_clean_failure(&["stats", "--input", "688x8"], &["--input 688x8", "at least 16"]);
}

#[test]
fn fast_engine_agrees_with_burn_on_a_trained_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), "mobilenetv2-os16-upsampling-mem");
    let frames = dir.path().join("data/RUGD_frames-with-annotations");
    let test_dir = std::fs::read_dir(&frames)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with("test"))
        .unwrap()
        .path();
    let mut masks = Vec::new();
    for engine in ["fast", "burn"] {
        let out = dir.path().join(format!("pred-{engine}"));
        let (ok, _, err) = memseg(&[
            "predict",
            "--checkpoint",
            run.to_str().unwrap(),
            "--input",
            test_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--engine",
            engine,
        ]);
        assert!(ok, "{err}");
        let mut ids = Vec::new();
        let mut files: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().ends_with("_ids.png"))
            .collect();
        files.sort();
        assert!(!files.is_empty());
        for f in files {
            ids.extend(image::open(f).unwrap().to_luma8().into_raw());
        }
        masks.push(ids);
    }
    let same = masks[0].iter().zip(&masks[1]).filter(|(a, b)| a == b).count();
    assert!(
        same as f64 >= 0.999 * masks[0].len() as f64,
        "{same} of {} pixels agree",
        masks[0].len()
    );
    onnx_mask_matches_predict(dir.path(), &run, &test_dir, &masks[0]);
    let mut scores = Vec::new();
    for engine in ["fast", "burn"] {
        let (ok, out, err) = memseg(&["eval", "--checkpoint", run.to_str().unwrap(), "--engine", engine]);
        assert!(ok, "{err}");
        scores.push(out.lines().find(|l| l.contains("mIoU")).unwrap().to_string());
    }
    assert_eq!(scores[0], scores[1]);
    assert_clean_failure(
        &["eval", "--checkpoint", run.to_str().unwrap(), "--engine", "tpu"],
        &["--engine tpu", "expected auto, fast, int8 or burn"],
    );
    // Without the `cuda` feature a GPU device is refused with the rebuild command.
    #[cfg(not(feature = "cuda"))]
    assert_clean_failure(
        &["eval", "--checkpoint", run.to_str().unwrap(), "--device", "cuda:0"],
        &["--device cuda:0", "--features cuda"],
    );
    // With it, on a machine without the NVIDIA driver (CI), one line names what is missing
    // instead of the CUDA backend's panic.
    #[cfg(feature = "cuda")]
    if !std::path::Path::new("/proc/driver/nvidia").exists() {
        assert_clean_failure(
            &["eval", "--checkpoint", run.to_str().unwrap(), "--device", "cuda:0"],
            &["--device cuda:0", "NVIDIA driver library was not found"],
        );
    }
    assert_clean_failure(
        &["eval", "--checkpoint", run.to_str().unwrap(), "--device", "tpu"],
        &["--device tpu", "expected cpu or cuda[:N]"],
    );
    int8_engine_on_a_trained_run(dir.path(), &run, &test_dir);
}

/// `memseg quantize` on a trained run, then the int8 engine in eval and predict, and the QDQ
/// export; the missing and the corrupt calibration are named.
fn int8_engine_on_a_trained_run(dir: &Path, run: &Path, test_dir: &Path) {
    let run_s = run.to_str().unwrap();
    assert_clean_failure(
        &["eval", "--checkpoint", run_s, "--engine", "int8"],
        &["int8-calibration.json", "memseg quantize"],
    );
    let (ok, out, err) = memseg(&[
        "quantize",
        "--checkpoint",
        run_s,
        "--calibrate",
        "train",
        "--images",
        "4",
        "--check",
        "test",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("convolutions int8") && out.contains("image of the train split"),
        "{out}"
    );
    let line = out.lines().find(|l| l.contains("mIoU f32")).expect("the check line");
    let number = |key: &str| -> f64 {
        let rest = &line[line.find(key).unwrap() + key.len()..];
        rest.trim_start()
            .split([' ', ',', '%'])
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (f32_miou, int8_miou) = (number("mIoU f32"), number("int8"));
    let equal = number("masks equal on");
    assert!((f32_miou - int8_miou).abs() <= 2.0, "{line}");
    assert!(equal >= 95.0, "{line}");
    let (ok, out, err) = memseg(&["eval", "--checkpoint", run_s, "--engine", "int8"]);
    assert!(ok, "{err}");
    assert!(out.contains("mIoU"), "{out}");
    let pred = dir.join("pred-int8");
    let (ok, _, err) = memseg(&[
        "predict",
        "--checkpoint",
        run_s,
        "--input",
        test_dir.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
        "--engine",
        "int8",
    ]);
    assert!(ok, "{err}");
    let onnx = dir.join("int8.onnx");
    let (ok, out, err) = memseg(&[
        "export",
        "onnx",
        "--checkpoint",
        run_s,
        "--int8",
        "--out",
        onnx.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("int8 QDQ") && onnx.exists(), "{out}");
    let calibration = memseg_train::quantize::calibration_path(run);
    std::fs::write(&calibration, "{ not json").unwrap();
    assert_clean_failure(
        &["eval", "--checkpoint", run_s, "--engine", "int8"],
        &["int8-calibration.json", "not an int8 calibration file"],
    );
}

#[test]
fn weights_import_reports_and_names_a_wrong_format() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../memseg-models/tests/fixtures/official_mobilenetv2_legacy.pth"
    );
    let out = dir.path().join("mv2.bpk");
    let (ok, stdout, err) = memseg(&[
        "weights",
        "import",
        "--format",
        "official-mobilenetv2",
        fixture,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("255 tensors applied, 0 missing, 0 shape-mismatched, 0 unused, 7 unused by design"),
        "{stdout}"
    );
    assert!(out.exists());
    assert_clean_failure(
        &[
            "weights",
            "import",
            "--format",
            "torchvision-resnet18",
            fixture,
            "--out",
            out.to_str().unwrap(),
        ],
        &[
            "official_mobilenetv2_legacy.pth",
            "look like the 'official-mobilenetv2' format",
        ],
    );
    assert_clean_failure(
        &[
            "weights",
            "import",
            "--format",
            "caffe",
            fixture,
            "--out",
            out.to_str().unwrap(),
        ],
        &["unknown weights format 'caffe'"],
    );
}

/// Rows of `kind` from a `--json` report.
fn rows_of<'a>(rows: &'a [serde_json::Value], kind: &str) -> Vec<&'a serde_json::Value> {
    rows.iter().filter(|r| r["kind"] == kind).collect()
}

#[test]
fn bench_train_reports_both_variants() {
    let (ok, out, err) = memseg(&[
        "bench-train",
        "--model",
        "mobilenetv2-os16-upsampling",
        "--batch",
        "2",
        "--input",
        "32x32",
        "--warmup",
        "0",
        "--iters",
        "2",
        "--rounds",
        "2",
        "--threads",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&out).unwrap();
    let steps = rows_of(&rows, "steps");
    let names: Vec<&str> = steps.iter().map(|r| r["model"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["mobilenetv2-os16-upsampling", "mobilenetv2-os16-upsampling-mem"]
    );
    for r in &steps {
        let (ms, ips) = (r["median_ms"].as_f64().unwrap(), r["images_per_s"].as_f64().unwrap());
        assert!(ms > 0.0 && (ips - 2e3 / ms).abs() < 1e-6 * ips, "{r}");
        assert_eq!(floats_of(&r["round_medians_ms"]).len(), 2, "{r}");
        assert!(r["peak_mb"].as_f64().unwrap() > 0.0, "{r}");
        assert_eq!(r["threads"].as_u64(), Some(1), "--threads 1: {r}");
    }
    // The memory's cost is the difference of the two variants within each round.
    let cost = rows_of(&rows, "memory_cost");
    assert_eq!(cost.len(), 1);
    let (no, with) = (
        floats_of(&steps[0]["round_medians_ms"]),
        floats_of(&steps[1]["round_medians_ms"]),
    );
    let per_round = floats_of(&cost[0]["per_round_ms"]);
    for k in 0..2 {
        assert!((per_round[k] - (with[k] - no[k])).abs() < 1e-9, "{:?}", cost[0]);
    }
    assert!(rows_of(&rows, "ratio").is_empty(), "no PyTorch side was asked for");
    // Logs to a pipe are plain text: no colour codes.
    let logged = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["bench-train", "--model", "mobilenetv2-os16-upsampling", "--batch", "1"])
        .args(["--input", "32x32", "--warmup", "0", "--iters", "1", "--rounds", "1"])
        .env("MEMSEG_LOG", "info")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&logged.stderr);
    assert!(logged.status.success() && log.contains("step 0 loss"), "{log}");
    assert!(!log.contains('\u{1b}'), "ANSI codes in a piped log: {log:?}");
    assert_clean_failure(
        &["bench-train", "--batch", "0"],
        &["--batch, --iters and --rounds must be at least 1"],
    );
    assert_clean_failure(&["bench-train", "--model", "resnet7-os16-upsampling"], &["resnet7"]);
    assert_clean_failure(&["bench-train", "--threads", "0"], &["--threads must be at least 1"]);
}

/// `bench-train --vs-pytorch` with a stand-in for train_bench_pytorch.py (a shell script speaking
/// its `--serve` protocol, every step 40 ms without memory and 50 ms with): each server runs once
/// per round, in turn, and each ratio is memseg's round median over the same round's.
#[test]
fn bench_train_alternates_with_a_pytorch_server() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("train_bench_pytorch.py"),
        stand_in_server(
            r#"# model batch HxW warmup iters device mem|nomem --serve
[ "$8" = "--serve" ] || exit 3
ms=40; [ "$7" = mem ] && ms=50
echo '{"ready": true, "framework": "stand-in", "device": "cpu"}'"#,
            r#"echo "$7 $cmd $n" >> "$REQUEST_LOG""#,
            "",
            r#"{"peak_mb": 7.5, "peak_kind": "peak RSS"}"#,
        ),
    )
    .unwrap();
    let out = with_stand_ins(
        dir.path(),
        &[
            "bench-train",
            "--model",
            "mobilenetv2-os16-upsampling",
            "--batch",
            "1",
            "--input",
            "32x32",
            "--warmup",
            "0",
            "--iters",
            "2",
            "--rounds",
            "3",
            "--vs-pytorch",
            "--json",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let steps = rows_of(&rows, "steps");
    assert_eq!(steps.len(), 4);
    assert_eq!(steps[2]["framework"], "stand-in");
    assert_eq!(floats_of(&steps[3]["round_medians_ms"]), [50.0; 3]);
    assert_eq!(steps[3]["peak_mb"].as_f64(), Some(7.5));
    let ratios = rows_of(&rows, "ratio");
    assert_eq!(ratios.len(), 2);
    for (v, torch_ms) in [(0, 40.0), (1, 50.0)] {
        let ours = floats_of(&steps[v]["round_medians_ms"]);
        let per_round = floats_of(&ratios[v]["per_round"]);
        assert_eq!(ratios[v]["model"], steps[v]["model"]);
        for k in 0..3 {
            assert!((per_round[k] - ours[k] / torch_ms).abs() < 1e-9, "{:?}", ratios[v]);
        }
    }
    let torch_cost = rows_of(&rows, "memory_cost")
        .into_iter()
        .find(|r| r["framework"] == "stand-in")
        .unwrap();
    assert_eq!(floats_of(&torch_cost["per_round_percent"]), [25.0; 3]);
    // Every round the same: the median's bootstrap interval is that value.
    assert_eq!(floats_of(&torch_cost["interval_percent"]), [25.0; 2]);
    let requests = std::fs::read_to_string(dir.path().join("requests.log")).unwrap();
    assert_eq!(
        requests.lines().collect::<Vec<_>>(),
        [
            "nomem run 2",
            "mem run 2",
            "mem run 2",
            "nomem run 2",
            "nomem run 2",
            "mem run 2",
            "nomem done ",
            "mem done ",
        ],
        "each server runs once per round, in turn, then is told it is done"
    );
}

/// A shell script speaking the reference scripts' `--serve` protocol (tools/reference/serve.py):
/// `setup` checks the arguments, sets `$ms` (each timing) and prints the ready line; every request
/// runs `on_request`, every "run N [W]" `on_run` and answers N timings of `$ms`; "done" ends it
/// with `last`.
fn stand_in_server(setup: &str, on_request: &str, on_run: &str, last: &str) -> String {
    format!(
        r#"{setup}
while read cmd n warm; do
  {on_request}
  case "$cmd" in
    run) {on_run}
         printf '{{"times_ms": ['; i=0
         while [ $i -lt $n ]; do [ $i -gt 0 ] && printf ','; printf '%s' $ms; i=$((i+1)); done
         echo ']}}' ;;
    done) break ;;
  esac
done
echo '{last}'
"#
    )
}

fn floats_of(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// `memseg bench --vs-pytorch` of a small network with `dir/bench_pytorch.py` (a shell script)
/// standing in for the PyTorch side; its requests are logged to `dir/requests.log`.
fn bench_against_stand_in(dir: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["bench", "--model", "mobilenetv2-os16-upsampling", "--input", "32x32"];
    args.extend(["--engine", "fast", "--vs-pytorch"]);
    args.extend(extra);
    with_stand_ins(dir, &args)
}

/// `memseg ARGS` with the reference scripts taken from `dir` (shell stand-ins, run by
/// `--python /bin/sh`) and their requests logged to `dir/requests.log`.
fn with_stand_ins(dir: &std::path::Path, args: &[&str]) -> std::process::Output {
    with_stand_ins_env(dir, args, &[])
}

/// [`with_stand_ins`] with the environment `vars` too.
fn with_stand_ins_env(dir: &std::path::Path, args: &[&str], vars: &[(&str, &str)]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(args)
        .args(["--python", "/bin/sh"])
        .env("MEMSEG_LOG", "warn")
        .env("MEMSEG_REFERENCE_DIR", dir)
        .env("REQUEST_LOG", dir.join("requests.log"))
        .envs(vars.iter().copied())
        .output()
        .unwrap()
}

/// `bench --vs-pytorch` with a stand-in for bench_pytorch.py (a shell script speaking its
/// `--serve` protocol, with fixed times per mode): the two sides take turns round by round, and
/// each ratio is ours over the faster fp32 layout (or bf16) of the same round.
#[test]
fn bench_vs_pytorch_interleaves_rounds_and_takes_ratios_per_round() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bench_pytorch.py"),
        stand_in_server(
            r#"mode="$5"
case "$mode" in nchw) ms=1000 ;; channels_last) ms=800 ;; *) ms=400 ;; esac
[ "$6" = "--serve" ] || exit 3
echo "{\"ready\": true, \"framework\": \"stand-in $mode\", \"threads\": 2}""#,
            "",
            r#"echo "$mode $n $warm" >> "$REQUEST_LOG""#,
            r#"{"peak_rss_mb": 123}"#,
        ),
    )
    .unwrap();
    let out = bench_against_stand_in(
        dir.path(),
        &["--iters", "2", "--warmup", "1", "--rounds", "3", "--json"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    let of = |kind: &str| rows.iter().filter(|r| r["kind"] == kind).collect::<Vec<_>>();
    assert_eq!(of("alone").len(), 2);
    let inter = of("interleaved");
    let engines: Vec<&str> = inter.iter().map(|r| r["engine"].as_str().unwrap()).collect();
    assert_eq!(
        engines,
        ["pytorch nchw", "pytorch channels_last", "pytorch bf16", "fast", "fast"]
    );
    assert_eq!(inter[1]["median_ms"].as_f64().unwrap(), 800.0);
    assert_eq!(inter[0]["peak_rss_mb"].as_f64().unwrap(), 123.0);
    // Every side was asked for 3 rounds of 2 timed forwards after 1 untimed one.
    let requests = std::fs::read_to_string(dir.path().join("requests.log")).unwrap();
    for mode in ["nchw", "channels_last", "bf16"] {
        assert_eq!(
            requests.lines().filter(|l| *l == format!("{mode} 2 1")).count(),
            3,
            "{requests}"
        );
    }
    let ratios = of("ratio");
    assert_eq!(ratios.len(), 4);
    for r in ratios {
        let ours = inter
            .iter()
            .find(|i| i["model"] == r["model"] && i["engine"] == "fast")
            .unwrap();
        let floats =
            |v: &serde_json::Value| -> Vec<f64> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
        let rounds = floats(&ours["round_medians_ms"]);
        let reference = if r["against"] == "pytorch bf16" { 400.0 } else { 800.0 };
        let per_round = floats_of(&r["per_round"]);
        assert_eq!(per_round.len(), 3);
        for (got, ours) in per_round.iter().zip(&rounds) {
            assert!((got - ours / reference).abs() < 1e-12, "{r}");
        }
    }
    // The memory module's cost, round by round: the memory variant's round medians minus the
    // plain one's.
    let cost = of("memory_cost");
    assert_eq!(cost.len(), 1);
    let medians = |i: usize| floats_of(&inter[i]["round_medians_ms"]);
    let diffs = floats_of(&cost[0]["per_round_ms"]);
    for (r, d) in diffs.iter().enumerate() {
        assert!((d - (medians(4)[r] - medians(3)[r])).abs() < 1e-9, "{:?}", cost[0]);
    }
    let mut sorted = diffs.clone();
    sorted.sort_by(f64::total_cmp);
    assert_eq!(cost[0]["median_ms"].as_f64().unwrap(), sorted[1]);
}

/// A PyTorch side that dies before it is ready is a clear error, not a hang or a panic.
#[test]
fn bench_vs_pytorch_reports_a_pytorch_side_that_fails() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bench_pytorch.py"),
        "echo 'no torch here' >&2; exit 1\n",
    )
    .unwrap();
    let out = bench_against_stand_in(dir.path(), &["--iters", "1", "--warmup", "0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bench_pytorch.py") && err.contains("exited early"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

/// `memseg bench --json` of MobileNetV2-Upsampling at 32x48 on `engine` against the ONNX peers
/// `vs` (the stand-ins in `dir`): 3 rounds of 2 forwards, one thread; its rows.
fn bench_vs_stand_ins(dir: &Path, engine: &str, vs: &str) -> Vec<serde_json::Value> {
    bench_vs_stand_ins_env(dir, engine, vs, &[]).0
}

/// [`bench_vs_stand_ins`] with the environment `vars`: the rows and what memseg wrote to stderr.
fn bench_vs_stand_ins_env(
    dir: &Path,
    engine: &str,
    vs: &str,
    vars: &[(&str, &str)],
) -> (Vec<serde_json::Value>, String) {
    let args = [
        "bench",
        "--model",
        "mobilenetv2-os16-upsampling",
        "--input",
        "32x48",
        "--engine",
        engine,
        "--vs",
        vs,
        "--iters",
        "2",
        "--warmup",
        "0",
        "--rounds",
        "3",
        "--threads",
        "1",
        "--json",
    ];
    let out = with_stand_ins_env(dir, &args, vars);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    (serde_json::from_slice(&out.stdout).unwrap(), err)
}

/// `bench --engine fast,int8 --vs onnxruntime`: the peer also runs the QDQ file of the int8
/// network, and memseg's int8 engine is set against its own f32 engine round by round.
#[test]
fn bench_int8_engine_against_the_peers_and_its_own_f32() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bench_onnx.py"),
        stand_in_server(
            r#"# engine file HxW warmup --serve
[ "$5" = "--serve" ] || exit 3
[ -s "$2" ] || { echo "no ONNX file at $2" >&2; exit 4; }
case "$2" in *int8-qdq*) ms=60 ;; *) ms=100 ;; esac
echo "$1 $2" >> "$REQUEST_LOG"
echo "{\"ready\": true, \"framework\": \"stand-in $1\", \"threads\": $THREADS}""#,
            "",
            "",
            r#"{"peak_rss_mb": 42}"#,
        ),
    )
    .unwrap();
    let rows = bench_vs_stand_ins(dir.path(), "fast,int8", "onnxruntime");
    let inter = rows_of(&rows, "interleaved");
    let engines: Vec<&str> = inter.iter().map(|r| r["engine"].as_str().unwrap()).collect();
    assert_eq!(
        engines,
        [
            "onnxruntime",
            "onnxruntime int8",
            "onnxruntime",
            "onnxruntime int8",
            "fast",
            "int8",
            "fast",
            "int8"
        ]
    );
    // The int8 peer loaded the QDQ files, one per variant.
    let requests = std::fs::read_to_string(dir.path().join("requests.log")).unwrap();
    assert_eq!(
        requests.lines().filter(|l| l.contains("int8-qdq")).count(),
        2,
        "{requests}"
    );
    let medians = |model: &str, engine: &str| -> Vec<f64> {
        floats_of(
            &inter
                .iter()
                .find(|r| r["model"] == model && r["engine"] == engine)
                .unwrap()["round_medians_ms"],
        )
    };
    let own: Vec<&serde_json::Value> = rows_of(&rows, "ratio")
        .into_iter()
        .filter(|r| r["engine"] == "int8" && r["against"] == "fast")
        .collect();
    assert_eq!(own.len(), 2, "one per variant");
    for r in own {
        let model = r["model"].as_str().unwrap();
        let (int8, fast) = (medians(model, "int8"), medians(model, "fast"));
        for ((got, i), f) in floats_of(&r["per_round"]).iter().zip(&int8).zip(&fast) {
            assert!((got - i / f).abs() < 1e-12, "{r}");
        }
    }
}

/// A stand-in for bench_onnx.py (a shell script speaking its `--serve` protocol) with fixed
/// times per runtime and variant, logging each file it loads.
fn write_onnx_stand_in(dir: &Path) {
    std::fs::write(
        dir.join("bench_onnx.py"),
        stand_in_server(
            r#"# engine file HxW warmup --serve
[ "$5" = "--serve" ] || exit 3
[ -s "$2" ] || { echo "no ONNX file at $2" >&2; exit 4; }
case "$1-$2" in
  onnxruntime-*-mem-*) ms=110 ;; onnxruntime-*) ms=100 ;;
  openvino-*-mem-*) ms=120 ;; *) ms=80 ;;
esac
echo "$1 $2 $3 $(head -c 2 "$2" | od -An -tx1 | tr -d ' ')" >> "$REQUEST_LOG"
echo "{\"ready\": true, \"framework\": \"stand-in $1\", \"threads\": $THREADS}""#,
            "",
            "",
            r#"{"peak_rss_mb": 42}"#,
        ),
    )
    .unwrap();
}

/// With memseg's float path capped (`MEMSEG_F32_ISA`) and peers beside it, the benchmark says
/// what the peers run instead: ONNX Runtime its widest kernels, OpenVINO what
/// `ONEDNN_MAX_CPU_ISA` allows, or its widest without it.
#[test]
fn bench_says_the_peers_are_not_held_to_a_capped_path() {
    let dir = tempfile::tempdir().unwrap();
    write_onnx_stand_in(dir.path());
    let capped = [("MEMSEG_F32_ISA", "baseline")];
    let (_, err) = bench_vs_stand_ins_env(dir.path(), "fast", "onnxruntime,openvino", &capped);
    for want in [
        "float baseline",
        "int8 portable",
        "ONNX Runtime has no such cap",
        "unless ONEDNN_MAX_CPU_ISA is set",
    ] {
        assert!(err.contains(want), "{want:?} in {err}");
    }
    let with_cap = [("MEMSEG_F32_ISA", "baseline"), ("ONEDNN_MAX_CPU_ISA", "AVX2")];
    let (_, err) = bench_vs_stand_ins_env(dir.path(), "fast", "openvino", &with_cap);
    assert!(err.contains("OpenVINO runs at most ONEDNN_MAX_CPU_ISA=AVX2"), "{err}");
    assert!(!err.contains("ONNX Runtime"), "{err}");
}

/// `bench --vs onnxruntime,openvino` with a stand-in for bench_onnx.py (a shell script speaking
/// its `--serve` protocol, with fixed times per runtime and variant): each peer loads the ONNX
/// file memseg exported for the variant, the sides take turns, and each ratio is ours over that
/// peer's (or the faster peer's) time in the same round.
#[test]
fn bench_vs_onnx_peers_times_memsegs_export_in_rounds() {
    let dir = tempfile::tempdir().unwrap();
    write_onnx_stand_in(dir.path());
    let (rows, err) = bench_vs_stand_ins_env(dir.path(), "fast", "onnxruntime,openvino", &[]);
    assert!(!err.contains("widest paths"), "no cap, no note: {err}");
    let inter = rows_of(&rows, "interleaved");
    let sides: Vec<(&str, &str)> = inter
        .iter()
        .map(|r| (r["model"].as_str().unwrap(), r["engine"].as_str().unwrap()))
        .collect();
    let (base, mem) = ("mobilenetv2-os16-upsampling", "mobilenetv2-os16-upsampling-mem");
    assert_eq!(
        sides,
        [
            (base, "onnxruntime"),
            (base, "openvino"),
            (mem, "onnxruntime"),
            (mem, "openvino"),
            (base, "fast"),
            (mem, "fast"),
        ]
    );
    assert_eq!(inter[1]["framework"], "stand-in openvino");
    assert_eq!(inter[2]["peak_rss_mb"].as_f64(), Some(42.0));
    assert_eq!(floats_of(&inter[3]["round_medians_ms"]), [120.0; 3]);
    assert!(inter.iter().all(|r| r["threads"] == 1), "{inter:?}");
    // Each peer loaded the file of its variant, at the benchmark's size: an ONNX protobuf
    // (field 1, ir_version, comes first: 0x08). The folder is gone after the run.
    let requests = std::fs::read_to_string(dir.path().join("requests.log")).unwrap();
    let loads: Vec<Vec<&str>> = requests.lines().map(|l| l.split(' ').collect()).collect();
    assert_eq!(loads.len(), 4, "{requests}");
    for (load, (model, engine)) in loads.iter().zip(&sides) {
        assert_eq!(load[0], *engine);
        assert!(load[1].contains(&format!("{model}-32x48-mask.onnx")), "{requests}");
        assert_eq!(load[2], "32x48");
        assert!(load[3].starts_with("08"), "{requests}");
        assert!(!std::path::Path::new(load[1]).exists(), "{} was left behind", load[1]);
    }
    let ratios = rows_of(&rows, "ratio");
    assert_eq!(ratios.len(), 6, "per variant: each peer and the best of them");
    for r in &ratios {
        let model = r["model"].as_str().unwrap();
        let ours = floats_of(
            &inter
                .iter()
                .find(|i| i["model"] == model && i["engine"] == "fast")
                .unwrap()["round_medians_ms"],
        );
        let mem_variant = model == mem;
        let reference = match r["against"].as_str().unwrap() {
            "onnxruntime" => {
                if mem_variant {
                    110.0
                } else {
                    100.0
                }
            }
            "openvino" => {
                if mem_variant {
                    120.0
                } else {
                    80.0
                }
            }
            "best of onnxruntime, openvino" => {
                if mem_variant {
                    110.0
                } else {
                    80.0
                }
            }
            other => panic!("unexpected reference {other}"),
        };
        let per_round = floats_of(&r["per_round"]);
        for (got, ours) in per_round.iter().zip(&ours) {
            assert!((got - ours / reference).abs() < 1e-12, "{r}");
        }
        let range = floats_of(&r["range"]);
        let lo = per_round.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = per_round.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(range, [lo, hi]);
        // The median's bootstrap interval: inside the range, around the median.
        let interval = floats_of(&r["interval"]);
        let median = r["median"].as_f64().unwrap();
        assert!(
            lo <= interval[0] && interval[0] <= median && median <= interval[1] && interval[1] <= hi,
            "{r}"
        );
    }
    let costs = rows_of(&rows, "memory_cost");
    let engines: Vec<&str> = costs.iter().map(|r| r["engine"].as_str().unwrap()).collect();
    assert_eq!(engines, ["onnxruntime", "openvino", "fast"]);
    for d in floats_of(&costs[1]["per_round_ms"]) {
        assert!((d - 40.0).abs() < 1e-9, "{:?}", costs[1]);
    }
    assert_eq!(costs[0]["median_percent"].as_f64().unwrap().round(), 10.0);
}

/// An unknown peer is refused before anything is built, naming the valid ones.
#[test]
fn bench_refuses_an_unknown_peer() {
    let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args([
            "bench",
            "--model",
            "mobilenetv2-os16-upsampling",
            "--vs",
            "onnxruntime,tensorrt",
        ])
        .env("MEMSEG_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--vs tensorrt") && err.contains("pytorch, onnxruntime or openvino"),
        "{err}"
    );
}

/// `--duration`: forwards back to back for the given time per variant, the tail and drift of
/// their latencies in the JSON and the report, and `--plot`'s chart of every forward.
#[test]
fn bench_duration_reports_the_tail_and_drift_and_plots_them() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("latency.png");
    let args = |json: bool| {
        let mut v = vec![
            "bench",
            "--model",
            "mobilenetv2-os16-upsampling",
            "--input",
            "32x48",
            "--engine",
            "fast",
            "--warmup",
            "1",
            "--duration",
            "0.5",
            "--plot",
            png.to_str().unwrap(),
        ];
        if json {
            v.push("--json");
        }
        v
    };
    let (ok, stdout, err) = memseg(&args(true));
    assert!(ok, "{err}");
    let rows: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2, "both variants: {stdout}");
    for r in rows {
        let s = &r["sustained"];
        let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
        let forwards = s["forwards"].as_u64().unwrap();
        assert!(forwards >= 2, "{r}");
        assert_eq!(r["iterations"].as_u64(), Some(forwards));
        assert!(f("seconds") >= 0.5, "{r}");
        assert!(
            f("p50_ms") <= f("p90_ms") && f("p90_ms") <= f("p99_ms") && f("p99_ms") <= f("max_ms"),
            "{r}"
        );
        let median = r["median_ms"].as_f64().unwrap();
        assert!(
            (median - f("p50_ms")).abs() <= 1e-9 * median,
            "the table's median is p50: {r}"
        );
        assert!(f("first_tenth_ms") > 0.0 && f("last_tenth_ms") > 0.0, "{r}");
        let drift = 100.0 * (f("last_tenth_ms") - f("first_tenth_ms")) / f("first_tenth_ms");
        assert!((drift - f("drift_percent")).abs() < 1e-9, "{r}");
    }
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (800, 450));
    // Drawn on: more than the white background and the axes.
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 10, "{} colours", colours.len());
    let (ok, stdout, err) = memseg(&args(false));
    assert!(ok, "{err}");
    assert!(stdout.contains("forwards back to back for 0.5 s"), "{stdout}");
    for variant in [
        "mobilenetv2-os16-upsampling fast:",
        "mobilenetv2-os16-upsampling-mem fast:",
    ] {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(variant))
            .unwrap_or_else(|| panic!("{stdout}"));
        assert!(
            line.contains(" p99 ") && line.contains("median of the first tenth"),
            "{line}"
        );
    }
    assert!(
        stdout.contains(&format!("latency over the run: {}", png.display())),
        "{stdout}"
    );
}

#[test]
fn bench_duration_refuses_bad_values_and_peers() {
    let base = [
        "bench",
        "--model",
        "mobilenetv2-os16-upsampling",
        "--input",
        "32x32",
        "--engine",
        "fast",
    ];
    let with = |extra: &[&'static str]| -> Vec<&'static str> { base.iter().chain(extra).copied().collect() };
    assert_clean_failure(&with(&["--duration", "0"]), &["--duration 0", "above 0"]);
    assert_clean_failure(&with(&["--duration", "nan"]), &["--duration NaN"]);
    assert_clean_failure(
        &with(&["--duration", "1", "--vs", "onnxruntime"]),
        &["--duration", "--vs"],
    );
    assert_clean_failure(&with(&["--plot", "x.png"]), &["--plot", "--duration"]);
}

/// A tiny `memseg bench --json` of `engines` with the environment `vars`.
fn bench_with_env(engines: &str, vars: &[(&str, &str)]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["bench", "--model", "mobilenetv2-os16-upsampling", "--input", "32x32"])
        .args(["--engine", engines, "--warmup", "0", "--iters", "1", "--json"])
        .envs(vars.iter().copied())
        .env("MEMSEG_LOG", "warn")
        .output()
        .unwrap()
}

/// The rows of a successful `bench --json`.
fn bench_rows(out: &std::process::Output) -> Vec<serde_json::Value> {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    rows.as_array().unwrap().clone()
}

/// A failed run whose error names every one of `words`, with no panic and no output.
fn assert_start_up_error(out: &std::process::Output, words: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(words.iter().all(|w| err.contains(w)), "{words:?} in {err}");
    assert!(!err.contains("panicked") && out.stdout.is_empty(), "{err}");
}

/// `MEMSEG_INT8_ISA` picks the int8 engine's kernel path, which the benchmark's rows name; a
/// path that does not exist, or that this CPU lacks, is one clear error before any work.
#[test]
fn the_int8_kernel_path_is_chosen_by_the_environment() {
    let rows = bench_rows(&bench_with_env("int8", &[("MEMSEG_INT8_ISA", "portable")]));
    assert_eq!(rows.len(), 2, "both variants: {rows:?}");
    for r in &rows {
        assert_eq!(r["int8_kernels"], "portable", "{r}");
    }
    let out = bench_with_env("int8", &[("MEMSEG_INT8_ISA", "avx9")]);
    assert_start_up_error(&out, &["MEMSEG_INT8_ISA", "\"avx9\"", "avx512-vnni"]);
}

/// `MEMSEG_F32_ISA` caps the float path of both runtime engines (what an AVX-512 machine uses to
/// run as an AVX2-only one would), and the int8 path's default follows it; the rows name both.
/// A bad value is one clear error before any work.
#[test]
fn the_float_path_is_chosen_by_the_environment() {
    let rows = bench_rows(&bench_with_env("fast,int8", &[("MEMSEG_F32_ISA", "baseline")]));
    assert_eq!(rows.len(), 4, "two engines, two variants: {rows:?}");
    for r in &rows {
        assert_eq!(r["float_kernels"], "baseline", "{r}");
        let int8 = if r["engine"] == "int8" { "portable" } else { "none" };
        assert_eq!(r["int8_kernels"].as_str().unwrap_or("none"), int8, "{r}");
    }
    let out = bench_with_env("fast", &[("MEMSEG_F32_ISA", "avx9")]);
    assert_start_up_error(&out, &["MEMSEG_F32_ISA", "\"avx9\"", "avx512", "baseline"]);
}

/// A bad `MEMSEG_WINOGRAD` is one clear error at start-up, before any work, never a panic.
#[test]
fn a_bad_winograd_policy_is_an_error_before_any_work() {
    let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["bench", "--model", "mobilenetv2-os16-upsampling", "--engine", "fast"])
        .env("MEMSEG_WINOGRAD", "f8")
        .env("MEMSEG_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("MEMSEG_WINOGRAD=\"f8\"") && err.contains("expected auto, f4, f2 or off"),
        "{err}"
    );
    assert!(!err.contains("panicked") && out.stdout.is_empty(), "{err}");
}
