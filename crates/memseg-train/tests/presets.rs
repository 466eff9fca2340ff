//! Every preset in configs/ parses and validates, and the README's override example applies.

use memseg_train::Config;
use std::path::Path;

#[test]
fn every_preset_parses() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let cfg = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(memseg_models::lookup(&cfg.model.name).is_ok());
            n += 1;
        }
    }
    assert!(n >= 4, "expected the presets, found {n}");
    let cfg = Config::load(&dir.join("synthetic-mobilenetv2-mem.toml"))
        .unwrap()
        .with_overrides(&["train.epochs=2".into(), "model.name=mobilenetv2-os16-upsampling".into()])
        .unwrap();
    assert_eq!(
        (cfg.train.epochs, cfg.model.name.as_str()),
        (2, "mobilenetv2-os16-upsampling")
    );
    // The official ResNet18-DeepLabv3 RUGD config: K = 20, compactness 0.01, gamma frozen.
    let d = Config::load(&dir.join("rugd-resnet18-deeplabv3-mem.toml")).unwrap();
    assert_eq!(
        (d.model.memory_items, d.train.compact_weight, d.model.train_gamma),
        (20, 0.01, false)
    );
}
