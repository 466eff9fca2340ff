//! Metrics against hand-computed values, both mIoU conventions, and the illumination shifts at
//! known points.

use memseg_train::shifts::ShiftKind;
use memseg_train::{ConfusionMatrix, MiouConvention};

#[test]
fn confusion_matrix_scores_by_hand() {
    // 4 classes; class 3 appears nowhere (neither ground truth nor prediction).
    // gt:   0 0 0 1 1 2 2 2 255
    // pred: 0 0 1 1 2 2 2 0 1
    let gt = [0, 0, 0, 1, 1, 2, 2, 2, 255];
    let pred = [0, 0, 1, 1, 2, 2, 2, 0, 1];
    let mut cm = ConfusionMatrix::new(4);
    cm.add(&gt, &pred);
    assert_eq!(cm.total(), 8, "the ignore pixel is not counted");
    // IoU: class 0: I=2, U=3+3-2=4 -> 0.5; class 1: I=1, U=2+2-1=3 -> 1/3; class 2: I=2, U=3+3-2=4 -> 0.5.
    let iou = cm.iou();
    assert!((iou[0].unwrap() - 0.5).abs() < 1e-12);
    assert!((iou[1].unwrap() - 1.0 / 3.0).abs() < 1e-12);
    assert!((iou[2].unwrap() - 0.5).abs() < 1e-12);
    assert_eq!(iou[3], None);
    let present = (0.5 + 1.0 / 3.0 + 0.5) / 3.0;
    assert!((cm.miou(MiouConvention::Present) - present).abs() < 1e-12);
    assert!((cm.miou(MiouConvention::Official) - present * 3.0 / 4.0).abs() < 1e-12);
    // Accuracy per class: 2/3, 1/2, 2/3; overall 5/8.
    assert!((cm.macc(MiouConvention::Present) - (2.0 / 3.0 + 0.5 + 2.0 / 3.0) / 3.0).abs() < 1e-12);
    assert!((cm.aacc() - 5.0 / 8.0).abs() < 1e-12);
    // RELLIS-3D conventions: ground-truth class 0 is ignored (its 3 pixels go), row 0 scores 0.
    // Left: gt 1 1 2 2 2 / pred 1 2 2 2 0 -> class 1: I=1, U=2+1-1=2 -> 0.5; class 2: I=2,
    // U=3+3-2=4 -> 0.5; class 3 absent -> 0.
    assert!((cm.miou(MiouConvention::Rellis19) - (0.5 + 0.5) / 4.0).abs() < 1e-12);
    assert!((cm.miou(MiouConvention::Rellis18) - (0.5 + 0.5) / 3.0).abs() < 1e-12);
}

#[test]
fn shifts_are_exact_at_neutral_and_known_points() {
    for kind in ShiftKind::ALL {
        for v in [0.0, 0.2, 0.5, 1.0] {
            for c in 0..3 {
                assert_eq!(kind.apply_value(v, c, kind.neutral()), v, "{kind:?} neutral");
            }
        }
        let mut img = image::RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 50, y as u8 * 60, 200]));
        let before = img.clone();
        kind.apply(&mut img, kind.neutral());
        assert_eq!(img, before);
    }
    assert!((ShiftKind::Gamma.apply_value(0.5, 0, 2.0) - 0.25).abs() < 1e-7);
    assert!((ShiftKind::Brightness.apply_value(0.4, 1, 1.5) - 0.6).abs() < 1e-7);
    assert_eq!(ShiftKind::Brightness.apply_value(0.8, 1, 2.0), 1.0, "clipped");
    assert!((ShiftKind::Contrast.apply_value(0.75, 2, 2.0) - 1.0).abs() < 1e-7);
    assert!((ShiftKind::Temperature.apply_value(0.5, 0, 0.2) - 0.6).abs() < 1e-7);
    assert!((ShiftKind::Temperature.apply_value(0.5, 2, 0.2) - 0.4).abs() < 1e-7);
    assert_eq!(ShiftKind::Temperature.apply_value(0.5, 1, 0.2), 0.5);
}
