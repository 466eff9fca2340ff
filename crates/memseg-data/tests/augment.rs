//! Geometric augmentation keeps image and label aligned and labels in the class set.

use memseg_data::augment::{
    AugmentConfig, Example, ImageResample, crop_padded, gaussian_blur5, hflip, resize_bilinear, rotate, scale,
    train_augment, train_augment_with,
};
use memseg_data::photometric::{Jitter, PhotometricConfig, ShiftKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An image whose pixels encode their own coordinates, and a label equal to a coordinate code.
fn coded(w: usize, h: usize) -> Example {
    let mut pixels = Vec::new();
    let mut labels = Vec::new();
    for y in 0..h {
        for x in 0..w {
            pixels.extend([x as f32, y as f32, 7.0]);
            labels.push(((x * 7 + y * 3) % 24) as u8);
        }
    }
    Example {
        width: w,
        height: h,
        pixels,
        labels,
    }
}

#[test]
fn flip_and_crop_keep_alignment() {
    let ex = coded(13, 9);
    let f = hflip(&ex);
    for y in 0..9 {
        for x in 0..13 {
            let i = y * 13 + x;
            assert_eq!(f.pixels[i * 3] as usize, 12 - x);
            assert_eq!(f.labels[i], ex.labels[y * 13 + 12 - x]);
        }
    }
    let c = crop_padded(&ex, 16, 16, 0, 0);
    for i in 0..256 {
        if c.labels[i] == 255 {
            continue;
        }
        let (x, y) = (c.pixels[i * 3] as usize, c.pixels[i * 3 + 1] as usize);
        assert_eq!(c.labels[i], ex.labels[y * 13 + x]);
    }
}

#[test]
fn random_pipeline_keeps_labels_on_their_pixels() {
    // With the image resampled nearest, every output pixel carries the coordinates of its source
    // pixel, and its label must be that source pixel's label: scale, rotation, flip and crop stay aligned.
    let ex = coded(40, 30);
    let cfg = AugmentConfig {
        scale_min: 0.5,
        scale_max: 2.0,
        rotate_max_deg: 10.0,
        rotate_prob: 0.5,
        blur_prob: 0.5,
        flip_prob: 0.5,
        crop: [24, 36],
        ..Default::default()
    };
    let mut checked = 0;
    for seed in 0..50 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let out = train_augment_with(&ex, &cfg, &mut rng, ImageResample::Nearest);
        assert_eq!((out.width, out.height), (36, 24));
        for i in 0..out.labels.len() {
            let l = out.labels[i];
            assert!(l < 24 || l == 255);
            if l == 255 {
                continue; // padding
            }
            let (x, y) = (out.pixels[i * 3] as usize, out.pixels[i * 3 + 1] as usize);
            assert_eq!(l, ex.labels[y * 40 + x], "seed {seed}, pixel {i}");
            checked += 1;
        }
    }
    assert!(checked > 10_000);
    let s = scale(&ex, 2.0);
    for y in 0..60 {
        for x in 0..80 {
            assert_eq!(s.labels[y * 80 + x], ex.labels[(y / 2) * 40 + x / 2]);
        }
    }
}

#[test]
fn bilinear_resize_reference_values() {
    // 2x2 -> 4x4 with half-pixel centres (cv2.resize INTER_LINEAR): first row 0, 0.25, 0.75, 1.
    let src: Vec<f32> = [0.0, 1.0, 2.0, 3.0].iter().flat_map(|&v| [v, v, v]).collect();
    let out = resize_bilinear(&src, 2, 2, 4, 4);
    let row0: Vec<f32> = (0..4).map(|x| out[x * 3]).collect();
    assert_eq!(row0, vec![0.0, 0.25, 0.75, 1.0]);
    let col0: Vec<f32> = (0..4).map(|y| out[y * 4 * 3]).collect();
    assert_eq!(col0, vec![0.0, 0.5, 1.5, 2.0]);
}

#[test]
fn rotation_keeps_alignment_and_pads_with_ignore() {
    let ex = coded(31, 23);
    assert_eq!(rotate(&ex, 0.0, ImageResample::Nearest), ex);
    for deg in [-10.0f32, -3.5, 7.0, 10.0] {
        let r = rotate(&ex, deg, ImageResample::Nearest);
        let mut padded = 0;
        for i in 0..r.labels.len() {
            if r.labels[i] == 255 {
                padded += 1;
                continue;
            }
            let (x, y) = (r.pixels[i * 3] as usize, r.pixels[i * 3 + 1] as usize);
            assert_eq!(r.labels[i], ex.labels[y * 31 + x], "{deg} degrees, pixel {i}");
        }
        assert!(padded > 0, "corners rotate out of the frame");
    }
    // Positive angles turn counter-clockwise (OpenCV), about (w/2, h/2): at 90 degrees the
    // output's top middle shows the input's right middle.
    let sq = coded(9, 9);
    let r = rotate(&sq, 90.0, ImageResample::Nearest);
    let i = 9 + 4;
    assert_eq!((r.pixels[i * 3], r.pixels[i * 3 + 1]), (8.0, 4.0));
}

#[test]
fn blur_matches_opencv_5x5() {
    // A single bright pixel spreads as the outer product of [1 4 6 4 1] / 16.
    let mut ex = Example {
        width: 9,
        height: 9,
        pixels: vec![0.0; 243],
        labels: vec![1; 81],
    };
    for c in 0..3 {
        ex.pixels[(4 * 9 + 4) * 3 + c] = 256.0;
    }
    let b = gaussian_blur5(&ex);
    let k = [1.0, 4.0, 6.0, 4.0, 1.0];
    for dy in 0..5 {
        for dx in 0..5 {
            let v = b.pixels[((2 + dy) * 9 + 2 + dx) * 3];
            assert!((v - k[dy] * k[dx]).abs() < 1e-4, "({dx},{dy}): {v}");
        }
    }
    assert_eq!(b.labels, ex.labels);
    // Reflect-101 border: a constant image stays constant.
    let flat = Example {
        width: 4,
        height: 3,
        pixels: vec![7.0; 36],
        labels: vec![0; 12],
    };
    assert!(gaussian_blur5(&flat).pixels.iter().all(|&v| (v - 7.0).abs() < 1e-5));
}

/// Every photometric step always on, strengths over their whole ranges.
fn photometric_on() -> PhotometricConfig {
    let on = |lo, hi| Jitter {
        prob: 1.0,
        range: [lo, hi],
    };
    PhotometricConfig {
        gamma: on(0.4, 2.5),
        brightness: on(0.35, 2.2),
        contrast: on(0.3, 2.0),
        temperature: on(-0.3, 0.3),
    }
}

/// A textured 8-bit image and a label of 5 classes with some ignore.
fn textured(w: u32, h: u32) -> (image::RgbImage, Vec<u8>) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 37 + y * 11) as u8, (x * 5 + y * 53) as u8, (x * y + 17) as u8])
    });
    let labels = (0..w * h)
        .map(|i| if i % 13 == 0 { 255 } else { (i % 5) as u8 })
        .collect();
    (img, labels)
}

#[test]
fn labels_stay_in_the_class_set_under_the_full_pipeline_with_photometric() {
    // Random sizes, class counts, crops and pipelines: every output label is a class or 255,
    // every pixel on the 0-255 scale.
    let mut meta = ChaCha8Rng::seed_from_u64(77);
    let mut photometric = photometric_on();
    for j in [
        &mut photometric.gamma,
        &mut photometric.brightness,
        &mut photometric.contrast,
        &mut photometric.temperature,
    ] {
        j.prob = 0.7;
    }
    for case in 0..60 {
        let (w, h) = (meta.random_range(3..70u32), meta.random_range(3..70u32));
        let k = meta.random_range(1..30u8);
        let (img, _) = textured(w, h);
        let labels: Vec<u8> = (0..w * h)
            .map(|_| {
                if meta.random::<f32>() < 0.1 {
                    255
                } else {
                    meta.random_range(0..k)
                }
            })
            .collect();
        let ex = Example::from_rgb(&img, labels);
        let cfg = AugmentConfig {
            crop: [meta.random_range(8..64), meta.random_range(8..64)],
            photometric: photometric.clone(),
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(case);
        let out = train_augment(&ex, &cfg, &mut rng);
        assert_eq!([out.height, out.width], cfg.crop);
        assert!(out.labels.iter().all(|&l| l < k || l == 255), "case {case}");
        assert!(out.pixels.iter().all(|&v| (0.0..=255.0).contains(&v)), "case {case}");
    }
}

#[test]
fn photometric_leaves_labels_alone_and_matches_the_robustness_shift() {
    let (img, labels) = textured(20, 16);
    let ex = Example::from_rgb(&img, labels.clone());
    // No geometry: scale 1, no rotation, blur or flip, crop = image.
    let still = AugmentConfig {
        scale_min: 1.0,
        scale_max: 1.0,
        rotate_prob: 0.0,
        blur_prob: 0.0,
        flip_prob: 0.0,
        crop: [16, 20],
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    assert_eq!(train_augment(&ex, &still, &mut rng), ex);
    for kind in ShiftKind::ALL {
        for s in kind.default_strengths() {
            let mut p = PhotometricConfig::default();
            let j = Jitter {
                prob: 1.0,
                range: [s, s],
            };
            match kind {
                ShiftKind::Gamma => p.gamma = j,
                ShiftKind::Brightness => p.brightness = j,
                ShiftKind::Contrast => p.contrast = j,
                ShiftKind::Temperature => p.temperature = j,
            }
            let cfg = AugmentConfig {
                photometric: p,
                ..still.clone()
            };
            let out = train_augment(&ex, &cfg, &mut ChaCha8Rng::seed_from_u64(5));
            assert_eq!(out.labels, labels, "{kind:?} {s}");
            let mut shifted = img.clone();
            kind.apply(&mut shifted, s);
            for (a, b) in out.pixels.iter().zip(shifted.as_raw()) {
                assert!((a - *b as f32).abs() <= 0.5 + 1e-3, "{kind:?} {s}: {a} vs {b}");
            }
            if s != kind.neutral() {
                assert!(out.pixels != ex.pixels, "{kind:?} {s} changes the image");
            }
        }
    }
}

#[test]
fn photometric_off_draws_nothing_and_bad_ranges_are_named() {
    let (img, labels) = textured(30, 30);
    let ex = Example::from_rgb(&img, labels);
    let cfg = AugmentConfig {
        crop: [16, 16],
        ..Default::default()
    };
    // The generator's state after the pipeline: disabled photometric steps (whatever their
    // ranges) draw nothing, an enabled one does.
    let next_draw = |cfg: &AugmentConfig| {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let out = train_augment(&ex, cfg, &mut rng);
        (out, rng.random::<u64>())
    };
    let mut off = cfg.clone();
    off.photometric.gamma.range = [0.1, 3.0];
    off.photometric.temperature.range = [-0.9, 0.9];
    assert_eq!(next_draw(&cfg), next_draw(&off));
    let mut on = cfg.clone();
    on.photometric.contrast.prob = 1.0;
    let (a, da) = next_draw(&cfg);
    let (b, db) = next_draw(&on);
    assert_eq!(a.labels, b.labels);
    assert!(da != db && a.pixels != b.pixels);
    let mut p = photometric_on();
    p.validate("train.photometric").unwrap();
    p.gamma.range = [2.0, 1.0];
    assert!(
        p.validate("train.photometric")
            .unwrap_err()
            .contains("train.photometric.gamma.range")
    );
    let mut p = photometric_on();
    p.temperature.prob = 1.5;
    assert!(p.validate("x").unwrap_err().contains("x.temperature.prob = 1.5"));
    let mut p = photometric_on();
    p.gamma.range = [0.0, 1.0];
    assert!(p.validate("x").unwrap_err().contains("> 0"));
}
