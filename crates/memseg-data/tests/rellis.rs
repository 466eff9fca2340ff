//! RELLIS-3D as shipped: `Rellis-3D/<seq>/pylon_camera_node{,_label_id}/`, `.lst` splits, and the
//! raw id -> train id tables.

use memseg_data::IGNORE;
use memseg_data::dataset::{LabelEncoding, SegDataset};
use memseg_data::io::{atomic_write, encode_png_gray};
use memseg_data::rellis::{self, RellisMapping, id_map, read_lst, samples, scan};
use std::path::Path;
use std::sync::Arc;

/// Raw ids of the test label: void, dirt, grass, rubble, and 29 / 32 (benchmark-only ids).
const RAW: [u8; 6] = [0, 1, 3, 34, 29, 32];

/// One frame per (sequence, frame number) with an 8 x 6 JPEG and a raw-id label whose rows hold
/// `ids` in turn. Returns the relative (image, label) paths.
fn frame(root: &Path, seq: &str, n: u32, ids: &[u8]) -> (String, String) {
    let stem = format!("frame{n:06}-1581624652_750");
    let img = format!("{seq}/{}/{stem}.jpg", rellis::IMAGE_DIR);
    let lab = format!("{seq}/{}/{stem}.png", rellis::LABEL_DIR);
    let base = root.join(rellis::DATA_DIR);
    std::fs::create_dir_all(base.join(&img).parent().unwrap()).unwrap();
    image::RgbImage::from_pixel(8, 6, image::Rgb([90, 120, 60]))
        .save(base.join(&img))
        .unwrap();
    let values: Vec<u8> = (0..48).map(|i| ids[(i / 8) % ids.len()]).collect();
    atomic_write(&base.join(&lab), &encode_png_gray(8, 6, &values).unwrap()).unwrap();
    (img, lab)
}

/// A tree with one frame per split and `Rellis_3D_list/{split}.lst` files.
fn tree(root: &Path, ids: &[u8]) {
    let lists = root.join(rellis::LIST_DIR);
    std::fs::create_dir_all(&lists).unwrap();
    for (split, seq, n) in [("train", "00000", 400), ("val", "00001", 1100), ("test", "00002", 3000)] {
        let (i, l) = frame(root, seq, n, ids);
        std::fs::write(lists.join(format!("{split}.lst")), format!("{i} {l}\n")).unwrap();
    }
}

fn dataset(root: &Path, split: &str, map: memseg_data::IdMap) -> SegDataset {
    SegDataset {
        root: root.to_path_buf(),
        samples: samples(root, split).unwrap(),
        palette: rellis::palette(RellisMapping::Memseg),
        encoding: LabelEncoding::Remap(Arc::new(map)),
    }
}

/// The train id of each row (rows cycle through `RAW`).
fn rows(ds: &SegDataset) -> Vec<u8> {
    let d = ds.load(0).unwrap();
    (0..6).map(|r| d.labels[r * 8]).collect()
}

#[test]
fn palette_has_the_19_classes_of_reference_table() {
    let p = rellis::palette(RellisMapping::Memseg);
    assert_eq!(p.num_classes(), 19);
    assert_eq!(p.classes[0].name, "dirt");
    assert_eq!(p.classes[14].color, [170, 170, 170]);
    assert_eq!(p.classes[18].name, "rubble");
    assert_eq!(p.id_of([0, 0, 0]), Some(IGNORE));
    assert_eq!(rellis::palette(RellisMapping::Benchmark).classes[0].name, "void-dirt");
}

#[test]
fn memseg_mapping_ignores_void_and_rejects_unknown_ids_naming_file_and_id() {
    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), &[0, 1, 3, 34]);
    let ds = dataset(
        dir.path(),
        "train",
        id_map(RellisMapping::Memseg, false, false).unwrap(),
    );
    assert!(
        ds.samples[0]
            .image
            .ends_with("Rellis-3D/00000/pylon_camera_node/frame000400-1581624652_750.jpg")
    );
    assert_eq!(rows(&ds), vec![IGNORE, 0, 1, 18, IGNORE, 0]);

    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), &RAW);
    let ds = dataset(dir.path(), "test", id_map(RellisMapping::Memseg, false, false).unwrap());
    let e = format!("{:#}", ds.load(0).unwrap_err());
    assert!(
        e.contains("frame003000-1581624652_750.png") && e.contains("id 29"),
        "{e}"
    );
    assert!(
        e.contains("'memseg'") && e.contains("8 pixels") && e.contains("x=0, y=4"),
        "{e}"
    );
    // The option maps what the table lacks to ignore.
    let ds = dataset(dir.path(), "test", id_map(RellisMapping::Memseg, false, true).unwrap());
    assert_eq!(rows(&ds), vec![IGNORE, 0, 1, 18, IGNORE, IGNORE]);
}

#[test]
fn compat_option_scores_void_as_dirt_and_benchmark_merges_void_and_dirt() {
    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), &RAW);
    let ds = dataset(dir.path(), "val", id_map(RellisMapping::Memseg, true, true).unwrap());
    assert_eq!(rows(&ds), vec![0, 0, 1, 18, IGNORE, IGNORE]);
    let ds = dataset(
        dir.path(),
        "val",
        id_map(RellisMapping::Benchmark, false, false).unwrap(),
    );
    assert_eq!(rows(&ds), vec![IGNORE, IGNORE, 1, 18, 1, 4]);
    let e = id_map(RellisMapping::Benchmark, true, false).unwrap_err().to_string();
    assert!(e.contains("'memseg'"), "{e}");
    // Every other raw id of the table keeps its MemSeg train id under both mappings.
    let (m, b) = (
        id_map(RellisMapping::Memseg, false, false).unwrap(),
        id_map(RellisMapping::Benchmark, false, false).unwrap(),
    );
    for (raw, tid, _, _) in rellis::CLASSES.iter().skip(1) {
        assert_eq!((m.map(*raw), b.map(*raw)), (Some(*tid), Some(*tid)), "raw {raw}");
    }
    assert_eq!(m.map(2), None);
}

#[test]
fn lst_lines_may_carry_the_rellis_folder_and_bad_lines_are_named() {
    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), &[3]);
    let list = dir.path().join("mine.lst");
    let (i, l) = frame(dir.path(), "00003", 5, &[3]);
    std::fs::write(&list, format!("Rellis-3D/{i} Rellis-3D/{l}\n")).unwrap();
    let s = read_lst(dir.path(), &list).unwrap();
    assert!(s[0].label.is_file(), "{}", s[0].label.display());
    std::fs::write(&list, format!("{i} {l}\n{i}\n")).unwrap();
    let e = read_lst(dir.path(), &list).unwrap_err().to_string();
    assert!(e.contains("mine.lst:2") && e.contains("expected 'image label'"), "{e}");
    // The root may also be the Rellis-3D folder itself, with the lists inside it.
    let inner = dir.path().join(rellis::DATA_DIR);
    std::fs::write(inner.join("train.lst"), format!("{i} {l}\n")).unwrap();
    assert!(samples(&inner, "train").unwrap()[0].image.is_file());
}

#[test]
fn without_lists_the_official_frame_ranges_split_and_faults_are_collected() {
    let dir = tempfile::tempdir().unwrap();
    for (seq, n) in [
        ("00000", 10),
        ("00000", 307),
        ("00000", 400),
        ("00000", 1800),
        ("00001", 1048),
    ] {
        frame(dir.path(), seq, n, &[3]);
    }
    let names = |split| -> Vec<String> {
        let (s, _) = scan(dir.path(), split).unwrap();
        s.iter()
            .map(|s| s.image.file_name().unwrap().to_string_lossy()[5..11].to_string())
            .collect()
    };
    // Frame 307 of 00000 lies between the official test and train ranges.
    assert_eq!(names("test"), vec!["000010"]);
    assert_eq!(names("val"), vec!["001800", "001048"]);
    let (train, faults) = scan(dir.path(), "train").unwrap();
    assert_eq!(train.len(), 1);
    // Sequences 00002..00004 are missing: each is a fault, all are reported.
    assert_eq!(faults.len(), 3, "{faults:?}");
    assert!(faults.iter().all(|f| f.contains("sequence folder missing")));
    let base = dir.path().join(rellis::DATA_DIR);
    std::fs::remove_file(base.join("00000/pylon_camera_node_label_id/frame000010-1581624652_750.png")).unwrap();
    let e = samples(dir.path(), "test").unwrap_err().to_string();
    assert!(
        e.contains("frame000010-1581624652_750.jpg") && e.contains("no label"),
        "{e}"
    );
}
