//! The RUGD distribution layout: sequence folders split by the standard (or GA-Nav's) lists.

use memseg_data::palette::Palette;
use memseg_data::rugd::{RugdSplit, TEST, TRAIN, VAL, samples};
use memseg_data::synth::{FRAMES_DIR, LABELS_DIR};
use std::path::Path;

/// A RUGD tree with `frames` frames in every one of the 18 sequences.
fn tree(root: &Path, frames: usize) {
    let grass = Palette::rugd().color_of(2);
    for seq in TRAIN.iter().chain(&VAL).chain(&TEST) {
        for f in 0..frames {
            let name = format!("{seq}_{:05}.png", f * 5);
            let fd = root.join(FRAMES_DIR).join(seq);
            let ld = root.join(LABELS_DIR).join(seq);
            std::fs::create_dir_all(&fd).unwrap();
            std::fs::create_dir_all(&ld).unwrap();
            image::RgbImage::from_pixel(8, 6, image::Rgb([10, 200, 30]))
                .save(fd.join(&name))
                .unwrap();
            image::RgbImage::from_pixel(8, 6, image::Rgb(grass))
                .save(ld.join(&name))
                .unwrap();
        }
    }
}

#[test]
fn standard_and_ganav_splits_by_sequence() {
    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), 2);
    let train = samples(dir.path(), "train", RugdSplit::Standard).unwrap();
    assert_eq!(train.len(), 24);
    assert!(train[0].image.to_string_lossy().contains("park-2_00000.png"));
    assert!(train[0].label.starts_with(dir.path().join(LABELS_DIR)));
    let val = samples(dir.path(), "val", RugdSplit::Standard).unwrap();
    let test = samples(dir.path(), "test", RugdSplit::Standard).unwrap();
    assert_eq!((val.len(), test.len()), (4, 8));
    assert!(
        val.iter()
            .all(|s| s.image.to_string_lossy().contains("park-8") || s.image.to_string_lossy().contains("trail-5"))
    );
    // GA-Nav swaps val and test.
    assert_eq!(samples(dir.path(), "val", RugdSplit::GaNav).unwrap(), test);
    assert_eq!(samples(dir.path(), "test", RugdSplit::GaNav).unwrap(), val);
}

#[test]
fn missing_sequence_or_label_is_named() {
    let dir = tempfile::tempdir().unwrap();
    tree(dir.path(), 1);
    std::fs::remove_file(dir.path().join(LABELS_DIR).join("creek/creek_00000.png")).unwrap();
    let e = samples(dir.path(), "test", RugdSplit::Standard)
        .unwrap_err()
        .to_string();
    assert!(e.contains("creek_00000.png") && e.contains("no label"), "{e}");
    std::fs::remove_dir_all(dir.path().join(FRAMES_DIR).join("village")).unwrap();
    let e = format!("{:#}", samples(dir.path(), "train", RugdSplit::Standard).unwrap_err());
    assert!(e.contains("village") && e.contains("sequence folder"), "{e}");
}
