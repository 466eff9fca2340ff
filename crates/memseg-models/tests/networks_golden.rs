//! Encoders and decoders against PyTorch models written after the official code
//! (tools/reference/networks_golden.py), with weights both sides derive from a formula of each
//! tensor's name: the tensor names must match one to one (zero missing, zero unused), then the
//! encoder's features, its aux-head input, the decoder's logits and the upsampled logits agree
//! per tensor to 1e-5 relative.

use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::formula::{fill_by_formula, tensor_names};
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::assert_close;
use memseg_nn::dist::Group;
use memseg_test_support::{f32_values as values, floats, parse_fixture};
use serde_json::Value;
use std::collections::BTreeMap;

const TOL: f64 = 1e-5;

fn fixture() -> Value {
    parse_fixture(include_str!("fixtures/networks_golden.json"), "networks_golden.json")
}

fn check(name: &str) {
    let fx = fixture();
    let m = &fx["models"][name];
    let dims: Vec<usize> = fx["input"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let classes = fx["classes"].as_u64().unwrap() as usize;
    let device = Device::flex();
    let (spec, _) = lookup(name).unwrap();
    let model = fill_by_formula(Segmentor::new(spec, &BuildOptions::new(classes), &device));

    let ours: BTreeMap<String, Vec<usize>> = tensor_names(&model).into_iter().collect();
    let theirs: BTreeMap<String, Vec<usize>> = m["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e[0].as_str().unwrap().to_string(),
                e[1].as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap() as usize)
                    .collect(),
            )
        })
        .collect();
    let missing: Vec<_> = theirs.keys().filter(|k| !ours.contains_key(*k)).collect();
    let unused: Vec<_> = ours.keys().filter(|k| !theirs.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && unused.is_empty(),
        "{name}: missing {missing:?}, unused {unused:?}"
    );
    for (k, shape) in &theirs {
        assert_eq!(&ours[k], shape, "{name}: shape of {k}");
    }

    let n: usize = dims.iter().product();
    let x: Vec<f32> = (0..n)
        .map(|i| ((0.11 * i as f64 + 0.3).sin() + 0.5 * (0.07 * i as f64).cos()) as f32)
        .collect();
    let x = Tensor::<4>::from_data(TensorData::new(x, [dims[0], dims[1], dims[2], dims[3]]), &device);
    let (aux_in, features) = model.encoder.forward(x.clone(), &Group::solo());
    assert_close(
        &format!("{name}/features"),
        &values(features.clone()),
        &floats(&m["features"]),
        TOL,
    );
    assert_close(
        &format!("{name}/aux_input"),
        &values(aux_in),
        &floats(&m["aux_input"]),
        TOL,
    );
    let d = model.decoder.forward(features, &Group::solo());
    assert_close(&format!("{name}/decoder"), &values(d), &floats(&m["decoder"]), TOL);
    assert_close(
        &format!("{name}/logits"),
        &values(model.forward(x)),
        &floats(&m["logits"]),
        TOL,
    );
}

#[test]
fn resnet18_os16_upsampling() {
    check("resnet18-os16-upsampling");
}

#[test]
fn resnet18_os8_deeplabv3() {
    check("resnet18-os8-deeplabv3");
}

#[test]
fn resnet18_os16_deeplabv3() {
    check("resnet18-os16-deeplabv3");
}

#[test]
fn resnet18_os16_pspnet() {
    check("resnet18-os16-pspnet");
}

#[test]
fn resnet18_os16_danet() {
    check("resnet18-os16-danet");
}

#[test]
fn resnet50_deep_stem_os8_deeplabv3() {
    check("resnet50-os8-deeplabv3");
}

#[test]
fn resnet50_torchvision_stem_os16_pspnet() {
    check("resnet50tv-os16-pspnet");
}

#[test]
fn mobilenetv2_os16_upsampling() {
    check("mobilenetv2-os16-upsampling");
}

#[test]
fn mobilenetv2_os8_deeplabv3() {
    check("mobilenetv2-os8-deeplabv3");
}

/// The official MemSeg MobileNetV2 (model/mobilenet.py: block inputs padded before the expand
/// layer, unpadded depthwise convolutions, its dilation loop) at both output strides.
#[test]
fn mobilenetv2_official_os16_deeplabv3() {
    check("mobilenetv2official-os16-deeplabv3");
}

#[test]
fn mobilenetv2_official_os8_deeplabv3() {
    check("mobilenetv2official-os8-deeplabv3");
}

/// The two MobileNetV2 variants share every tensor name, so the fixture holds both with the same
/// weights: their features must differ well beyond the tolerance, or the official golden would
/// not tell the forwards apart.
#[test]
fn official_and_torchvision_mobilenetv2_goldens_differ() {
    let fx = fixture();
    let f = |name: &str| floats(&fx["models"][name]["features"]);
    let (official, torchvision) = (f("mobilenetv2official-os8-deeplabv3"), f("mobilenetv2-os8-deeplabv3"));
    let c = memseg_nn::compare::agreement_f64(&official, &torchvision);
    assert!(c.relative > 100.0 * TOL, "the variants' features agree: {c:?}");
}

#[test]
fn hrnetv2_w48_with_fusion_stages() {
    check("hrnetv2w48-os4-upsampling");
}
