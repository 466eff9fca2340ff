//! A folder dataset of one's own: `images/`, `masks/`, a class file, optional lists of stems.

use memseg_data::IGNORE;
use memseg_data::dataset::{LabelEncoding, SegDataset};
use memseg_data::folder::{ClassFile, hash_split, samples, scan};
use memseg_data::io::{atomic_write, encode_png_gray};
use std::path::Path;

const COLORS: &str = r#"
mask = "colors"
ignore_colors = [[0, 0, 0]]
[[classes]]
name = "road"
color = [128, 64, 128]
[[classes]]
name = "grass"
color = [0, 102, 0]
"#;

const IDS: &str = r#"
mask = "ids"
ignore_ids = [0]
[[classes]]
name = "road"
id = 7
[[classes]]
name = "grass"
id = 9
color = [0, 102, 0]
"#;

fn open(root: &Path, split: &str, cf: &ClassFile) -> SegDataset {
    SegDataset {
        root: root.to_path_buf(),
        samples: samples(root, split).unwrap().unwrap(),
        palette: cf.palette.clone(),
        encoding: cf.encoding.clone(),
    }
}

fn image(root: &Path, stem: &str, ext: &str) {
    let p = root.join("images").join(format!("{stem}.{ext}"));
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    image::RgbImage::from_pixel(6, 4, image::Rgb([50, 60, 70]))
        .save(p)
        .unwrap();
}

fn color_mask(root: &Path, stem: &str, px: [[u8; 3]; 3]) {
    let p = root.join("masks").join(format!("{stem}.png"));
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    image::RgbImage::from_fn(6, 4, |x, _| image::Rgb(px[(x / 2) as usize]))
        .save(p)
        .unwrap();
}

#[test]
fn class_files_for_colour_and_id_masks() {
    let c = ClassFile::parse(COLORS).unwrap();
    assert_eq!(c.encoding, LabelEncoding::Color);
    assert_eq!(c.palette.id_of([0, 102, 0]), Some(1));
    assert_eq!(c.palette.id_of([0, 0, 0]), Some(IGNORE));
    let i = ClassFile::parse(IDS).unwrap();
    let LabelEncoding::Remap(m) = &i.encoding else {
        panic!("id masks map through a table")
    };
    assert_eq!(
        (m.map(7), m.map(9), m.map(0), m.map(255), m.map(8)),
        (Some(0), Some(1), Some(IGNORE), Some(IGNORE), None)
    );
    assert_eq!(i.palette.classes[1].color, [0, 102, 0]);
    for (text, needle) in [
        ("mask = \"colors\"\n[[classes]]\nname = \"a\"\n", "has no color"),
        (
            "mask = \"rgb\"\n[[classes]]\nname = \"a\"\n",
            "expected \"colors\" or \"ids\"",
        ),
        (
            "mask = \"ids\"\n[[classes]]\nname = \"a\"\nid = 1\n[[classes]]\nname = \"b\"\nid = 1\n",
            "share the id 1",
        ),
        (
            "mask = \"ids\"\nignore_ids = [1]\n[[classes]]\nname = \"a\"\nid = 1\n",
            "also in ignore_ids",
        ),
        (
            "mask = \"ids\"\n[[classes]]\nname = \"a\"\ncolour = [1, 2, 3]\n",
            "colour",
        ),
        ("mask = \"ids\"\nclasses = []\n", "no [[classes]]"),
    ] {
        let e = ClassFile::parse(text).unwrap_err();
        assert!(e.contains(needle), "{text}: {e}");
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("classes.toml");
    std::fs::write(&p, "mask = 3\n").unwrap();
    let e = ClassFile::load(&p).unwrap_err().to_string();
    assert!(e.contains("classes.toml"), "{e}");
}

#[test]
fn lists_of_stems_define_the_split_and_masks_decode() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (road, grass, void) = ([128, 64, 128], [0, 102, 0], [0, 0, 0]);
    for s in ["a", "b", "c"] {
        image(root, s, if s == "b" { "jpg" } else { "png" });
        color_mask(root, s, [road, grass, void]);
    }
    std::fs::write(root.join("train.txt"), "a\nb\n").unwrap();
    std::fs::write(root.join("test.txt"), "# held out\nc\n").unwrap();
    let cf = ClassFile::parse(COLORS).unwrap();
    let train = open(root, "train", &cf);
    assert_eq!(train.len(), 2);
    assert!(train.samples[1].image.ends_with("images/b.jpg"));
    let d = train.load(1).unwrap();
    assert_eq!(&d.labels[..6], &[0, 0, 1, 1, IGNORE, IGNORE]);
    assert_eq!(open(root, "test", &cf).len(), 1);
    // No val list: no val split.
    assert!(samples(root, "val").unwrap().is_none());
    // A colour outside the class file is named with the file.
    color_mask(root, "a", [road, [1, 2, 3], void]);
    let e = format!("{:#}", train.load(0).unwrap_err());
    assert!(e.contains("masks/a.png") && e.contains("(1, 2, 3)"), "{e}");
}

#[test]
fn id_masks_and_their_unknown_values() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    image(root, "x", "png");
    atomic_write(
        &root.join("masks/x.png"),
        &encode_png_gray(6, 4, &[[7u8, 9, 0, 255, 7, 9]; 4].concat()).unwrap(),
    )
    .unwrap();
    std::fs::write(root.join("train.txt"), "x\n").unwrap();
    std::fs::write(root.join("test.txt"), "x\n").unwrap();
    let cf = ClassFile::parse(IDS).unwrap();
    let ds = open(root, "train", &cf);
    assert_eq!(&ds.load(0).unwrap().labels[..6], &[0, 1, IGNORE, IGNORE, 0, 1]);
    atomic_write(&root.join("masks/x.png"), &encode_png_gray(6, 4, &[8u8; 24]).unwrap()).unwrap();
    let e = format!("{:#}", ds.load(0).unwrap_err());
    assert!(
        e.contains("masks/x.png") && e.contains("id 8") && e.contains("24 pixels"),
        "{e}"
    );
}

#[test]
fn hash_split_and_listing_faults() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let stems: Vec<String> = (0..40).map(|i| format!("img{i:03}")).collect();
    for s in &stems {
        image(root, s, "png");
        color_mask(root, s, [[128, 64, 128]; 3]);
    }
    let mut total = 0;
    for split in ["train", "val", "test"] {
        let (s, faults) = scan(root, split).unwrap().unwrap();
        assert!(faults.is_empty(), "{faults:?}");
        for x in &s {
            assert_eq!(hash_split(&x.image.file_stem().unwrap().to_string_lossy()), split);
        }
        total += s.len();
    }
    assert_eq!(total, 40);
    let train = scan(root, "train").unwrap().unwrap().0.len();
    assert!((24..=38).contains(&train), "train holds {train} of 40");
    // Adding images never moves the others.
    let before = scan(root, "train").unwrap().unwrap().0;
    for i in 0..10 {
        image(root, &format!("new{i}"), "png");
        color_mask(root, &format!("new{i}"), [[128, 64, 128]; 3]);
    }
    let after = scan(root, "train").unwrap().unwrap().0;
    assert!(before.iter().all(|s| after.contains(s)) && after.len() > before.len());
    // Faults: an image without its mask, a JPEG mask, a mask without its image; all listed.
    let train_stems: Vec<&String> = stems.iter().filter(|s| hash_split(s) == "train").collect();
    std::fs::remove_file(root.join(format!("masks/{}.png", train_stems[0]))).unwrap();
    std::fs::remove_file(root.join(format!("masks/{}.png", train_stems[1]))).unwrap();
    image::RgbImage::new(6, 4)
        .save(root.join(format!("masks/{}.jpg", train_stems[1])))
        .unwrap();
    std::fs::remove_file(root.join(format!("images/{}.png", train_stems[2]))).unwrap();
    let (_, faults) = scan(root, "train").unwrap().unwrap();
    assert_eq!(faults.len(), 3, "{faults:?}");
    assert!(
        faults
            .iter()
            .any(|f| f.contains(train_stems[0].as_str()) && f.contains("has no mask"))
    );
    assert!(
        faults
            .iter()
            .any(|f| f.contains(".jpg") && f.contains("JPEG masks are lossy"))
    );
    assert!(
        faults
            .iter()
            .any(|f| f.contains(train_stems[2].as_str()) && f.contains("mask has no image"))
    );
    let e = samples(root, "train").unwrap_err().to_string();
    assert!(e.contains("and 2 more faults"), "{e}");
}
