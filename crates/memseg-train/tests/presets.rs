//! Every preset in configs/ parses and validates; every row of the paper's Table I has its
//! baseline and memory preset copying the official config; the paper's recipe is one override
//! away; and the README's override example applies.

use memseg_train::Config;
use std::path::{Path, PathBuf};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

#[test]
fn every_preset_parses() {
    let mut n = 0;
    for entry in std::fs::read_dir(dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let cfg = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(memseg_models::lookup(&cfg.model.name).is_ok());
            n += 1;
        }
    }
    assert!(n >= 31, "expected the presets, found {n}");
    let cfg = Config::load(&dir().join("synthetic-mobilenetv2-mem.toml"))
        .unwrap()
        .with_overrides(&["train.epochs=2".into(), "model.name=mobilenetv2-os16-upsampling".into()])
        .unwrap();
    assert_eq!(
        (cfg.train.epochs, cfg.model.name.as_str()),
        (2, "mobilenetv2-os16-upsampling")
    );
}

#[test]
fn table_one_rows_copy_the_official_configs() {
    let load = |f: &str| Config::load(&dir().join(f)).unwrap_or_else(|e| panic!("{f}: {e:#}"));
    for (stem, model) in [
        ("mobilenetv2-upsampling", "mobilenetv2official-os16-upsampling"),
        ("resnet18-upsampling", "resnet18-os16-upsampling"),
        ("hrnetv2w48-upsampling", "hrnetv2w48-os4-upsampling"),
        ("resnet18-pspnet", "resnet18-os16-pspnet"),
        ("resnet18-deeplabv3", "resnet18-os16-deeplabv3"),
        ("resnet18-danet", "resnet18-os16-danet"),
        ("resnet18-os8-deeplabv3", "resnet18-os8-deeplabv3"),
        ("resnet50-os8-deeplabv3", "resnet50-os8-deeplabv3"),
    ] {
        let mem = load(&format!("rugd-{stem}-mem.toml"));
        assert_eq!(mem.model.name, format!("{model}-mem"));
        let base = load(&format!("rugd-{stem}.toml"));
        assert!(!base.model.name.ends_with("-mem"));
        for c in [&mem, &base] {
            assert_eq!(
                (c.data.dataset.name(), c.model.classes, c.train.epochs),
                ("rugd", 24, 150)
            );
            assert_eq!(
                (c.train.crop, c.eval.long_side, c.eval.flip),
                ([512, 512], Some(688), true)
            );
        }
        // Gamma trains only where the official config puts the memory in an optimiser group.
        assert_eq!(mem.model.train_gamma, stem == "resnet18-pspnet", "{stem}");
        let official_k = if stem == "resnet18-deeplabv3" { 20 } else { 24 };
        assert_eq!(mem.model.memory_items, official_k, "{stem}");
        assert_eq!(mem.train.batch_size, if stem.starts_with("hrnet") { 6 } else { 8 });
    }
    // The official ResNet18-DeepLabv3 configs: memory at OS 16 with compactness 0.01, the
    // baseline at OS 8.
    let d = load("rugd-resnet18-deeplabv3-mem.toml");
    assert_eq!(d.train.compact_weight, 0.01);
    assert_eq!(
        load("rugd-resnet18-deeplabv3.toml").model.name,
        "resnet18-os8-deeplabv3"
    );
    assert!(!load("rugd-hrnetv2w48-upsampling-mem.toml").model.aux_head);
}

#[test]
fn the_paper_recipe_is_one_override_away_and_explicit_overrides_win() {
    let d = Config::load(&dir().join("rugd-resnet18-deeplabv3-mem.toml")).unwrap();
    let p = d.with_overrides(&["variant=paper".into()]).unwrap();
    assert_eq!(p.variant, "paper");
    assert_eq!(
        (
            p.model.memory_variant.as_str(),
            p.model.train_gamma,
            p.model.aux_head,
            p.model.memory_items
        ),
        ("paper", true, false, 24)
    );
    assert_eq!(
        (p.train.aux_weight, p.train.compact_weight, p.train.triplet_weight),
        (0.0, 0.0, 0.05)
    );
    let q = d
        .with_overrides(&["train.aux_weight=0.2".into(), "variant=paper".into()])
        .unwrap();
    assert_eq!(q.train.aux_weight, 0.2, "an explicit --set wins over the variant");
    let h = Config::load(&dir().join("rugd-hrnetv2w48-upsampling-mem.toml"))
        .unwrap()
        .with_overrides(&["variant=paper".into()])
        .unwrap();
    assert_eq!(h.train.batch_size, 8);
    let err = d.with_overrides(&["variant=papr".into()]).err().unwrap().to_string();
    assert!(err.contains("expected 'official' or 'paper'"), "{err}");
}

#[test]
fn table_two_rows_copy_the_official_rellis_configs() {
    let load = |f: &str| Config::load(&dir().join(f)).unwrap_or_else(|e| panic!("{f}: {e:#}"));
    for stem in [
        "mobilenetv2-upsampling",
        "mobilenetv2-deeplabv3",
        "resnet18-pspnet",
        "resnet18-danet",
        "resnet18-deeplabv3",
        "resnet18-os8-deeplabv3",
        "resnet50-os8-deeplabv3",
    ] {
        let (base, mem) = (
            load(&format!("rellis-{stem}.toml")),
            load(&format!("rellis-{stem}-mem.toml")),
        );
        assert_eq!(mem.model.name, format!("{}-mem", base.model.name));
        if stem.starts_with("mobilenetv2") {
            // The official configs ran the official MobileNetV2 forward.
            assert!(base.model.name.starts_with("mobilenetv2official-os16-"), "{stem}");
        }
        for c in [&base, &mem] {
            assert_eq!((c.data.dataset.name(), c.model.classes), ("rellis", 19));
            assert_eq!((c.train.crop, c.eval.long_side), ([640, 640], Some(960)));
        }
        let k = if ["resnet50-os8-deeplabv3", "mobilenetv2-upsampling"].contains(&stem) {
            20
        } else {
            19
        };
        assert_eq!(mem.model.memory_items, k, "{stem}");
        assert_eq!(
            mem.model.memory_init.is_some(),
            ["resnet18-pspnet", "resnet18-danet"].contains(&stem),
            "{stem}"
        );
        let epochs = if stem == "resnet50-os8-deeplabv3" { 150 } else { 200 };
        assert_eq!((base.train.epochs, mem.train.epochs), (epochs, 200), "{stem}");
    }
}
