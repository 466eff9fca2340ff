//! Every registered network trains, with and without memory: a few SGD steps on one fixed tiny
//! batch lower its loss on that batch (dropout masks fixed by reseeding before each measurement).

use burn::tensor::Device;
use memseg_data::loader::Batch;
use memseg_models::registry::all_names;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{compute_loss, optimizer, train_step};

fn batch(size: usize) -> Batch {
    let (b, h, w) = (2, size, size);
    // Two "classes" separated by a vertical edge with distinct colours, plus some ignore.
    let mut images = vec![0.0; b * 3 * h * w];
    let mut labels = vec![0u8; b * h * w];
    for i in 0..b {
        for y in 0..h {
            for x in 0..w {
                let class = if x + i * 4 < w / 2 { 0 } else { 1 };
                labels[(i * h + y) * w + x] = if (x + y) % 29 == 0 { 255 } else { class };
                for c in 0..3 {
                    let v = if class == 0 {
                        [1.0, -0.5, 0.2][c]
                    } else {
                        [-0.8, 0.6, -0.3][c]
                    };
                    images[((i * 3 + c) * h + y) * w + x] = v + 0.1 * ((x * 7 + y * 3 + c) as f32).sin();
                }
            }
        }
    }
    Batch {
        batch: b,
        height: h,
        width: w,
        images,
        labels,
        indices: vec![0, 1],
    }
}

#[test]
fn every_registered_network_learns_a_fixed_batch() {
    let device = Device::flex().autodiff();
    let mut failures = Vec::new();
    let only = std::env::var("MEMSEG_SMOKE_ONLY").ok();
    for name in all_names() {
        if only.as_ref().is_some_and(|o| !name.contains(o.as_str())) {
            continue;
        }
        let mut cfg = Config::default();
        cfg.model.name = name.clone();
        cfg.model.classes = 3;
        cfg.model.memory_items = 4;
        // HRNet's lowest branch is at stride 32: at 32 x 32 it would be one pixel, whose batch
        // norm over two near-identical images has a vanishing variance.
        let batch = batch(if name.starts_with("hrnet") { 64 } else { 32 });
        let mut model = build_model(&cfg, &device).unwrap();
        let measure = |m: &memseg_models::Segmentor| {
            device.seed(11);
            compute_loss(m, &cfg, &batch, None, &device).1[1]
        };
        let _ = measure(&model); // materialise lazily initialised parameters first
        let before = measure(&model);
        let mut optim = optimizer(&cfg);
        for _ in 0..3 {
            model = train_step(model, &mut optim, &cfg, &batch, 0.01, None, &device)
                .unwrap()
                .0;
        }
        let after = measure(&model);
        eprintln!("{name}: main loss {before:.4} -> {after:.4}");
        if after.partial_cmp(&before) != Some(std::cmp::Ordering::Less) {
            failures.push(format!("{name}: {before:.4} -> {after:.4}"));
        }
    }
    assert!(failures.is_empty(), "loss did not go down: {failures:?}");
}
