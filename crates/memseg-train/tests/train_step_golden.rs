//! Two full training steps of MobileNetV2 + Upsampling + memory (official variant) against
//! PyTorch (tools/reference/train_step_golden.py, float64): the four losses, every parameter's
//! gradient, weight change (w1 - w0) and momentum buffer, the written items after each step, and
//! the BN running statistics after the second, per tensor to 1e-5 relative. Weights come from
//! the shared formula; dropout is off (masks cannot be shared across frameworks). Tensors above
//! the fixture's `full_limit` elements are compared through a 32-row random-sign sketch computed
//! the same way on both sides (the relative difference of sketches estimates the relative L2
//! difference of the tensors).

use burn::module::ParamId;
use burn::optim::GradientsParams;
use burn::tensor::{Device, FloatDType, Tensor, TensorData};
use memseg_data::loader::Batch;
use memseg_models::formula::{fill_by_formula, tensor_ids};
use memseg_models::heads::Decoder;
use memseg_nn::compare::agreement_f64;
use memseg_nn::dist::Group;
use memseg_test_support::{floats, parse_fixture};
use memseg_train::Config;
use memseg_train::checkpoint::{build_model, pack_tensors};
use memseg_train::schedule::poly_lr;
use memseg_train::step::{apply_gradients, gradients, optimizer};
use serde_json::Value;
use std::collections::BTreeMap;

const TOL: f64 = 1e-5;

fn fixture() -> Value {
    parse_fixture(
        include_str!("fixtures/train_step_golden.json"),
        "train_step_golden.json",
    )
}

fn fnv1a(s: &str) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in s.bytes() {
        h ^= b as u32;
        h = h.wrapping_mul(0x0100_0193);
    }
    h
}

/// The script's `sketch`: 32 rows of hashed signs, each row's dot product over sqrt(32).
fn sketch(name: &str, x: &[f64], rows: usize) -> Vec<f64> {
    let base = (fnv1a(name) & 0xFFFF) as u64;
    (0..rows as u64)
        .map(|r| {
            let mut total = 0.0;
            for (i, v) in x.iter().enumerate() {
                let mut h = (i as u64 * 40503 + (r + 1) * 9973 + base) & 0xFFFF_FFFF;
                h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFF_FFFF;
                h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFF_FFFF;
                h ^= h >> 16;
                total += if h & 1 == 1 { *v } else { -*v };
            }
            total / (rows as f64).sqrt()
        })
        .collect()
}

/// `ours` against a reference entry (full or sketched): (||ours - ref||, ||ref||), both
/// estimated through the sketch for sketched entries.
fn compare(name: &str, ours: &[f64], reference: &Value, rows: usize) -> (f64, f64) {
    let (a, b) = match reference.get("full") {
        Some(full) => (ours.to_vec(), floats(full)),
        None => (sketch(name, ours, rows), floats(&reference["sketch"])),
    };
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    (diff, b.iter().map(|y| y * y).sum::<f64>().sqrt())
}

/// The exact norm of a reference entry.
fn norm_of(reference: &Value) -> f64 {
    match reference.get("full") {
        Some(full) => floats(full).iter().map(|y| y * y).sum::<f64>().sqrt(),
        None => reference["norm"].as_f64().unwrap(),
    }
}

fn l2(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn values_of(grads: &[&GradientsParams], id: ParamId, rank: usize) -> Option<Vec<f64>> {
    fn get<const D: usize>(g: &[&GradientsParams], id: ParamId) -> Option<Vec<f64>> {
        g.iter()
            .find_map(|g| g.get::<D>(id))
            .map(|t| t.into_data().convert::<f64>().try_to_vec::<f64>().unwrap())
    }
    match rank {
        1 => get::<1>(grads, id),
        2 => get::<2>(grads, id),
        4 => get::<4>(grads, id),
        _ => unreachable!(),
    }
}

/// Every float tensor of the model by canonical name.
fn weights(model: &memseg_models::Segmentor) -> BTreeMap<String, Vec<f64>> {
    // valid() folds the last BN running-statistics update in (Burn keeps it pending per thread).
    let pack = pack_tensors(
        burn::module::Module::into_record(burn::module::Module::valid(model))
            .into_bytes()
            .unwrap()
            .to_vec(),
    )
    .unwrap();
    let by_id: BTreeMap<u64, Vec<f64>> = pack.into_iter().filter_map(|(_, id, v)| Some((id?, v))).collect();
    tensor_ids(model)
        .into_iter()
        .map(|(n, id, _)| (n, by_id[&id.val()].clone()))
        .collect()
}

#[test]
fn two_steps_match_pytorch() {
    let fx = fixture();
    // Both sides in float64: the step's arithmetic is compared, not float32 rounding (this
    // binary holds only this test, so the Flex device's default dtype is ours to set).
    let mut flex = Device::flex();
    flex.configure(FloatDType::F64).expect("float64 on the Flex device");
    let device = flex.autodiff();
    let mut cfg = Config::default();
    cfg.model.name = format!("{}-mem", fx["model"].as_str().unwrap());
    cfg.model.classes = fx["classes"].as_u64().unwrap() as usize;
    cfg.model.memory_items = fx["items"].as_u64().unwrap() as usize;
    cfg.train.base_lr = fx["base_lr"].as_f64().unwrap();
    let total = fx["total_iterations"].as_u64().unwrap() as usize;
    let rows = fx["sketch_rows"].as_u64().unwrap() as usize;
    let mut model = fill_by_formula(build_model(&cfg, &device).unwrap());
    if let Decoder::Upsampling(c) = &mut model.decoder {
        c.dropout.prob = 0.0;
    }
    model.aux.as_mut().unwrap().dropout.prob = 0.0;
    let (k, d) = (cfg.model.memory_items, 320);
    let items0 = floats(&fx["initial_items"]);
    model
        .memory
        .as_mut()
        .unwrap()
        .set_items(Tensor::from_data(TensorData::new(items0, [k, d]), &device));
    let gamma_of = |m: &memseg_models::Segmentor| {
        m.memory
            .as_ref()
            .unwrap()
            .gamma
            .val()
            .into_data()
            .convert::<f64>()
            .try_to_vec::<f64>()
            .unwrap()[0]
    };
    let gamma = gamma_of(&model);
    assert!((gamma - fx["gamma"].as_f64().unwrap()).abs() < 1e-7);

    // The parameter sets agree one to one (memory items and gamma are not torch parameters).
    let ids: Vec<(String, ParamId, Vec<usize>)> = tensor_ids(&model)
        .into_iter()
        .filter(|(n, _, _)| !n.starts_with("memory."))
        .collect();
    let theirs: BTreeMap<String, Vec<usize>> = fx["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let shape = e[1]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            (e[0].as_str().unwrap().to_string(), shape)
        })
        .collect();
    let ours: BTreeMap<String, Vec<usize>> = ids.iter().map(|(n, _, s)| (n.clone(), s.clone())).collect();
    assert_eq!(ours, theirs, "tensor names and shapes differ from the PyTorch model");
    let params = &fx["steps"][0]["tensors"];

    let mut optim = optimizer(&cfg);
    let (b, h, w) = (2, 48, 64);
    let mut worst: BTreeMap<&str, (f64, String)> = BTreeMap::new();
    let mut failures = Vec::new();
    let mut note = |what: &'static str, name: &str, rel: f64| {
        if rel.is_nan() || rel > TOL {
            failures.push(format!("{what} of {name}: relative difference {rel:.3e} > {TOL:e}"));
        }
        let e = worst.entry(what).or_insert((0.0, String::new()));
        if rel >= e.0 {
            *e = (rel, name.to_string());
        }
    };
    for (step, reference) in fx["steps"].as_array().unwrap().iter().enumerate() {
        let n = b * 3 * h * w;
        let images: Vec<f32> = (0..n)
            .map(|i| {
                let i = i as f64;
                ((0.11 * i + 0.3 + step as f64).sin() + 0.5 * (0.07 * i).cos()) as f32
            })
            .collect();
        let labels: Vec<u8> = (0..b * h * w)
            .map(|j| {
                if j % 13 == 0 {
                    255
                } else {
                    ((j / 7 + 3 * step) % 5) as u8
                }
            })
            .collect();
        let batch = Batch {
            batch: b,
            height: h,
            width: w,
            images,
            labels,
            indices: vec![0, 1],
        };
        let lr = poly_lr(cfg.train.base_lr, step, total, cfg.train.poly_power);
        assert!(
            (lr - reference["lr"].as_f64().unwrap()).abs() < 1e-12,
            "poly LR of step {step}"
        );
        let w0 = weights(&model);
        let grads = gradients(&model, &cfg, &batch, None, &device, &Group::solo()).unwrap();
        for (i, key) in ["loss", "main", "aux", "triplet", "compact"].iter().enumerate() {
            let want = reference[*key].as_f64().unwrap();
            note("losses", key, (grads.parts.to_array()[i] - want).abs() / want.abs());
        }
        // Some gradients are exactly zero in exact arithmetic (a BN bias whose output only feeds
        // another training-mode BN): relative to 1e-9 of the whole gradient's norm there.
        let total: f64 = params
            .as_object()
            .unwrap()
            .values()
            .map(|t| norm_of(&t["grad"]).powi(2))
            .sum::<f64>()
            .sqrt();
        for (name, id, shape) in ids.iter().filter(|(n, _, _)| !params[n].is_null()) {
            let g = values_of(&[&grads.backbone, &grads.heads], *id, shape.len())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let r = &reference["tensors"][name]["grad"];
            let (diff, norm) = compare(&format!("{name}/grad"), &g, r, rows);
            note("gradients", name, diff / norm.max(1e-9 * total));
            let exact = norm_of(r);
            note("gradient norms", name, (l2(&g) - exact).abs() / exact.max(1e-9 * total));
        }
        model = apply_gradients(model, &mut optim, &cfg, grads, lr);
        let w1 = weights(&model);
        let momentum: BTreeMap<u64, Vec<f64>> = pack_tensors(optim.sgd.into_bytes().unwrap().to_vec())
            .unwrap()
            .into_iter()
            .filter(|(n, _, _)| n.contains(".momentum."))
            .map(|(_, id, v)| (id.unwrap(), v))
            .collect();
        for (name, id, _) in &ids {
            if params[name].is_null() {
                continue;
            }
            let delta: Vec<f64> = w1[name].iter().zip(&w0[name]).map(|(a, b)| a - b).collect();
            let r = &reference["tensors"][name];
            let (diff, norm) = compare(&format!("{name}/delta"), &delta, &r["delta"], rows);
            note("weight changes", name, diff / norm);
            let m = momentum
                .get(&id.val())
                .unwrap_or_else(|| panic!("no momentum buffer for {name}"));
            let (diff, norm) = compare(&format!("{name}/momentum"), m, &r["momentum"], rows);
            note("momentum buffers", name, diff / norm);
        }
        let items = model
            .memory
            .as_ref()
            .unwrap()
            .items
            .val()
            .into_data()
            .convert::<f64>()
            .try_to_vec::<f64>()
            .unwrap();
        note(
            "items",
            "memory.items",
            agreement_f64(&items, &floats(&reference["items"])).relative,
        );
    }
    // Gamma is in no optimiser group (the official configs): it has not moved.
    let g1 = gamma_of(&model);
    assert_eq!(g1, gamma, "gamma moved although train_gamma = false");
    // BN statistics after both steps (the reference converted to Burn's biased variance).
    let w = weights(&model);
    for (name, r) in fx["running"].as_object().unwrap() {
        let (diff, norm) = compare(name, &w[name], r, rows);
        note("BN running stats", name, diff / norm);
    }
    for (what, (rel, name)) in &worst {
        eprintln!("{what}: largest relative difference {rel:.2e} ({name})");
    }
    assert!(
        failures.is_empty(),
        "{} tensors differ:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
