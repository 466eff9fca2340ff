//! The synthetic generator writes a valid RUGD-layout tree; the RUGD loader reads it back, and
//! rejects planted faults with errors that name the file.

use memseg_data::dataset::{LabelEncoding, SegDataset, colors_to_ids};
use memseg_data::palette::{IGNORE, Palette};
use memseg_data::synth::{COLORMAP_FILE, SynthConfig, generate};
use std::path::Path;

fn small() -> SynthConfig {
    SynthConfig {
        seed: 5,
        width: 64,
        height: 48,
        train_sequences: 2,
        val_sequences: 1,
        test_sequences: 3,
        frames_per_sequence: 3,
    }
}

fn load_split(root: &Path, split: &str) -> SegDataset {
    SegDataset::from_list(
        root,
        &root.join("list").join(format!("{split}.txt")),
        Palette::rugd(),
        LabelEncoding::Color,
    )
    .unwrap()
}

#[test]
fn generates_rugd_layout_deterministically() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let summary = generate(a.path(), &small()).unwrap();
    generate(b.path(), &small()).unwrap();
    assert_eq!(summary.sequences.len(), 6);
    let train = load_split(a.path(), "train");
    assert_eq!(train.len(), 6);
    assert_eq!(load_split(a.path(), "test").len(), 9);
    for i in 0..train.len() {
        let x = train.load(i).unwrap();
        let y = load_split(b.path(), "train").load(i).unwrap();
        assert_eq!(x.image, y.image, "same seed, same frame");
        assert_eq!(x.labels, y.labels);
        assert!(x.labels.iter().all(|&l| (l as usize) < 24));
    }
    let other = tempfile::tempdir().unwrap();
    generate(other.path(), &SynthConfig { seed: 6, ..small() }).unwrap();
    assert_ne!(
        load_split(other.path(), "train").load(0).unwrap().image,
        train.load(0).unwrap().image
    );
    let cmap = std::fs::read_to_string(a.path().join(COLORMAP_FILE)).unwrap();
    let parsed = Palette::from_rugd_colormap(&cmap).unwrap();
    assert_eq!(parsed.classes, Palette::rugd().classes);
}

#[test]
fn scenes_hold_the_offroad_classes_and_textures() {
    let dir = tempfile::tempdir().unwrap();
    generate(
        dir.path(),
        &SynthConfig {
            train_sequences: 6,
            frames_per_sequence: 2,
            ..small()
        },
    )
    .unwrap();
    let ds = load_split(dir.path(), "train");
    let p = Palette::rugd();
    let mut seen = [0usize; 24];
    let mut flat_classes = 0;
    for i in 0..ds.len() {
        let d = ds.load(i).unwrap();
        for (j, &l) in d.labels.iter().enumerate() {
            seen[l as usize] += 1;
            let _ = j;
        }
        // Textured: within a class the pixel values vary.
        let sky = p.index_of("grass").unwrap();
        let vals: Vec<u8> = d
            .labels
            .iter()
            .zip(d.image.pixels())
            .filter(|(l, _)| **l == sky)
            .map(|(_, px)| px.0[1])
            .collect();
        if vals.len() > 20 && vals.iter().min() == vals.iter().max() {
            flat_classes += 1;
        }
    }
    for name in ["sky", "tree", "grass", "bush", "rock"] {
        assert!(seen[p.index_of(name).unwrap() as usize] > 0, "{name} never drawn");
    }
    assert!(seen[p.index_of("dirt").unwrap() as usize] + seen[p.index_of("gravel").unwrap() as usize] > 0);
    assert_eq!(flat_classes, 0);
}

#[test]
fn held_out_sequences_are_lit_beyond_training() {
    let dir = tempfile::tempdir().unwrap();
    let s = generate(dir.path(), &small()).unwrap();
    let train: Vec<_> = s.sequences.iter().filter(|q| q.split == "train").collect();
    let (lo, hi) = train.iter().fold((f32::MAX, f32::MIN), |(lo, hi), q| {
        (lo.min(q.lighting.exposure), hi.max(q.lighting.exposure))
    });
    let test: Vec<_> = s.sequences.iter().filter(|q| q.split == "test").collect();
    assert!(test.iter().any(|q| q.lighting.exposure < lo * 0.7));
    assert!(test.iter().any(|q| q.lighting.exposure > hi * 1.3));
}

#[test]
fn unknown_colour_names_file_colour_and_position() {
    let dir = tempfile::tempdir().unwrap();
    let mut img = image::RgbImage::from_pixel(4, 3, image::Rgb([0, 102, 0]));
    img.put_pixel(2, 1, image::Rgb([1, 2, 3]));
    let path = dir.path().join("bad.png");
    let err = colors_to_ids(&path, &img, &Palette::rugd()).unwrap_err().to_string();
    assert!(
        err.contains("bad.png") && err.contains("(1, 2, 3)") && err.contains("x=2, y=1"),
        "{err}"
    );
    img.put_pixel(2, 1, image::Rgb([0, 0, 0]));
    let ids = colors_to_ids(&path, &img, &Palette::rugd()).unwrap();
    assert_eq!(ids[6], IGNORE);
    assert_eq!(ids[0], 2);
}

#[test]
fn size_mismatch_missing_and_corrupt_files_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    memseg_data::io::write_png_rgb(&root.join("a.png"), &image::RgbImage::new(8, 6)).unwrap();
    memseg_data::io::write_png_rgb(&root.join("a_lbl.png"), &image::RgbImage::new(8, 5)).unwrap();
    std::fs::write(root.join("corrupt.png"), b"not a png").unwrap();
    std::fs::write(
        root.join("list.txt"),
        "a.png a_lbl.png\nmissing.png a_lbl.png\ncorrupt.png a_lbl.png\n",
    )
    .unwrap();
    let ds = SegDataset::from_list(root, &root.join("list.txt"), Palette::rugd(), LabelEncoding::Color).unwrap();
    let e0 = ds.load(0).unwrap_err().to_string();
    assert!(
        e0.contains("a_lbl.png") && e0.contains("8x5") && e0.contains("8x6"),
        "{e0}"
    );
    let e1 = format!("{:#}", ds.load(1).unwrap_err());
    assert!(e1.contains("missing.png"), "{e1}");
    let e2 = ds.load(2).unwrap_err().to_string();
    assert!(
        e2.contains("corrupt.png") && e2.contains("not a readable image"),
        "{e2}"
    );
    std::fs::write(root.join("bad_list.txt"), "only_one_field.png\n").unwrap();
    let e3 = SegDataset::from_list(root, &root.join("bad_list.txt"), Palette::rugd(), LabelEncoding::Color)
        .unwrap_err()
        .to_string();
    assert!(e3.contains("bad_list.txt:1"), "{e3}");
}
