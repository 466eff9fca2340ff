//! For every registry entry, the runtime's logits equal the Burn forward pass in eval mode to
//! 1e-4 relative per tensor (weights from the shared formula, so BatchNorm statistics, biases,
//! gamma and the memory items are all non-trivial), and its fused resize + argmax gives the
//! argmax of those logits.

use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::formula::fill_by_formula;
use memseg_models::registry::all_names;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::agreement;
use memseg_nn::dist::Group;
use memseg_runtime::{FastModel, Feat};
use memseg_test_support::f64_values;

/// About 3x the worst measured: 3.4e-5 (HRNetV2-W48), on AVX-512 and on AVX2 alike.
const TOL: f64 = 1e-4;

fn input(n: usize, h: usize, w: usize) -> Vec<f32> {
    (0..n * 3 * h * w)
        .map(|i| (i as f32 * 0.11 + 0.3).sin() + 0.5 * (i as f32 * 0.07).cos())
        .collect()
}

fn check(name: &str, n: usize, h: usize, w: usize) -> f64 {
    let device = Device::flex();
    let (spec, _) = lookup(name).unwrap();
    let mut options = BuildOptions::new(5);
    options.memory_items = 6;
    let model = fill_by_formula(Segmentor::new(spec, &options, &device));
    let x = input(n, h, w);
    let burn_logits: Vec<f32> = model
        .forward(Tensor::<4>::from_data(
            TensorData::new(x.clone(), [n, 3, h, w]),
            &device,
        ))
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .unwrap();
    let fast = FastModel::compile(&model);
    let feat = Feat::from_nchw(n, 3, h, w, &x);
    let ours = fast.logits(&feat);
    let ours_nchw = ours.to_nchw();
    let reference: Vec<f64> = burn_logits.iter().map(|&v| v as f64).collect();
    let a = agreement(&ours_nchw, &reference);
    assert!(a.relative <= TOL, "{name}: logits differ from Burn's: {a:?}");
    // The fused argmax is the argmax of the logits (up to exact ties).
    let mask = fast.predict(&feat);
    let k = fast.classes;
    let agree = mask
        .iter()
        .enumerate()
        .filter(|&(p, &m)| {
            let px = &ours.data[p * k..(p + 1) * k];
            let best = px.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            px[m as usize] == best
        })
        .count();
    assert_eq!(agree, mask.len(), "{name}: fused argmax disagrees with the logits");
    a.relative
}

#[test]
fn every_registry_entry_matches_burn() {
    let mut worst = (0.0, String::new());
    for name in all_names() {
        let rel = check(&name, 1, 33, 45);
        eprintln!("{name}: relative difference {rel:.2e}");
        if rel > worst.0 {
            worst = (rel, name);
        }
    }
    eprintln!("largest: {:.2e} ({})", worst.0, worst.1);
}

/// At this size MobileNetV2's first four blocks have expanded maps above the runtime's fusing
/// threshold (6 MB), so they run fused (expand, depthwise and project in one pass per band of
/// rows), and the later ones as separate operators; both against Burn, in both variants (the
/// official one pads each block's input before the expand layer).
#[test]
fn mobilenetv2_fused_blocks_match_burn() {
    for name in [
        "mobilenetv2-os16-upsampling-mem",
        "mobilenetv2official-os16-upsampling-mem",
    ] {
        let rel = check(name, 1, 449, 451);
        eprintln!("{name} at 449x451: relative difference {rel:.2e}");
    }
}

#[test]
fn batches_of_two_match_burn() {
    check("resnet18-os8-deeplabv3-mem", 2, 40, 36);
    check("mobilenetv2-os16-upsampling-mem", 2, 40, 36);
}

/// The runtime's memory addressing (each encoder position's nearest item, what validation
/// counts) is Burn's: wherever the two pick different items, the picks' cosines tie to 1e-5.
#[test]
fn memory_addressing_matches_burn() {
    let device = Device::flex();
    for name in ["mobilenetv2-os16-upsampling-mem", "resnet18-os8-deeplabv3-mem"] {
        let (spec, _) = lookup(name).unwrap();
        let mut options = BuildOptions::new(5);
        options.memory_items = 6;
        let model = fill_by_formula(Segmentor::new(spec, &options, &device));
        let (n, h, w) = (1, 96, 128);
        let x = input(n, h, w);
        let tensor = Tensor::<4>::from_data(TensorData::new(x.clone(), [n, 3, h, w]), &device);
        let burn: Vec<i64> = model
            .addressing(tensor.clone())
            .unwrap()
            .into_data()
            .convert::<i64>()
            .try_to_vec::<i64>()
            .unwrap();
        let compiled = FastModel::compile(&model);
        let feat = Feat::from_nchw(n, 3, h, w, &x);
        let fast = compiled.memory_addressing(&feat).unwrap();
        // Logits and addressing from one encoder pass are the two separate calls' bit for bit.
        let (logits, addressing) = compiled.logits_and_addressing(&feat);
        assert_eq!(addressing.as_ref(), Some(&fast), "{name}: one-pass addressing");
        assert_eq!(logits.data, compiled.logits(&feat).data, "{name}: one-pass logits");
        assert_eq!(fast.len(), burn.len(), "{name}: positions");
        // Cosines in f64 from Burn's features, to judge any disagreement.
        let (_, features) = model.encoder.forward(tensor, &Group::solo());
        let [_, d, fh, fw] = features.dims();
        let f = f64_values(features);
        let items = f64_values(model.memory.as_ref().unwrap().items.val());
        let cosine = |p: usize, j: usize| -> f64 {
            let v: Vec<f64> = (0..d).map(|c| f[c * fh * fw + p]).collect();
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            v.iter()
                .zip(&items[j * d..(j + 1) * d])
                .map(|(a, b)| a * b)
                .sum::<f64>()
                / norm
        };
        let mut differ = 0;
        for (p, (&ours, &theirs)) in fast.iter().zip(&burn).enumerate() {
            if ours as i64 != theirs {
                differ += 1;
                let (a, b) = (cosine(p, ours as usize), cosine(p, theirs as usize));
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(b.abs()),
                    "{name}: position {p}: item {ours} ({a}) against {theirs} ({b})"
                );
            }
        }
        eprintln!(
            "{name}: {} positions, {differ} near-ties picked differently",
            fast.len()
        );
    }
}
