//! One training step follows the recipe: the memory items become the written items, gamma moves
//! only when it is trained, the backbone moves at the base rate and the heads at 10x.

use burn::tensor::{Device, Tensor};
use memseg_data::loader::Batch;
use memseg_models::Segmentor;
use memseg_models::heads::Decoder;
use memseg_models::segmentor::Encoder;
use memseg_nn::dist::Group;
use memseg_test_support::f32_values as values;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{compute_loss, optimizer, train_step};

/// Burn's Flex backend draws parameters and dropout masks from one global generator; tests that
/// reseed it must not interleave.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn batch() -> Batch {
    let (b, h, w) = (2, 32, 32);
    let images = (0..b * 3 * h * w).map(|i| ((i as f32) * 0.37).sin()).collect();
    let labels = (0..b * h * w)
        .map(|i| if i % 17 == 0 { 255 } else { ((i / 40) % 5) as u8 })
        .collect();
    Batch {
        batch: b,
        height: h,
        width: w,
        images,
        labels,
        indices: vec![0, 1],
    }
}

fn config(train_gamma: bool) -> Config {
    let mut cfg = Config::default();
    cfg.model.name = "resnet18-os16-upsampling-mem".into();
    cfg.model.classes = 5;
    cfg.model.memory_items = 5;
    cfg.model.train_gamma = train_gamma;
    cfg
}

fn stem(m: &Segmentor) -> Tensor<4> {
    match &m.encoder {
        Encoder::ResNet(e) => e.stem[0].conv.weight.val(),
        _ => unreachable!(),
    }
}

fn classifier(m: &Segmentor) -> Tensor<4> {
    match &m.decoder {
        Decoder::Upsampling(c) => c.classifier.weight.val(),
        _ => unreachable!(),
    }
}

#[test]
fn gamma_moves_only_when_trained() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    for train_gamma in [false, true] {
        let device = Device::flex().autodiff();
        let cfg = config(train_gamma);
        let model = build_model(&cfg, &device).unwrap();
        let before = values(model.memory.as_ref().unwrap().gamma.val())[0];
        assert!((before - 0.1).abs() < 1e-7);
        let (model, _) = train_step(
            model,
            &mut optimizer(&cfg),
            &cfg,
            &batch(),
            0.01,
            None,
            &device,
            &Group::solo(),
        )
        .unwrap();
        let after = values(model.memory.as_ref().unwrap().gamma.val())[0];
        assert_eq!(
            before != after,
            train_gamma,
            "gamma {before} -> {after} with train_gamma = {train_gamma}"
        );
    }
}

#[test]
fn step_installs_written_items_and_applies_ten_times_the_rate_to_heads() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex().autodiff();
    let mut cfg = config(false);
    cfg.train.weight_decay = 0.0;
    let lr = 0.01;
    let model = build_model(&cfg, &device).unwrap();
    // Parameters initialise lazily from the same generator as dropout: materialise them first,
    // then give the probe and the step the same dropout masks.
    let _ = compute_loss(&model, &cfg, &batch(), None, &device, &Group::solo());
    device.seed(7);
    let (loss, _, expected_items) = compute_loss(&model, &cfg, &batch(), None, &device, &Group::solo());
    let grads = loss.backward();
    let g_stem = values(stem(&model).grad(&grads).unwrap());
    let g_cls = values(classifier(&model).grad(&grads).unwrap());
    let (w_stem, w_cls) = (values(stem(&model)), values(classifier(&model)));
    device.seed(7);
    let (model, parts) = train_step(
        model,
        &mut optimizer(&cfg),
        &cfg,
        &batch(),
        lr,
        None,
        &device,
        &Group::solo(),
    )
    .unwrap();
    assert!(parts.all_finite());
    let items = values(model.memory.as_ref().unwrap().items.val());
    let expected = values(expected_items.unwrap());
    let rel = memseg_nn::compare::agreement(&items, &expected.iter().map(|&v| v as f64).collect::<Vec<_>>());
    assert!(
        rel.relative < 1e-6,
        "installed items differ from the written ones: {rel:?}"
    );
    // First SGD step (momentum buffer = gradient): w1 - w0 = -lr_group * g.
    let check = |name: &str, w0: &[f32], w1: Vec<f32>, g: &[f32], group_lr: f64| {
        let delta: Vec<f32> = w1.iter().zip(w0).map(|(a, b)| a - b).collect();
        let want: Vec<f64> = g.iter().map(|&v| -group_lr * v as f64).collect();
        let a = memseg_nn::compare::assert_close(name, &delta, &want, 1e-3);
        assert!(a.max_abs > 0.0);
    };
    check("backbone stem", &w_stem, values(stem(&model)), &g_stem, lr);
    check(
        "head classifier",
        &w_cls,
        values(classifier(&model)),
        &g_cls,
        lr * cfg.train.head_lr_mult,
    );
}
