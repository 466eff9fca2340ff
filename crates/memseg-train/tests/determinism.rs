//! With a fixed seed on the CPU backend, two runs of a short training give identical losses and
//! identical weights. (Alone in its test binary: Burn's Flex backend draws dropout masks and
//! parameter initialisations from one process-wide generator, which a concurrent test would
//! consume.)

use memseg_data::synth::SynthConfig;
use memseg_train::{Config, trainer};

#[test]
fn same_seed_same_losses_and_weights() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.data.root = dir.path().join("data");
    cfg.data.synth = SynthConfig {
        seed: 3,
        width: 48,
        height: 40,
        train_sequences: 2,
        val_sequences: 0,
        test_sequences: 1,
        frames_per_sequence: 4,
    };
    cfg.model.name = "mobilenetv2-os16-upsampling-mem".into();
    cfg.train.epochs = 2;
    cfg.train.batch_size = 4;
    cfg.train.crop = [32, 32];
    cfg.train.seed = 5;
    let losses = |cfg: &Config, run: &str| -> (Vec<f64>, Vec<f32>) {
        let r = trainer::train(cfg, &dir.path().join(run), &Default::default()).unwrap();
        let log = std::fs::read_to_string(dir.path().join(run).join("metrics.jsonl")).unwrap();
        let l = log
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        let m = r
            .model
            .memory
            .as_ref()
            .unwrap()
            .items
            .val()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap();
        (l, m)
    };
    let (a, ia) = losses(&cfg, "a");
    let (b, ib) = losses(&cfg, "b");
    assert_eq!(a.len(), 4);
    assert_eq!(a, b, "losses differ between identical runs");
    assert_eq!(ia, ib, "memory items differ between identical runs");
    cfg.train.seed = 6;
    let (c, _) = losses(&cfg, "c");
    assert_ne!(a, c, "a different seed should give a different run");
}
