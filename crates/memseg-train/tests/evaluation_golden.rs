//! Evaluation protocols against semseg's test procedure (tools/reference/evaluation_golden.py):
//! long-side resize, multi-scale, sliding windows with mean padding, flip averaging, probabilities
//! resized back, arg-max, and the four mIoU conventions, on a formula-weighted network.
//!
//! The formula network's arg-max turns out spatially constant, so the probabilities (which vary
//! with position and protocol) carry most of this check; the conventions are also tested on a
//! hand-computed matrix in metrics_and_shifts.rs.

use burn::tensor::Device;
use memseg_models::formula::fill_by_formula;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::assert_close;
use memseg_test_support::parse_fixture;
use memseg_train::inference::{InferenceConfig, argmax_planes, infer_probabilities};
use memseg_train::{ConfusionMatrix, MiouConvention};
use serde_json::Value;

fn fixture() -> Value {
    parse_fixture(
        include_str!("fixtures/evaluation_golden.json"),
        "evaluation_golden.json",
    )
}

fn setup() -> (Value, Segmentor, image::RgbImage, Vec<u8>) {
    let fx = fixture();
    let (h, w) = (
        fx["height"].as_u64().unwrap() as u32,
        fx["width"].as_u64().unwrap() as u32,
    );
    let pixels: Vec<u8> = fx["image"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u8)
        .collect();
    let img = image::RgbImage::from_raw(w, h, pixels).unwrap();
    let label: Vec<u8> = fx["label"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u8)
        .collect();
    let (spec, _) = lookup(fx["model"].as_str().unwrap()).unwrap();
    let classes = fx["classes"].as_u64().unwrap() as usize;
    let model = fill_by_formula(Segmentor::new(spec, &BuildOptions::new(classes), &Device::flex()));
    (fx, model, img, label)
}

fn config(c: &Value) -> InferenceConfig {
    InferenceConfig {
        long_side: c["long_side"].as_u64().map(|v| v as usize),
        scales: c["scales"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect(),
        flip: c["flip"].as_bool().unwrap(),
        mode: c["mode"].as_str().unwrap().to_string(),
        crop: [
            c["crop"][0].as_u64().unwrap() as usize,
            c["crop"][1].as_u64().unwrap() as usize,
        ],
        stride_rate: c["stride_rate"].as_f64().unwrap() as f32,
    }
}

#[test]
fn protocols_match_the_reference() {
    let (fx, model, img, label) = setup();
    let device = Device::flex();
    let (h, w) = (img.height() as usize, img.width() as usize);
    for (name, case) in fx["cases"].as_object().unwrap() {
        let cfg = config(&case["config"]);
        let p = infer_probabilities(&model, &img, &cfg, &device);
        let reference: Vec<f64> = case["probabilities"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_close(&format!("{name}/probabilities"), &p, &reference, 1e-5);
        let pred = argmax_planes(&p, model.classes, h, w, &device);
        let ref_pred: Vec<u8> = case["prediction"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u8)
            .collect();
        assert_eq!(pred, ref_pred, "{name}: masks differ");
        let mut cm = ConfusionMatrix::new(model.classes);
        cm.add(&label, &pred);
        for (conv, key) in [
            (MiouConvention::Official, "official"),
            (MiouConvention::Present, "present"),
            (MiouConvention::Rellis19, "rellis19"),
            (MiouConvention::Rellis18, "rellis18"),
        ] {
            let want = case["scores"][key].as_f64().unwrap();
            assert!(
                (cm.miou(conv) - want).abs() < 1e-12,
                "{name}/{key}: {} vs {want}",
                cm.miou(conv)
            );
        }
    }
}

#[test]
fn a_window_covering_the_image_equals_whole_image_inference() {
    let (_, model, img, _) = setup();
    let device = Device::flex();
    let whole = InferenceConfig {
        flip: true,
        ..InferenceConfig::default()
    };
    let slide = InferenceConfig {
        mode: "slide".into(),
        crop: [img.height() as usize, img.width() as usize],
        ..whole.clone()
    };
    let a = infer_probabilities(&model, &img, &whole, &device);
    let b = infer_probabilities(&model, &img, &slide, &device);
    assert_eq!(a, b);
    // One scale of 1.0 at the native long side is the native image.
    let native = InferenceConfig {
        long_side: Some(img.width().max(img.height()) as usize),
        ..whole.clone()
    };
    assert_eq!(infer_probabilities(&model, &img, &native, &device), a);
}
