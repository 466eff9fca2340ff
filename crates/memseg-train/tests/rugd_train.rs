//! `dataset = "rugd"` with only a root path trains on the standard sequence split.

use memseg_data::palette::Palette;
use memseg_data::rugd::{TEST, TRAIN, VAL};
use memseg_data::synth::{FRAMES_DIR, LABELS_DIR};
use memseg_train::{Config, trainer};

#[test]
fn trains_from_a_bare_rugd_root() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("RUGD");
    let p = Palette::rugd();
    for (k, seq) in TRAIN.iter().chain(&VAL).chain(&TEST).enumerate() {
        let name = format!("{seq}_00000.png");
        let (fd, ld) = (root.join(FRAMES_DIR).join(seq), root.join(LABELS_DIR).join(seq));
        std::fs::create_dir_all(&fd).unwrap();
        std::fs::create_dir_all(&ld).unwrap();
        let img = image::RgbImage::from_fn(40, 32, |x, y| {
            image::Rgb([(x * 6) as u8, (y * 7) as u8, (k * 10) as u8])
        });
        img.save(fd.join(&name)).unwrap();
        let lab = image::RgbImage::from_fn(40, 32, |_, y| image::Rgb(p.color_of(if y < 12 { 6 } else { 2 })));
        lab.save(ld.join(&name)).unwrap();
    }
    let mut cfg = Config::default();
    cfg.data.dataset = memseg_data::DatasetKind::Rugd;
    cfg.data.root = root;
    cfg.model.name = "mobilenetv2-os16-upsampling".into();
    cfg.train.epochs = 1;
    cfg.train.batch_size = 4;
    cfg.train.crop = [32, 32];
    let r = trainer::train(&cfg, &dir.path().join("run"), &Default::default()).unwrap();
    assert_eq!(r.iterations, 3, "12 training sequences of one frame, batch 4");
}
