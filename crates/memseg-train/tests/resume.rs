//! A run stopped in the middle of an epoch and resumed continues exactly: after 2N iterations
//! its weights, their change since the stop, the momentum buffers, the BN statistics and the
//! memory items equal those of an uninterrupted run (dropout on), tensor by tensor. Alone in its
//! test binary: Burn's Flex backend draws dropout masks from one process-wide generator.

use memseg_data::synth::SynthConfig;
use memseg_train::checkpoint::{self, MODEL_FILE, OPTIMIZER_FILE};
use memseg_train::{Config, trainer};
use std::collections::BTreeMap;
use std::path::Path;

fn config(root: &Path) -> Config {
    let mut cfg = Config::default();
    cfg.data.root = root.to_path_buf();
    cfg.data.synth = SynthConfig {
        seed: 2,
        width: 48,
        height: 40,
        train_sequences: 2,
        val_sequences: 1,
        test_sequences: 1,
        frames_per_sequence: 4,
    };
    // The aux head's Dropout2d(0.1) is on in training.
    cfg.model.name = "mobilenetv2-os16-upsampling-mem".into();
    cfg.train.epochs = 3;
    cfg.train.batch_size = 4;
    cfg.train.crop = [32, 32];
    cfg.train.seed = 11;
    cfg.train.checkpoint_every = 1;
    cfg.train.keep_last = 10;
    cfg.train.val_every = 1;
    cfg
}

/// Every tensor of a training state by name: `model/<path>` and `optim/<param path>/<buffer>`
/// (the optimiser file keys its buffers by parameter id; the model file maps ids to paths).
fn state(dir: &Path) -> BTreeMap<String, Vec<f64>> {
    let read = |f: &str| checkpoint::pack_tensors(std::fs::read(dir.join(f)).unwrap()).unwrap();
    let mut out = BTreeMap::new();
    let mut paths = BTreeMap::new();
    for (name, id, values) in read(MODEL_FILE) {
        if let Some(id) = id {
            paths.insert(id, name.clone());
        }
        out.insert(format!("model/{name}"), values);
    }
    for (name, id, values) in read(OPTIMIZER_FILE) {
        let id = id.expect("optimiser tensors carry their parameter id");
        let (_, key) = name.split_once('.').unwrap();
        out.insert(format!("optim/{}/{key}", paths[&id]), values);
    }
    out
}

fn assert_same(what: &str, a: &BTreeMap<String, Vec<f64>>, b: &BTreeMap<String, Vec<f64>>) {
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "{what}: tensor sets differ"
    );
    let mut worst = 0.0f64;
    for (name, x) in a {
        let x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let c = memseg_nn::compare::agreement(&x, &b[name]);
        assert!(c.relative <= 1e-6, "{what}: {name} differs: {c:?}");
        worst = worst.max(c.relative);
    }
    eprintln!("{what}: {} tensors, largest relative difference {worst:.2e}", a.len());
}

fn delta(a: &BTreeMap<String, Vec<f64>>, b: &BTreeMap<String, Vec<f64>>) -> BTreeMap<String, Vec<f64>> {
    a.iter()
        .filter(|(n, _)| n.starts_with("model/"))
        .map(|(n, x)| (n.clone(), x.iter().zip(&b[n]).map(|(p, q)| p - q).collect()))
        .collect()
}

#[test]
fn stop_mid_epoch_and_resume_matches_the_straight_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir.path().join("data"));
    // 8 training images, batch 4: 2 iterations per epoch, 6 in all; N = 3 is inside epoch 1.
    let (straight, split) = (dir.path().join("straight"), dir.path().join("split"));
    let r = trainer::train(&cfg, &straight, &Default::default()).unwrap();
    assert!(r.finished);
    assert_eq!(r.iterations, 6);
    let first = trainer::train(
        &cfg,
        &split,
        &trainer::TrainOptions {
            stop_after: Some(3),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(!first.finished);
    assert_eq!(first.iterations, 3);
    assert!(!split.join(checkpoint::FINAL_DIR).exists());
    let resumed = trainer::train(
        &cfg,
        &split,
        &trainer::TrainOptions {
            resume: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(resumed.finished);
    assert_eq!(resumed.iterations, 6);

    let at = |run: &Path, it: usize| state(&checkpoint::state_dir(run, it));
    let (s3, s6) = (at(&straight, 3), at(&straight, 6));
    let (p3, p6) = (at(&split, 3), at(&split, 6));
    assert_same("state at the stop", &s3, &p3);
    assert_same("final state", &s6, &p6);
    assert_same("weight change since the stop", &delta(&s6, &s3), &delta(&p6, &p3));
    assert!(s6.keys().any(|k| k.starts_with("optim/")), "momentum buffers are saved");
    assert!(s6.keys().any(|k| k.contains("items")), "memory items are saved");

    // The logs hold each iteration once, as the straight run's do.
    let losses = |run: &Path| -> Vec<(u64, f64)> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (v["iteration"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
            })
            .collect()
    };
    assert_eq!(losses(&straight), losses(&split));
    let vals = |run: &Path| {
        std::fs::read_to_string(run.join("validation.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!((vals(&straight), vals(&split)), (3, 3));
    for f in [
        "loss.png",
        "lr.png",
        "miou.png",
        "best/model.bpk",
        "checkpoint/model.bpk",
    ] {
        assert!(split.join(f).exists(), "{f} missing");
    }
    // The run log tells the story; TensorBoard has every iteration once over both invocations.
    let log = std::fs::read_to_string(split.join("train.log")).unwrap();
    for needle in [
        "training mobilenetv2-os16-upsampling-mem",
        "stopped after 3 iterations",
        "resuming",
        "validation after epoch 3",
        "final model saved",
    ] {
        assert!(log.contains(needle), "train.log lacks '{needle}':\n{log}");
    }
    let mut steps: Vec<i64> = std::fs::read_dir(&split)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents."))
        .flat_map(|e| memseg_train::tensorboard::read_scalars(&e.path()).unwrap())
        .filter(|(_, tag, _)| tag == "loss/total")
        .map(|(step, _, _)| step)
        .collect();
    steps.sort();
    assert_eq!(steps, vec![0, 1, 2, 3, 4, 5]);

    // keep_last = 10 keeps all 6 states; a finished run refuses to resume.
    assert_eq!(checkpoint::states(&split).len(), 6);
    let err = trainer::train(
        &cfg,
        &split,
        &trainer::TrainOptions {
            resume: true,
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("already finished"), "{err}");

    // f16 with its dynamic loss scale: the first steps overflow at the initial scale and are
    // skipped (in train.log and metrics.jsonl); the scale travels with the training state, so the
    // resumed run skips and scales as the straight one and ends at the same state.
    let mut f16 = cfg.clone();
    f16.train.precision = memseg_nn::Precision::F16;
    let (straight, split) = (dir.path().join("straight-f16"), dir.path().join("split-f16"));
    trainer::train(&f16, &straight, &Default::default()).unwrap();
    let stop = trainer::TrainOptions {
        stop_after: Some(3),
        ..Default::default()
    };
    trainer::train(&f16, &split, &stop).unwrap();
    let resume = trainer::TrainOptions {
        resume: true,
        ..Default::default()
    };
    assert!(trainer::train(&f16, &split, &resume).unwrap().finished);
    assert_same("f16 final state", &at(&straight, 6), &at(&split, 6));
    let scales = |run: &Path| -> Vec<(f64, bool)> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (
                    v["loss_scale"].as_f64().unwrap(),
                    v["skipped"].as_bool().unwrap_or(false),
                )
            })
            .collect()
    };
    let (a, b) = (scales(&straight), scales(&split));
    println!("f16 loss scales and skips: {a:?}");
    assert_eq!(a, b, "the resumed run scales as the straight one");
    assert!(
        a[0] == (memseg_train::loss_scale::INITIAL, true),
        "the first step overflows: {a:?}"
    );
    assert!(a.iter().any(|&(_, skipped)| !skipped), "some steps train: {a:?}");
    let log = std::fs::read_to_string(straight.join("train.log")).unwrap();
    assert!(log.contains("f16 gradients overflowed at loss scale 65536"), "{log}");
    let meta = checkpoint::load_meta(&checkpoint::state_dir(&split, 3)).unwrap();
    assert_eq!(
        meta.loss_scale.map(|s| s.scale),
        Some(a[3].0),
        "the state at the stop holds the scale"
    );
}
