//! A short training on the synthetic set beats the majority-class prediction by a wide margin on
//! the held-out sequences, and the training step does what the recipe says.

use burn::module::Module;
use burn::tensor::Device;
use memseg_data::synth::SynthConfig;
use memseg_train::checkpoint;
use memseg_train::data::open_splits;
use memseg_train::evaluate::{evaluate, majority_baseline};
use memseg_train::{Config, MiouConvention, trainer};

fn tiny_config(root: &std::path::Path, model: &str) -> Config {
    let mut cfg = Config::default();
    cfg.data.root = root.to_path_buf();
    cfg.data.synth = SynthConfig {
        seed: 1,
        width: 64,
        height: 48,
        train_sequences: 4,
        val_sequences: 1,
        test_sequences: 3,
        frames_per_sequence: 8,
    };
    cfg.model.name = model.into();
    cfg.train.epochs = 14;
    cfg.train.batch_size = 8;
    cfg.train.crop = [48, 48];
    cfg.train.scale_min = 0.8;
    cfg.train.scale_max = 1.25;
    cfg.train.log_every = 1000;
    cfg
}

#[test]
fn short_training_beats_twice_the_majority_class() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(&dir.path().join("data"), "mobilenetv2-os16-upsampling-mem");
    let r = trainer::train(&cfg, &dir.path().join("run"), &Default::default()).unwrap();
    let splits = open_splits(&cfg).unwrap();
    let device = Device::flex();
    let model = r.model.valid();
    let cm = evaluate(&model, &splits.test, true, &device).unwrap();
    let (_, major) = majority_baseline(&splits.train, &splits.test).unwrap();
    for conv in [MiouConvention::Present, MiouConvention::Official] {
        let (ours, base) = (cm.miou(conv), major.miou(conv));
        eprintln!("{conv:?}: trained {ours:.4} vs majority {base:.4}");
        assert!(
            ours >= 2.0 * base,
            "{conv:?}: mIoU {ours:.4} is not twice the majority-class {base:.4}"
        );
    }
    // The checkpoint reloads to the same predictions, memory items included.
    let (reloaded, meta) = checkpoint::load(&dir.path().join("run"), &device).unwrap();
    assert_eq!(meta.config, cfg);
    let cm2 = evaluate(&reloaded, &splits.test, true, &device).unwrap();
    assert_eq!(cm, cm2);
    let items = |m: &memseg_models::Segmentor| {
        m.memory
            .as_ref()
            .unwrap()
            .items
            .val()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap()
    };
    assert_eq!(items(&model), items(&reloaded));
    // Loss went down.
    let log = std::fs::read_to_string(dir.path().join("run/metrics.jsonl")).unwrap();
    let main: Vec<f64> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["main"]
                .as_f64()
                .unwrap()
        })
        .collect();
    let head: f64 = main[..5].iter().sum::<f64>() / 5.0;
    let tail: f64 = main[main.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(tail < 0.7 * head, "main loss {head:.3} -> {tail:.3}");
    assert!(dir.path().join("run/loss.png").exists());
}

#[test]
fn run_folder_is_not_overwritten_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(&dir.path().join("data"), "mobilenetv2-os16-upsampling");
    cfg.data.synth.train_sequences = 1;
    cfg.data.synth.frames_per_sequence = 8;
    cfg.train.epochs = 1;
    let run = dir.path().join("run");
    trainer::train(&cfg, &run, &Default::default()).unwrap();
    let err = trainer::train(&cfg, &run, &Default::default())
        .err()
        .expect("second run must refuse")
        .to_string();
    assert!(err.contains("--force"), "{err}");
    let force = trainer::TrainOptions {
        force: true,
        ..Default::default()
    };
    trainer::train(&cfg, &run, &force).unwrap();
}

#[test]
fn nan_in_a_batch_stops_the_run_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(&dir.path().join("data"), "mobilenetv2-os16-upsampling-mem");
    cfg.data.synth.train_sequences = 1;
    cfg.train.epochs = 2;
    cfg.train.checkpoint_every = 1;
    cfg.train.val_every = 0;
    let run = dir.path().join("run");
    let opts = trainer::TrainOptions {
        batch_hook: Some(Box::new(|iteration, batch| {
            if iteration == 1 {
                batch.images[5] = f32::NAN;
            }
        })),
        ..Default::default()
    };
    let err = format!(
        "{:#}",
        trainer::train(&cfg, &run, &opts)
            .err()
            .expect("a NaN must stop the run")
    );
    assert!(err.contains("iteration 1") && err.contains("non-finite loss"), "{err}");
    assert!(err.contains("last checkpoint is kept"), "{err}");
    let states = checkpoint::states(&run);
    assert_eq!(states.iter().map(|s| s.0).collect::<Vec<_>>(), vec![1]);
    assert!(!run.join(checkpoint::FINAL_DIR).exists());
    // The last good state resumes (and the NaN is gone without the hook).
    let r = trainer::train(
        &cfg,
        &run,
        &trainer::TrainOptions {
            resume: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(r.finished && r.final_loss.is_finite());
}

#[test]
fn a_disk_too_small_for_the_checkpoints_fails_fast() {
    let dir = tempfile::tempdir().unwrap();
    let err = trainer::preflight(dir.path(), u64::MAX).err().unwrap().to_string();
    assert!(err.contains("MB free") && err.contains("keep_last"), "{err}");
    trainer::preflight(dir.path(), 1).unwrap();
    // Two states of model + momentum, best and final, and 64 MB for logs.
    assert_eq!(
        trainer::checkpoint_bytes_needed(1 << 20, 2),
        (3 * 2 + 2) * 4 * (1 << 20) + (64 << 20)
    );
}

#[test]
fn memory_items_warm_start_from_another_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(&dir.path().join("data"), "mobilenetv2-os16-upsampling-mem");
    cfg.data.synth.train_sequences = 1;
    cfg.train.epochs = 1;
    cfg.train.val_every = 0;
    let donor = dir.path().join("donor");
    let d = trainer::train(&cfg, &donor, &Default::default()).unwrap();
    let items = |m: &memseg_models::Segmentor| m.memory.as_ref().unwrap().items.val().into_data();
    let mut warm = cfg.clone();
    warm.train.seed = 9;
    warm.model.memory_init = Some(donor.clone());
    let run = dir.path().join("warm");
    let stop_now = trainer::TrainOptions {
        stop_after: Some(0),
        ..Default::default()
    };
    trainer::train(&warm, &run, &stop_now).unwrap();
    let (m, _) = checkpoint::load(&checkpoint::state_dir(&run, 0), &burn::tensor::Device::flex()).unwrap();
    assert_eq!(
        items(&m),
        items(&d.model.valid()),
        "the warm start installs the donor's items"
    );
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(log.contains("memory items (24x320) warm-started from"), "{log}");
    // A donor with another number of items is refused by shape.
    let mut bad = warm.clone();
    bad.model.memory_items = 12;
    let err = format!(
        "{:#}",
        trainer::train(&bad, &dir.path().join("bad"), &stop_now).err().unwrap()
    );
    assert!(err.contains("items are 24x320, this model needs 12x320"), "{err}");
}

#[test]
fn training_starts_from_imported_imagenet_weights() {
    let dir = tempfile::tempdir().unwrap();
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../memseg-models/tests/fixtures");
    let mut cfg = tiny_config(&dir.path().join("data"), "mobilenetv2-os16-upsampling");
    cfg.data.synth.train_sequences = 1;
    cfg.train.val_every = 0;
    // The official MemSeg MobileNetV2 weights layout, in PyTorch's legacy (pre-1.6) format.
    cfg.model.pretrained = Some(fixtures.join("official_mobilenetv2_legacy.pth"));
    cfg.model.pretrained_format = Some("official-mobilenetv2".into());
    let run = dir.path().join("run");
    let stop_now = trainer::TrainOptions {
        stop_after: Some(0),
        ..Default::default()
    };
    trainer::train(&cfg, &run, &stop_now).unwrap();
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(
        log.contains("pretrained weights:") && log.contains("0 missing"),
        "{log}"
    );
    // The stem weights are the file's, not a fresh initialisation.
    let (m, _) = checkpoint::load(&checkpoint::state_dir(&run, 0), &burn::tensor::Device::flex()).unwrap();
    let (file, _) = memseg_models::import::apply_pretrained(
        checkpoint::build_model(&cfg, &burn::tensor::Device::flex()).unwrap(),
        cfg.model.pretrained.as_ref().unwrap(),
        Some("official-mobilenetv2"),
    )
    .unwrap();
    let stem = |m: &memseg_models::Segmentor| match &m.encoder {
        memseg_models::segmentor::Encoder::MobileNetV2(e) => e.stem.conv.weight.val().into_data(),
        _ => unreachable!(),
    };
    assert_eq!(stem(&m), stem(&file));
    // A wrong layout is refused by name.
    let mut bad = cfg.clone();
    bad.model.pretrained_format = Some("torchvision-resnet18".into());
    let err = format!(
        "{:#}",
        trainer::train(&bad, &dir.path().join("bad"), &stop_now).err().unwrap()
    );
    assert!(err.contains("model.pretrained"), "{err}");
    // An official `memory_{epoch}.pt` (a bare torch.save tensor) is read and checked by shape.
    let mut mem = cfg.clone();
    mem.model.name = "mobilenetv2-os16-upsampling-mem".into();
    mem.model.memory_init = Some(fixtures.join("memory_raw_zip.pt"));
    let err = format!(
        "{:#}",
        trainer::train(&mem, &dir.path().join("mem"), &stop_now).err().unwrap()
    );
    assert!(err.contains("items are 4x6, this model needs 24x320"), "{err}");
}
