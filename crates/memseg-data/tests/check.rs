//! Checking a whole split: every fault collected, pixels counted, ENet weights.

use memseg_data::check::{check_split, class_weights_toml, enet_class_weights};
use memseg_data::dataset::{LabelEncoding, LabelValue, SegDataset};
use memseg_data::io::{atomic_write, encode_png_gray};
use memseg_data::rellis::{self, RellisMapping, id_map, scan};
use std::path::Path;
use std::sync::Arc;

/// `n` frames of 00000 (train range 308-1705) in the RELLIS layout, labels half grass (raw 3),
/// a quarter sky (7), a quarter void.
fn rellis_tree(root: &Path, n: u32) {
    let base = root.join(rellis::DATA_DIR).join("00000");
    for f in 0..n {
        let stem = format!("frame{:06}-1", 400 + f);
        let img = base.join(rellis::IMAGE_DIR).join(format!("{stem}.jpg"));
        std::fs::create_dir_all(img.parent().unwrap()).unwrap();
        image::RgbImage::new(8, 4).save(&img).unwrap();
        let ids: Vec<u8> = (0..32).map(|i| [3, 3, 7, 0][(i % 8) / 2]).collect();
        atomic_write(
            &base.join(rellis::LABEL_DIR).join(format!("{stem}.png")),
            &encode_png_gray(8, 4, &ids).unwrap(),
        )
        .unwrap();
    }
}

#[test]
fn every_fault_of_a_rellis_split_is_collected() {
    let dir = tempfile::tempdir().unwrap();
    rellis_tree(dir.path(), 6);
    let base = dir.path().join("Rellis-3D/00000");
    let label = |f: u32| base.join(format!("pylon_camera_node_label_id/frame{:06}-1.png", 400 + f));
    // A missing label, a size mismatch, an unknown id in two files, a corrupt image.
    std::fs::remove_file(label(0)).unwrap();
    atomic_write(&label(1), &encode_png_gray(8, 3, &[3; 24]).unwrap()).unwrap();
    for f in [2, 3] {
        let mut ids = vec![3u8; 32];
        ids[9] = 2;
        atomic_write(&label(f), &encode_png_gray(8, 4, &ids).unwrap()).unwrap();
    }
    std::fs::write(base.join("pylon_camera_node/frame000404-1.jpg"), b"\xff\xd8 not a jpeg").unwrap();
    let (samples, listing) = scan(dir.path(), "train").unwrap();
    assert_eq!(samples.len(), 5);
    let ds = SegDataset {
        root: dir.path().to_path_buf(),
        samples,
        palette: rellis::palette(RellisMapping::Memseg),
        encoding: LabelEncoding::Remap(Arc::new(id_map(RellisMapping::Memseg, false, false).unwrap())),
    };
    let r = check_split("train", &ds, listing);
    let all = r.all_faults(&ds.table_name());
    let has = |a: &str, b: &str| all.iter().any(|f| f.contains(a) && f.contains(b));
    assert!(has("frame000400-1.jpg", "frame has no label"), "{all:#?}");
    assert!(has("frame000401-1.png", "label is 8x3 but its image"), "{all:#?}");
    assert!(has("frame000404-1.jpg", "not a readable image"), "{all:#?}");
    assert!(
        has(
            "frame000402-1.png",
            "id 2 is not in the RELLIS-3D 'memseg' id mapping: 2 pixels in 2 files"
        ),
        "{all:#?}"
    );
    // The missing sequences 00002..00004 of the train range are faults as well.
    assert_eq!(all.len(), 4 + 3, "{all:#?}");
    assert_eq!(r.good_pairs, 1);
    assert_eq!(r.unknown[0].value, LabelValue::Id(2));
    assert_eq!(r.unknown[0].first_at, (1, 1));
    // Pixels are counted for every label that decoded (frames 1 to 5; the image of 4 is corrupt
    // but its label is fine), void as ignored, unknown ids in neither.
    let grass = 24 + 2 * 31 + 16 + 16;
    assert_eq!((r.pixels[1], r.pixels[5], r.ignored), (grass, 8 + 8, 8 + 8));
}

#[test]
fn enet_weights_follow_the_formula() {
    let w = enet_class_weights(&[750, 250, 0]);
    let expect = |p: f64| (1.0 / (1.02 + p).ln()) as f32;
    assert_eq!(w, vec![expect(0.75), expect(0.25), expect(0.0)]);
    assert!((w[2] - 50.498).abs() < 1e-2);
    assert_eq!(
        class_weights_toml(&w),
        format!("class_weights = [{:.4}, {:.4}, 50.4983]", w[0], w[1])
    );
}
