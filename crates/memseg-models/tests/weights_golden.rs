//! Weight import against PyTorch (tools/reference/weights_golden.py): each layout is built in
//! PyTorch under its own key names (torchvision itself for torchvision layouts), with the
//! official code's dilation. Large layouts are filled by the formula of each file key; this test
//! writes the same tensors, under the file's keys, to a safetensors file and imports it through
//! `apply_pretrained`, so key mapping, file reading and dilation are all checked: zero missing,
//! zero unused (documented heads aside), zero shape mismatches, and the encoder features (or the
//! logits of a whole official checkpoint) agree to 1e-5 relative per tensor. The official
//! MobileNetV2 is a real file in PyTorch's legacy format. The `mmseg-*` layouts are whole
//! mmsegmentation 1.2.2 `EncoderDecoder`s (`backbone.*`, `decode_head.*`, `auxiliary_head.*`)
//! built by mmseg itself; an entry's `format` names the format it is imported as, and `input`
//! its input shape where it is not the common one.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use memseg_models::formula::{formula_values, tensor_ids};
use memseg_models::import::{
    ImportReport, read_memory_items, set_tensors, write_safetensors, write_safetensors_tensors,
};
use memseg_models::registry::{DecoderKind, EncoderKind, ModelSpec};
use memseg_models::{BuildOptions, Segmentor, apply_pretrained, lookup};
use memseg_nn::compare::assert_close;
use memseg_nn::dist::Group;
use memseg_test_support::{f32_values as values, floats, parse_fixture};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

const TOL: f64 = 1e-5;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn fixture() -> Value {
    let text = std::fs::read_to_string(fixtures().join("weights_golden.json")).expect("weights_golden.json");
    parse_fixture(&text, "weights_golden.json")
}

fn dims(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

/// The fixed input, at the layout's own shape where it has one.
fn input(fx: &Value, layout: &Value, device: &Device) -> Tensor<4> {
    let shape = dims(layout.get("input").unwrap_or(&fx["input"]));
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| ((0.13 * i as f64 + 0.2).sin() + 0.5 * (0.05 * i as f64).cos()) as f32)
        .collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn build(name: &str, classes: usize, memory_items: usize, device: &Device) -> Segmentor {
    let spec = if name == "mobilenetv2-os32" {
        ModelSpec {
            encoder: EncoderKind::MobileNetV2,
            output_stride: 32,
            decoder: DecoderKind::Upsampling,
            memory: false,
        }
    } else {
        lookup(name).unwrap().0
    };
    let mut options = BuildOptions::new(classes);
    options.memory_items = memory_items;
    Segmentor::new(spec, &options, device)
}

/// The layout's file, written from the formula under the file's own keys.
fn formula_file(layout: &Value, dir: &Path) -> PathBuf {
    let tensors: Vec<(String, TensorData)> = layout["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let key = e[0].as_str().unwrap().to_string();
            let shape = dims(&e[1]);
            let data = if key.ends_with("num_batches_tracked") {
                TensorData::new(vec![0.0f32; shape.iter().product()], shape)
            } else {
                TensorData::new(formula_values(e[3].as_str().unwrap(), &shape), shape)
            };
            (key, data)
        })
        .collect();
    let path = dir.join("layout.safetensors");
    write_safetensors_tensors(&tensors, &path, &BTreeMap::new()).unwrap();
    path
}

/// Imports `path` as the layout's format (its `format` field, else its name) into the layout's
/// model, checks the report (no missing, unused or mismatched tensors; exactly the expected heads
/// unused) and the features.
fn check_layout(name: &str, path: Option<&Path>, heads: &[&str], expect_missing: &[&str]) -> ImportReport {
    let fx = fixture();
    let layout = &fx["layouts"][name];
    assert!(layout.is_object(), "{name}: no such layout in the fixture");
    let format = layout.get("format").and_then(Value::as_str).unwrap_or(name);
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = match path {
        Some(p) => p.to_path_buf(),
        None => formula_file(layout, dir.path()),
    };
    let classes = fx["classes"].as_u64().unwrap() as usize;
    let model_name = layout["model"].as_str().unwrap();
    let memory_items = layout.get("memory_shape").map_or(classes, |s| dims(s)[0]);
    let model = build(model_name, classes, memory_items, &device);
    let (mut model, report) = apply_pretrained(model, &path, Some(format)).unwrap();
    eprintln!("{report}");
    assert_eq!(report.missing, expect_missing, "{name}: missing");
    assert!(report.unused.is_empty(), "{name}: unused {:?}", report.unused);
    assert!(
        report.mismatched.is_empty(),
        "{name}: mismatched {:?}",
        report.mismatched
    );
    let unexpected: Vec<&String> = report
        .unused_heads
        .iter()
        .filter(|k| !heads.iter().any(|h| k.starts_with(h)))
        .collect();
    assert!(unexpected.is_empty(), "{name}: heads {unexpected:?}");
    assert_eq!(
        report.unused_heads.is_empty(),
        heads.is_empty(),
        "{name}: heads {:?}",
        report.unused_heads
    );
    let keys = layout["keys"].as_array().unwrap();
    let mapped = keys
        .iter()
        .filter(|e| !e[0].as_str().unwrap().ends_with("num_batches_tracked"))
        .count();
    assert_eq!(
        report.applied.len() + report.unused_heads.len(),
        mapped,
        "{name}: every file tensor accounted for"
    );

    let x = input(&fx, layout, &device);
    if let Some(items) = layout.get("memory_items") {
        let shape = dims(&layout["memory_shape"]);
        let items: Vec<f32> = floats(items).iter().map(|&v| v as f32).collect();
        let mut values = HashMap::new();
        values.insert("memory.items".to_string(), TensorData::new(items, shape));
        let (m, applied, _) = set_tensors(model, values);
        assert_eq!(applied.len(), 1);
        model = m.no_grad();
        let logits = model.forward(x);
        assert_eq!(logits.dims().to_vec(), dims(&layout["features_shape"]));
        assert_close(
            &format!("{name} logits"),
            &values_of(logits),
            &floats(&layout["features"]),
            TOL,
        );
    } else {
        let (aux, features) = model.encoder.forward(x, &Group::solo());
        assert_eq!(features.dims().to_vec(), dims(&layout["features_shape"]));
        assert_close(
            &format!("{name} aux input"),
            &values_of(aux),
            &floats(&layout["aux"]),
            TOL,
        );
        assert_close(
            &format!("{name} features"),
            &values_of(features),
            &floats(&layout["features"]),
            TOL,
        );
    }
    report
}

fn values_of(t: Tensor<4>) -> Vec<f32> {
    values(t)
}

#[test]
fn torchvision_resnet18() {
    check_layout("torchvision-resnet18", None, &["fc."], &[]);
}

#[test]
fn torchvision_resnet50() {
    check_layout("torchvision-resnet50", None, &["fc."], &[]);
}

#[test]
fn semseg_resnet50() {
    check_layout("semseg-resnet50", None, &["fc."], &[]);
}

#[test]
fn torchvision_mobilenetv2() {
    check_layout("torchvision-mobilenetv2", None, &["features.18.", "classifier."], &[]);
}

#[test]
fn hrnetv2_w48_imagenet() {
    check_layout("hrnetv2-w48-imagenet", None, &[], &[]);
}

#[test]
fn memseg_official_checkpoint() {
    // The official code keeps the memory items out of the state dict (memory_{epoch}.pt).
    check_layout("memseg-official", None, &[], &["memory.items"]);
}

/// The real-file layout: seeded random weights in PyTorch's legacy (pre-1.6) format.
#[test]
fn official_mobilenetv2_legacy_file() {
    let path = fixtures().join("official_mobilenetv2_legacy.pth");
    check_layout(
        "official-mobilenetv2",
        Some(&path),
        &["features.18.", "classifier."],
        &[],
    );
}

/// mmseg's decode and auxiliary heads are reported as heads, each of them, and not applied.
fn assert_mmseg_heads(report: &ImportReport, heads: &[&str]) {
    assert_eq!(report.format, "mmseg");
    for h in heads {
        assert!(
            report.unused_heads.iter().any(|k| k.starts_with(h)),
            "{h}* not reported as a head: {:?}",
            report.unused_heads
        );
    }
    assert!(
        report.applied.iter().all(|n| n.starts_with("encoder.")),
        "{:?}",
        report.applied
    );
}

/// mmseg ResNetV1c-50 (stem_channels=128, OS8 dilations, contract_dilation=False) with
/// deeplabv3_r50-d8's ASPPHead and FCNHead into memseg's deep-stem resnet50.
#[test]
fn mmseg_resnetv1c50() {
    let heads = ["decode_head.", "auxiliary_head."];
    let report = check_layout("mmseg-resnetv1c50", None, &heads, &[]);
    assert_mmseg_heads(&report, &heads);
}

/// mmseg MobileNetV2 (m-v2-d8 strides, memseg's OS8 dilations) with ASPPHead and FCNHead.
#[test]
fn mmseg_mobilenetv2() {
    let heads = ["decode_head.", "auxiliary_head."];
    let report = check_layout("mmseg-mobilenetv2", None, &heads, &[]);
    assert_mmseg_heads(&report, &heads);
}

/// mmseg HRNet (fcn_hr48's W48) with its FCNHead; features = the head's resize_concat input.
#[test]
fn mmseg_hrnetv2_w48() {
    let heads = ["decode_head."];
    let report = check_layout("mmseg-hrnetv2-w48", None, &heads, &[]);
    assert_mmseg_heads(&report, &heads);
}

/// mmseg's default ResNetV1c stem (3->32->32->64, the open-mmlab resnet50_v1c layout) does not
/// fit memseg's resnet50 (3->64->64->128): exactly the stem, `layer1.0.conv1` and
/// `layer1.0.downsample.0` are reported as shape-mismatched and left alone, everything else is
/// applied. The format is detected from the keys.
#[test]
fn mmseg_resnetv1c50_default_stem_mismatches() {
    let fx = fixture();
    let layout = &fx["layouts"]["mmseg-resnetv1c50-stem64"];
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = formula_file(layout, dir.path());
    let model = build(layout["model"].as_str().unwrap(), 5, 5, &device);
    let (_, report) = apply_pretrained(model, &path, None).unwrap();
    eprintln!("{report}");
    assert_eq!(report.format, "mmseg");
    assert!(report.missing.is_empty(), "missing {:?}", report.missing);
    assert!(report.unused.is_empty(), "unused {:?}", report.unused);
    assert_mmseg_heads(&report, &["decode_head.", "auxiliary_head."]);
    let mut mismatched: Vec<(String, Vec<usize>, Vec<usize>)> = report.mismatched.clone();
    mismatched.sort();
    let cbn = |p: &str, c: usize, model: usize| {
        ["bias", "running_mean", "running_var", "weight"]
            .map(|leaf| (format!("encoder.{p}.bn.{leaf}"), vec![c], vec![model]))
    };
    let mut expected = vec![
        (
            "encoder.stem.0.conv.weight".to_string(),
            vec![32, 3, 3, 3],
            vec![64, 3, 3, 3],
        ),
        (
            "encoder.stem.1.conv.weight".to_string(),
            vec![32, 32, 3, 3],
            vec![64, 64, 3, 3],
        ),
        (
            "encoder.stem.2.conv.weight".to_string(),
            vec![64, 32, 3, 3],
            vec![128, 64, 3, 3],
        ),
        (
            "encoder.layer1.blocks.0.conv1.conv.weight".to_string(),
            vec![64, 64, 1, 1],
            vec![64, 128, 1, 1],
        ),
        (
            "encoder.layer1.blocks.0.downsample.conv.weight".to_string(),
            vec![256, 64, 1, 1],
            vec![256, 128, 1, 1],
        ),
    ];
    expected.extend(cbn("stem.0", 32, 64));
    expected.extend(cbn("stem.1", 32, 64));
    expected.extend(cbn("stem.2", 64, 128));
    expected.sort();
    assert_eq!(mismatched, expected);
    let mapped = layout["keys"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| !e[0].as_str().unwrap().ends_with("num_batches_tracked"))
        .count();
    assert_eq!(
        report.applied.len() + report.mismatched.len() + report.unused_heads.len(),
        mapped
    );
}

#[test]
fn format_is_detected_and_wrong_formats_are_named() {
    let device = Device::flex();
    let path = fixtures().join("official_mobilenetv2_legacy.pth");
    let model = build("mobilenetv2-os16-upsampling", 5, 5, &device);
    let (_, report) = apply_pretrained(model, &path, None).unwrap();
    assert_eq!(report.format, "official-mobilenetv2");
    assert!(report.missing.is_empty() && report.unused.is_empty());

    let model = build("mobilenetv2-os16-upsampling", 5, 5, &device);
    let err = apply_pretrained(model, &path, Some("torchvision-mobilenetv2"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("official_mobilenetv2_legacy.pth"), "{err}");
    assert!(err.contains("look like the 'official-mobilenetv2' format"), "{err}");
    // A file with no key of the named layout.
    let model = build("hrnetv2w48-upsampling", 5, 5, &device);
    let err = apply_pretrained(model, &path, Some("hrnetv2-w48-imagenet"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no tensor matches the 'hrnetv2-w48-imagenet' layout"),
        "{err}"
    );

    let model = build("resnet18-os16-upsampling", 5, 5, &device);
    let err = apply_pretrained(model, &path, Some("official-mobilenetv2"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("holds a mobilenetv2official or mobilenetv2 encoder"),
        "{err}"
    );

    let model = build("resnet18-os16-upsampling", 5, 5, &device);
    let err = apply_pretrained(model, &path, Some("caffe")).unwrap_err().to_string();
    assert!(err.contains("unknown weights format 'caffe'"), "{err}");

    let model = build("resnet18-os16-upsampling", 5, 5, &device);
    let err = apply_pretrained(model, &fixtures().join("nope.pth"), None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope.pth: no such file"), "{err}");
}

/// Import on an autodiff device keeps every parameter id and require_grad flag.
#[test]
fn import_keeps_ids_and_require_grad_on_autodiff() {
    let device = Device::flex().autodiff();
    let path = fixtures().join("official_mobilenetv2_legacy.pth");
    let model = build("mobilenetv2-os16-upsampling", 5, 5, &device);
    let before = tensor_ids(&model);
    let flag = |m: &Segmentor| match &m.encoder {
        memseg_models::segmentor::Encoder::MobileNetV2(e) => e.stem.conv.weight.val().is_require_grad(),
        _ => unreachable!(),
    };
    assert!(flag(&model));
    let (model, report) = apply_pretrained(model, &path, Some("official-mobilenetv2")).unwrap();
    assert!(!report.applied.is_empty());
    let after = tensor_ids(&model);
    assert_eq!(
        before.iter().map(|(n, id, _)| (n.clone(), *id)).collect::<Vec<_>>(),
        after.iter().map(|(n, id, _)| (n.clone(), *id)).collect::<Vec<_>>()
    );
    assert!(flag(&model), "require_grad lost");
    // The weights are the file's and a backward pass reaches them.
    let x = Tensor::<4>::ones([1, 3, 32, 32], &device);
    let loss = model.forward(x).sum();
    let grads = loss.backward();
    let w = match &model.encoder {
        memseg_models::segmentor::Encoder::MobileNetV2(e) => e.stem.conv.weight.val(),
        _ => unreachable!(),
    };
    assert!(w.grad(&grads).is_some(), "no gradient reached the imported stem");
}

/// The official file fills the official MobileNetV2 forward (`mobilenetv2official`) as completely
/// as the torchvision one, with the same values.
#[test]
fn official_mobilenetv2_file_fills_both_variants() {
    let device = Device::flex();
    let path = fixtures().join("official_mobilenetv2_legacy.pth");
    let mut encoders = Vec::new();
    for name in ["mobilenetv2official-os16-upsampling", "mobilenetv2-os16-upsampling"] {
        let model = build(name, 5, 5, &device);
        let (model, report) = apply_pretrained(model, &path, Some("official-mobilenetv2")).unwrap();
        assert!(
            report.missing.is_empty() && report.unused.is_empty(),
            "{name}: {report}"
        );
        assert_eq!(report.applied.len(), 255, "{name}");
        encoders.push(project_weights(&model));
    }
    assert_eq!(encoders[0], encoders[1]);
}

/// Every block's projection weights, as imported.
fn project_weights(model: &Segmentor) -> Vec<Vec<f32>> {
    match &model.encoder {
        memseg_models::segmentor::Encoder::MobileNetV2(e) => {
            e.blocks.iter().map(|b| values(b.project.conv.weight.val())).collect()
        }
        _ => unreachable!(),
    }
}

/// export (safetensors, canonical names) -> import (format None) reproduces every tensor.
#[test]
fn safetensors_export_round_trip() {
    let device = Device::flex();
    let fx = fixture();
    let layout = &fx["layouts"]["memseg-official"];
    let dir = tempfile::tempdir().unwrap();
    let file = formula_file(layout, dir.path());
    let model = build("resnet18-os16-deeplabv3-mem", 5, 7, &device);
    let (model, _) = apply_pretrained(model, &file, Some("memseg-official")).unwrap();
    let out = dir.path().join("model.safetensors");
    let n = write_safetensors(&model, &out, &BTreeMap::from([("model".into(), "x".into())])).unwrap();
    assert_eq!(n, tensor_ids(&model).len());
    let fresh = build("resnet18-os16-deeplabv3-mem", 5, 7, &device);
    let (fresh, report) = apply_pretrained(fresh, &out, None).unwrap();
    assert_eq!(report.format, "memseg");
    assert!(report.is_complete(), "{report}");
    assert_eq!(report.applied.len(), n);
    let a = memseg_models::import::canonical_tensors(&model);
    let b = memseg_models::import::canonical_tensors(&fresh);
    for ((na, da), (nb, db)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert_eq!(da.as_bytes(), db.as_bytes(), "{na} differs after the round trip");
    }
}

#[test]
fn memory_items_from_bare_tensors_and_safetensors() {
    let fx = fixture();
    let expected: Vec<f64> = floats(&fx["memory_items"]);
    for file in ["memory_raw_zip.pt", "memory_raw_legacy.pt", "memory_raw_strided.pt"] {
        let (items, shape) = read_memory_items(&fixtures().join(file)).unwrap();
        assert_eq!(shape, [4, 6], "{file}");
        assert_close(file, &items, &expected, 1e-7);
    }
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("items.safetensors");
    let data = TensorData::new(expected.iter().map(|&v| v as f32).collect::<Vec<_>>(), [4, 6]);
    write_safetensors_tensors(&[("items".into(), data)], &st, &BTreeMap::new()).unwrap();
    let (items, shape) = read_memory_items(&st).unwrap();
    assert_eq!(shape, [4, 6]);
    assert_close("items.safetensors", &items, &expected, 1e-7);
    // A file with several 2-D tensors and none named as items is refused with the file's name.
    let two = dir.path().join("two.safetensors");
    let t = || TensorData::new(vec![0.5f32; 6], [2, 3]);
    write_safetensors_tensors(&[("a".into(), t()), ("b".into(), t())], &two, &BTreeMap::new()).unwrap();
    let err = read_memory_items(&two).unwrap_err().to_string();
    assert!(
        err.contains("two.safetensors") && err.contains("found 2 2-D tensors"),
        "{err}"
    );
}

/// `weights import --out` writes a canonical-name burnpack; applying it (format None) gives the
/// same encoder as importing the PyTorch file directly.
#[test]
fn imported_burnpack_applies_like_the_source_file() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = fixtures().join("official_mobilenetv2_legacy.pth");
    let model = build("mobilenetv2-os16-upsampling", 5, 5, &device);
    let (model, report) = apply_pretrained(model, &path, Some("official-mobilenetv2")).unwrap();
    let out = dir.path().join("mv2.bpk");
    let applied: std::collections::HashSet<String> = report.applied.iter().cloned().collect();
    let n = memseg_models::import::write_canonical_bpk(&model, |k| applied.contains(k), &out, "test").unwrap();
    assert_eq!(n, report.applied.len());
    let fresh = build("mobilenetv2-os16-upsampling", 5, 5, &device);
    let (fresh, again) = apply_pretrained(fresh, &out, None).unwrap();
    assert_eq!(again.format, "memseg");
    assert!(again.is_complete(), "{again}");
    assert_eq!(again.applied.len(), n);
    let x = Tensor::<4>::ones([1, 3, 32, 32], &device);
    let (_, a) = model.encoder.forward(x.clone(), &Group::solo());
    let (_, b) = fresh.encoder.forward(x, &Group::solo());
    assert_eq!(values(a), values(b));
}
