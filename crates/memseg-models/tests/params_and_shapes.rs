//! Parameter counts against the paper's Table I, and forward shapes.

use burn::tensor::{Device, Distribution, Tensor};
use memseg_models::{BuildOptions, Segmentor, lookup};

fn count(name: &str, classes: usize) -> usize {
    let (spec, _) = lookup(name).unwrap();
    let model = Segmentor::new(spec, &BuildOptions::new(classes), &Device::flex());
    model.num_trainable_params()
}

#[test]
fn table_one_parameter_counts() {
    // Paper Table I, 24 RUGD classes, aux head included; memory adds only gamma.
    for (name, paper) in [
        ("resnet18-os16-upsampling", 12.96),
        ("resnet18-os16-deeplabv3", 16.5),
        ("resnet18-os8-deeplabv3", 16.5),
        ("mobilenetv2-os16-upsampling", 2.64),
    ] {
        let without = count(name, 24);
        let with = count(&format!("{name}-mem"), 24);
        assert_eq!(with, without + 1, "{name}: memory must add exactly gamma");
        let m = without as f64 / 1e6;
        assert!(
            (m - paper).abs() < 0.005,
            "{name}: {m:.4}M vs paper {paper}M"
        );
    }
    // Exact values, worked out by hand in docs/fidelity.md.
    assert_eq!(count("resnet18-os16-upsampling", 24), 12_959_344);
    assert_eq!(count("resnet18-os16-deeplabv3", 24), 16_501_360);
    assert_eq!(count("mobilenetv2-os16-upsampling", 24), 2_641_136);
}

#[test]
fn output_strides_and_odd_sizes() {
    let device = Device::flex();
    for name in memseg_models::registry::all_names() {
        let (spec, _) = lookup(&name).unwrap();
        let model = Segmentor::new(spec, &BuildOptions::new(5), &device);
        for (h, w) in [(64, 64), (49, 67)] {
            let x = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
            let y = model.forward(x);
            assert_eq!(y.dims(), [1, 5, h, w], "{name} at {h}x{w}");
        }
    }
}

#[test]
fn unknown_model_lists_known_names() {
    let err = lookup("resnet19-os16-upsampling").unwrap_err();
    assert!(err.contains("resnet18-os16-upsampling"), "{err}");
}
