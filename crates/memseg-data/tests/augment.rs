//! Geometric augmentation keeps image and label aligned and labels in the class set.

use memseg_data::augment::{
    AugmentConfig, Example, ImageResample, crop_padded, gaussian_blur5, hflip, resize_bilinear, rotate, scale,
    train_augment_with,
};
use rand::SeedableRng;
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
