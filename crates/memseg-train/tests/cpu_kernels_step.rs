//! memseg's CPU training kernels (convolution, fused batch norm + activation, bilinear resize,
//! masked cross entropy, the memory's read and losses)
//! against Burn's own operations, over whole f32 training steps of the two benchmark networks
//! with memory, from the same weights and batch: the losses, and per tensor the weight changes
//! (so the gradients and momentum buffers), memory items and batch norm statistics.
//!
//! The kernels change only the order of f32 sums, but a network of ReLUs turns some rounding
//! differences into different decisions: an activation within rounding of 0 passes its gradient
//! on one path and not on the other, which moves that channel's sums by one element's share
//! (measured: one of the 256 channels of MobileNetV2's decoder batch norm differing by 10% after
//! one step, the others by 1e-4 or less). At this test's size (4 x 4 features, batch 2) such a
//! difference grows chaotically over further steps, so each path is compared one step at a time
//! from the same state: the first step from the built weights (no momentum yet), and a second
//! step after a first taken on Burn's path by both (momentum buffers in play). Bounds: the median
//! over tensors (what rounding alone does) and the worst tensor (what a few flips do); a wrong
//! gradient, off by a factor or a sign, exceeds both by orders of magnitude. The switch between
//! the two paths is process-wide, so this file holds a single test.

use burn::tensor::Device;
use memseg_models::Segmentor;
use memseg_nn::compare::agreement_f64 as agreement;
use memseg_nn::dist::Group;
use memseg_train::Config;
use memseg_train::checkpoint::build_model;
use memseg_train::trainer::{optimizer, train_step};
use std::collections::BTreeMap;

mod common;
use common::{batch, snapshot};

/// Relative bounds: a step's loss parts; the median over tensors of the weight changes, and the
/// worst tensor. Measured on an AVX2 machine (median / worst): MobileNetV2 3.0e-3 / 8.7e-3 at
/// step 1 and 7.0e-4 / 1.5e-2 at step 2; ResNet18-DeepLabv3 2.7e-5 / 3.2e-2 and 6.1e-6 / 5.0e-4
/// (the worst always a batch norm's beta or gamma); losses within 4e-7. Another CPU rounds
/// differently and flips other decisions, hence the margin on the worst tensor.
const LOSS_TOL: f64 = 1e-5;
const MEDIAN_CHANGE_TOL: f64 = 1e-2;
const WORST_CHANGE_TOL: f64 = 1e-1;

/// Training steps from `model`, the i-th on memseg's kernels if `kernels[i]`: each step's loss
/// parts and the parameters after the last.
fn steps(model: Segmentor, cfg: &Config, kernels: &[bool]) -> (Vec<[f64; 5]>, BTreeMap<String, Vec<f64>>) {
    let device = Device::flex().autodiff();
    let mut optim = optimizer(cfg);
    let mut model = Some(model);
    let mut losses = Vec::new();
    for &on in kernels {
        memseg_nn::set_cpu_kernels(on);
        let (m, parts) = train_step(
            model.take().unwrap(),
            &mut optim,
            cfg,
            &batch(),
            0.01,
            None,
            &device,
            &Group::solo(),
        )
        .unwrap();
        losses.push(parts.to_array());
        model = Some(m);
    }
    memseg_nn::set_cpu_kernels(true);
    (losses, snapshot(model.as_ref().unwrap()))
}

/// The median and the worst (name, relative, max abs) difference of the two runs' parameter
/// changes from `before`, over the tensors that moved beyond f32 rounding of their values.
fn compare_changes(
    before: &BTreeMap<String, Vec<f64>>,
    ours: &BTreeMap<String, Vec<f64>>,
    burn: &BTreeMap<String, Vec<f64>>,
) -> (usize, f64, (String, f64, f64)) {
    let mut relative = Vec::new();
    let mut worst = (String::new(), 0.0, 0.0);
    for (key, start) in before {
        let change = |after: &BTreeMap<String, Vec<f64>>| -> Vec<f64> {
            after[key].iter().zip(start).map(|(a, b)| a - b).collect()
        };
        let (ck, cb) = (change(ours), change(burn));
        // A running mean of features that are 0, a bias no gradient reaches: changes at the
        // rounding of the values themselves carry no signal.
        let scale = 1.0 + start.iter().map(|v| v.abs()).fold(0.0, f64::max);
        if cb.iter().chain(&ck).all(|v| v.abs() <= 1e-6 * scale) {
            continue;
        }
        let a = agreement(&ck, &cb);
        relative.push(a.relative);
        if a.relative > worst.1 {
            worst = (key.clone(), a.relative, a.max_abs);
        }
    }
    relative.sort_by(f64::total_cmp);
    (relative.len(), relative[relative.len() / 2], worst)
}

#[test]
fn kernels_and_burns_operations_train_alike() {
    for name in ["mobilenetv2-os16-upsampling-mem", "resnet18-os16-deeplabv3-mem"] {
        let mut cfg = Config::default();
        cfg.model.name = name.into();
        cfg.model.classes = 5;
        cfg.model.memory_items = 5;
        // Two builds from one seed, not a clone: clones share batch norm's running statistics,
        // so one run's step would leak into the other's start.
        let build = || {
            let device = Device::flex().autodiff();
            device.seed(1);
            let mut model = build_model(&cfg, &device).unwrap();
            // Dropout off: the two runs would draw different masks.
            model.set_dropout(0.0);
            model
        };
        let first = build();
        let before = snapshot(&first);
        assert!(
            before == snapshot(&build()),
            "{name}: one seed built two different models"
        );
        assert!(
            before.keys().any(|k| k.contains("items")),
            "{name}: the memory items are compared"
        );
        // Step 1 on each path; then step 2 on each path after a step 1 on Burn's.
        for (what, ours, burns) in [
            ("step 1", vec![true], vec![false]),
            ("step 2", vec![false, true], vec![false, false]),
        ] {
            let (loss_k, after_k) = steps(build(), &cfg, &ours);
            let (loss_b, after_b) = steps(build(), &cfg, &burns);
            let (k, b) = (loss_k.last().unwrap(), loss_b.last().unwrap());
            let a = agreement(k, b);
            println!("{name} {what}: losses {k:?} (kernels) {b:?} (Burn): {a:?}");
            assert!(a.relative <= LOSS_TOL, "{name} {what}: losses differ: {a:?}");
            let (compared, median, worst) = compare_changes(&before, &after_k, &after_b);
            println!(
                "{name} {what}: {compared} tensors moved; median relative difference {median:.2e}, worst {} {:.2e} (max abs {:.2e})",
                worst.0, worst.1, worst.2
            );
            assert!(compared > 20, "{name} {what}: only {compared} tensors moved");
            assert!(
                median <= MEDIAN_CHANGE_TOL,
                "{name} {what}: weight changes differ, median {median:.2e}"
            );
            assert!(
                worst.1 <= WORST_CHANGE_TOL,
                "{name} {what}: {} changed differently: {:.2e} (max abs {:.2e})",
                worst.0,
                worst.1,
                worst.2
            );
        }
    }
}
