//! `dataset = "rellis"` and `"folder"` through the config: mappings per split, validation.

use memseg_data::IGNORE;
use memseg_data::io::{atomic_write, encode_png_gray};
use memseg_train::Config;
use memseg_train::data::{open_splits, palette_for};
use std::path::Path;

/// A RELLIS-3D tree, one 8 x 5 frame per split, rows of raw ids void, dirt, grass, 29, sky.
fn rellis_tree(root: &Path) {
    let lists = root.join("Rellis_3D_list");
    std::fs::create_dir_all(&lists).unwrap();
    for (split, seq) in [("train", "00000"), ("val", "00001"), ("test", "00002")] {
        let img = format!("{seq}/pylon_camera_node/frame000001-1.jpg");
        let lab = format!("{seq}/pylon_camera_node_label_id/frame000001-1.png");
        let base = root.join("Rellis-3D");
        std::fs::create_dir_all(base.join(&img).parent().unwrap()).unwrap();
        image::RgbImage::new(8, 5).save(base.join(&img)).unwrap();
        let ids: Vec<u8> = [0u8, 1, 3, 29, 7].iter().flat_map(|&v| [v; 8]).collect();
        atomic_write(&base.join(&lab), &encode_png_gray(8, 5, &ids).unwrap()).unwrap();
        std::fs::write(lists.join(format!("{split}.lst")), format!("{img} {lab}\n")).unwrap();
    }
}

fn config(body: &str) -> anyhow::Result<Config> {
    Config::from_toml(body, Path::new("test.toml"))
}

fn rows(ds: &memseg_data::SegDataset) -> Vec<u8> {
    let d = ds.load(0).unwrap();
    (0..5).map(|r| d.labels[r * 8]).collect()
}

#[test]
fn rellis_splits_follow_mapping_and_compat_option() {
    let dir = tempfile::tempdir().unwrap();
    rellis_tree(dir.path());
    let base = format!(
        "[data]\ndataset = \"rellis\"\nroot = \"{}\"\nunknown_ids_to_ignore = true\n[model]\nclasses = 19\n",
        dir.path().display()
    );
    let cfg = config(&base).unwrap();
    assert_eq!(palette_for(&cfg).unwrap().num_classes(), 19);
    let s = open_splits(&cfg).unwrap();
    assert_eq!(rows(&s.train), vec![IGNORE, 0, 1, IGNORE, 5]);
    assert_eq!(rows(s.val.as_ref().unwrap()), vec![IGNORE, 0, 1, IGNORE, 5]);
    // The official evaluation quirk: void scored as dirt in val and test, never in training.
    assert_eq!(rows(&s.test)[0], IGNORE);
    let compat = base.replace(
        "unknown_ids_to_ignore = true\n",
        "unknown_ids_to_ignore = true\nrellis_eval_void_as_dirt = true\n",
    );
    let s = open_splits(&config(&compat).unwrap()).unwrap();
    assert_eq!(rows(&s.train), vec![IGNORE, 0, 1, IGNORE, 5]);
    assert_eq!(rows(&s.test), vec![0, 0, 1, IGNORE, 5]);
    assert_eq!(rows(s.val.as_ref().unwrap()), vec![0, 0, 1, IGNORE, 5]);
    // The benchmark's table: void and dirt ignored, 29 is grass.
    let bench = base.replace("unknown_ids_to_ignore = true\n", "rellis_mapping = \"benchmark\"\n");
    let s = open_splits(&config(&bench).unwrap()).unwrap();
    assert_eq!(rows(&s.test), vec![IGNORE, IGNORE, 1, 1, 5]);
    // Without the option an id outside the table stops training, naming the file.
    let strict = base.replace("unknown_ids_to_ignore = true\n", "");
    let s = open_splits(&config(&strict).unwrap()).unwrap();
    let e = format!("{:#}", s.train.load(0).unwrap_err());
    assert!(e.contains("frame000001-1.png") && e.contains("id 29"), "{e}");
}

#[test]
fn rellis_with_only_a_root_gets_its_19_classes() {
    let cfg = Config::from_toml("[data]\ndataset = \"rellis\"\nroot = \"x\"\n", Path::new("t.toml")).unwrap();
    assert_eq!((cfg.model.classes, cfg.model.memory_items), (19, 19));
    let cfg = Config::from_toml(
        "[data]\ndataset = \"rellis\"\n[model]\nmemory_items = 20\n",
        Path::new("t.toml"),
    )
    .unwrap();
    assert_eq!((cfg.model.classes, cfg.model.memory_items), (19, 20));
}

#[test]
fn data_options_are_validated_by_name() {
    for (body, needle) in [
        (
            "[data]\ndataset = \"rellis\"\n[model]\nclasses = 24\n",
            "set model.classes = 19",
        ),
        (
            "[data]\ndataset = \"rellis\"\nrellis_mapping = \"ganav\"\n[model]\nclasses = 19\n",
            "data.rellis_mapping = 'ganav'",
        ),
        (
            "[data]\nrellis_mapping = \"benchmark\"\n",
            "applies to dataset = 'rellis' only",
        ),
        (
            "[data]\nrellis_eval_void_as_dirt = true\n",
            "applies to dataset = 'rellis' only",
        ),
        (
            "[data]\nclasses_file = \"c.toml\"\n",
            "applies to dataset = 'folder' only",
        ),
        ("[data]\nunknown_ids_to_ignore = true\n", "'rellis' or 'folder'"),
        (
            "[data]\ndataset = \"coco\"\n",
            "dataset 'coco': expected 'synthetic', 'rugd', 'rugd-list', 'rellis' or 'folder'",
        ),
        ("[data]\nrellis_maping = \"memseg\"\n", "did you mean `rellis_mapping`?"),
        (
            "[train.photometric]\ngamma = { prob = 2.0, range = [0.5, 1.5] }\n",
            "train.photometric.gamma.prob = 2",
        ),
        (
            "[train.photometric]\ncontrast = { prob = 0.5, range = [1.5, 0.5] }\n",
            "train.photometric.contrast.range",
        ),
        ("[train.photometric]\nhue = { prob = 0.5, range = [0, 1] }\n", "hue"),
    ] {
        let e = format!("{:#}", config(body).unwrap_err());
        assert!(e.contains(needle), "{body}: {e}");
    }
    let ok = config("[train.photometric]\ngamma = { prob = 0.5, range = [0.7, 1.5] }\n").unwrap();
    assert_eq!(ok.train.augment().photometric.gamma.prob, 0.5);
    assert_eq!(Config::default().train.augment().photometric, Default::default());
}

#[test]
fn folder_dataset_through_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("images")).unwrap();
    std::fs::create_dir_all(root.join("masks")).unwrap();
    std::fs::write(
        root.join("my-classes.toml"),
        "mask = \"ids\"\n[[classes]]\nname = \"a\"\nid = 10\n[[classes]]\nname = \"b\"\nid = 20\n",
    )
    .unwrap();
    for s in ["p", "q"] {
        image::RgbImage::new(4, 2)
            .save(root.join(format!("images/{s}.png")))
            .unwrap();
        atomic_write(
            &root.join(format!("masks/{s}.png")),
            &encode_png_gray(4, 2, &[10, 20, 255, 30, 10, 20, 10, 20]).unwrap(),
        )
        .unwrap();
    }
    std::fs::write(root.join("train.txt"), "p\n").unwrap();
    std::fs::write(root.join("test.txt"), "q\n").unwrap();
    let body = format!(
        "[data]\ndataset = \"folder\"\nroot = \"{}\"\nclasses_file = \"my-classes.toml\"\n[model]\nclasses = 2\n",
        root.display()
    );
    let s = open_splits(&config(&body).unwrap()).unwrap();
    assert!(s.val.is_none());
    let e = format!("{:#}", s.train.load(0).unwrap_err());
    assert!(e.contains("masks/p.png") && e.contains("id 30"), "{e}");
    let lenient = body.replace("[model]", "unknown_ids_to_ignore = true\n[model]");
    let s = open_splits(&config(&lenient).unwrap()).unwrap();
    assert_eq!(s.train.load(0).unwrap().labels, vec![0, 1, IGNORE, IGNORE, 0, 1, 0, 1]);
    let wrong = body.replace("classes = 2", "classes = 3");
    let e = format!("{:#}", open_splits(&config(&wrong).unwrap()).err().unwrap());
    assert!(e.contains("2 classes but model.classes = 3"), "{e}");
}
