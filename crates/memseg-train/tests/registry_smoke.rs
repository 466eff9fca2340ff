//! Every registered network trains, with and without memory: a few SGD steps on one fixed tiny
//! batch of synthetic frames lower its loss on that batch (dropout masks fixed by reseeding
//! before each measurement).

use burn::tensor::Device;
use memseg_data::loader::Batch;
use memseg_models::registry::all_names;
use memseg_nn::dist::Group;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{compute_loss, optimizer, train_step};

/// Two frames of the synthetic off-road generator, normalised as the trainer sees them.
fn batch(size: usize) -> Batch {
    let palette = memseg_data::Palette::rugd();
    let light = memseg_data::synth::Lighting {
        exposure: 1.0,
        gamma: 1.0,
        temperature: 0.0,
        shadow_prob: 0.0,
        shadow_strength: 1.0,
        bad_exposure_prob: 0.0,
    };
    let mut images = Vec::new();
    let mut labels = Vec::new();
    for seq in [3u64, 8] {
        let (img, ids) = memseg_data::synth::render_frame(&palette, seq, 0, 4, size, size, &light);
        // Keep 3 classes: the model under test is built for 3.
        let ids: Vec<u8> = ids.iter().map(|&l| if l == 255 { 255 } else { l % 3 }).collect();
        let ex = memseg_data::augment::Example::from_rgb(&img, ids);
        images.extend(memseg_data::augment::normalize_chw(&ex));
        labels.extend(ex.labels);
    }
    Batch {
        batch: 2,
        height: size,
        width: size,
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
            compute_loss(m, &cfg, &batch, None, &device, &Group::solo()).1.main
        };
        let _ = measure(&model); // materialise lazily initialised parameters first
        let before = measure(&model);
        let mut optim = optimizer(&cfg);
        for _ in 0..3 {
            model = train_step(model, &mut optim, &cfg, &batch, 0.01, None, &device, &Group::solo())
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
