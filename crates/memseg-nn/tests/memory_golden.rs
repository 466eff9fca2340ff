//! The memory module against the PyTorch reference of tools/reference/memory_golden.py, for both
//! variants and both paths (fused on Flex, Burn's operations): outputs, written items, both losses
//! and the gradients with respect to the features and gamma. Regenerate the fixture with the
//! command in that script's docstring.

use burn::tensor::{Device, Tensor, TensorData};
use memseg_nn::compare::assert_close;
use memseg_nn::dist::Group;
use memseg_nn::memory::{Memory, MemoryOptions};
use memseg_test_support::{floats, parse_fixture};
use serde_json::Value;

const TOL: f64 = 1e-5;
/// The gamma gradient is one sum of b·d·h·w products (16,384 for d512) that largely cancel (it is
/// -0.0205 there), so f32 summation order moves it relative to its small value: on an AVX2-only
/// CPU (other reduction kernels in Burn's Flex than on AVX-512) it is 5.3e-5 off, 1.1e-6
/// absolute, which is f32 rounding of such a sum. Every other tensor keeps TOL.
const GAMMA_GRAD_TOL: f64 = 1e-4;

fn fixture() -> Value {
    let text = include_str!("fixtures/memory_golden.json");
    parse_fixture(text, "memory_golden.json")
}

fn features(b: usize, d: usize, h: usize, w: usize, scale: f64) -> Vec<f32> {
    (0..b * d * h * w)
        .map(|i| {
            let i = i as f64;
            (scale * (0.37 * i + 0.5).sin() + 0.25 * (1.3 * i).cos()) as f32
        })
        .collect()
}

fn items0(k: usize, d: usize, device: &Device) -> Tensor<2> {
    let raw: Vec<f32> = (0..k * d)
        .map(|i| (0.5 + 0.5 * (0.71 * i as f64 + 1.0).sin()) as f32)
        .collect();
    memseg_nn::memory::l2_normalize(Tensor::<2>::from_data(TensorData::new(raw, [k, d]), device), 1)
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn check(case: &str, variant: &str) {
    let fx = fixture();
    let c = &fx[format!("{case}/{variant}")];
    let dim = |k: &str| c[k].as_u64().unwrap() as usize;
    let (b, d, h, w, k) = (dim("b"), dim("d"), dim("h"), dim("w"), dim("k"));
    let scale = c["scale"].as_f64().unwrap();
    let device = Device::flex().autodiff();
    let options = MemoryOptions::from_variant(variant).unwrap();
    let mut memory = Memory::new(k, d, options, 0, &device);
    memory.set_items(items0(k, d, &device));

    // On Flex in f32 `forward_train` runs the fused read and losses; the composed one is Burn's
    // operations (other backends and dtypes).
    for composed in [false, true] {
        check_path(c, case, variant, &memory, composed, (b, d, h, w, scale), &device);
    }
}

fn check_path(
    c: &Value,
    case: &str,
    variant: &str,
    memory: &Memory,
    composed: bool,
    (b, d, h, w, scale): (usize, usize, usize, usize, f64),
    device: &Device,
) {
    let f = Tensor::<4>::from_data(TensorData::new(features(b, d, h, w, scale), [b, d, h, w]), device).require_grad();
    let out = if composed {
        memory.forward_train_composed(f.clone(), &Group::solo())
    } else {
        memory.forward_train(f.clone(), &Group::solo())
    };
    let n = b * d * h * w;
    let lw: Vec<f32> = (0..n).map(|i| (0.13 * i as f64).cos() as f32).collect();
    let lw = Tensor::<4>::from_data(TensorData::new(lw, [b, d, h, w]), device);
    let total = (out.features.clone() * lw).sum() + out.triplet.clone() + out.compact.clone();
    let grads = total.backward();

    let path = if composed { "composed" } else { "fused" };
    let tag = |t: &str| format!("{case}/{variant}/{path}/{t}");
    assert_close(&tag("output"), &to_vec(out.features), &floats(&c["output"]), TOL);
    assert_close(
        &tag("triplet"),
        &to_vec(out.triplet),
        &[c["triplet"].as_f64().unwrap()],
        TOL,
    );
    assert_close(
        &tag("compact"),
        &to_vec(out.compact),
        &[c["compact"].as_f64().unwrap()],
        TOL,
    );
    assert_close(&tag("new_items"), &to_vec(out.new_items), &floats(&c["new_items"]), TOL);
    let gf = f.grad(&grads).expect("feature gradient");
    assert_close(&tag("grad_features"), &to_vec(gf), &floats(&c["grad_features"]), TOL);
    let gg = memory.gamma.val().grad(&grads).expect("gamma gradient");
    assert_close(
        &tag("grad_gamma"),
        &to_vec(gg),
        &floats(&c["grad_gamma"]),
        GAMMA_GRAD_TOL,
    );
}

#[test]
fn official_small_batch_of_two() {
    check("small_b2", "official");
}

#[test]
fn paper_small_batch_of_two() {
    check("small_b2", "paper");
}

#[test]
fn official_d512_k24() {
    check("d512_k24", "official");
}

#[test]
fn paper_d512_k24() {
    check("d512_k24", "paper");
}

#[test]
fn official_with_unassigned_items() {
    let fx = fixture();
    assert!(fx["unassigned/official"]["assigned_items"].as_u64().unwrap() < 24);
    check("unassigned", "official");
}

#[test]
fn paper_with_unassigned_items() {
    check("unassigned", "paper");
}

#[test]
fn eval_read_leaves_items_alone_and_matches_training_output() {
    let device = Device::flex();
    let memory = Memory::new(6, 8, MemoryOptions::official(), 3, &device);
    let before = to_vec(memory.items.val());
    let f = Tensor::<4>::from_data(TensorData::new(features(2, 8, 3, 3, 1.0), [2, 8, 3, 3]), &device);
    let read = to_vec(memory.read(f.clone()));
    let train = memory.forward_train(f, &Group::solo());
    assert_eq!(to_vec(memory.items.val()), before);
    let train: Vec<f64> = to_vec(train.features).into_iter().map(f64::from).collect();
    assert_close("eval read vs training read", &read, &train, 1e-6);
}

#[test]
fn item_init_is_seeded_unit_norm_and_positive() {
    let device = Device::flex();
    let a = to_vec(memseg_nn::memory::init_items(4, 16, 7, &device));
    let b = to_vec(memseg_nn::memory::init_items(4, 16, 7, &device));
    let c = to_vec(memseg_nn::memory::init_items(4, 16, 8, &device));
    assert_eq!(a, b);
    assert_ne!(a, c);
    for row in a.chunks(16) {
        let norm: f32 = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
        assert!(row.iter().all(|&x| x >= 0.0));
    }
}
