//! Every registry entry exported to ONNX and run by an independent runtime (tract): its logits
//! equal the fast runtime's to 1e-4 relative per tensor, its in-graph argmax gives the runtime's
//! mask, and a file exported with symbolic sizes runs at sizes it was not exported at.

use burn::tensor::Device;
use memseg_models::formula::fill_by_formula;
use memseg_models::registry::all_names;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::agreement;
use memseg_runtime::onnx::{OnnxOptions, OnnxOutput};
use memseg_runtime::{FastModel, Feat, WinogradPolicy};
use tract_onnx::prelude::*;

const TOL: f64 = 1e-4;

fn input(n: usize, h: usize, w: usize) -> Vec<f32> {
    (0..n * 3 * h * w)
        .map(|i| (i as f32 * 0.13 + 0.2).sin() + 0.5 * (i as f32 * 0.05).cos())
        .collect()
}

fn compiled(name: &str) -> FastModel {
    let device = Device::flex();
    let (spec, _) = lookup(name).unwrap();
    let mut options = BuildOptions::new(5);
    options.memory_items = 6;
    FastModel::compile_with(
        &fill_by_formula(Segmentor::new(spec, &options, &device)),
        WinogradPolicy::Off,
    )
}

fn options(size: Option<(usize, usize)>, output: OnnxOutput) -> OnnxOptions {
    OnnxOptions {
        size,
        batch: None,
        output,
        normalize: None,
        metadata: vec![],
    }
}

/// Runs an ONNX file in tract on one N x 3 x H x W input; returns the first output.
fn run_tract(bytes: &[u8], x: &[f32], [n, h, w]: [usize; 3]) -> Tensor {
    let plan = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .expect("tract reads the file")
        .with_input_fact(0, f32::fact([n, 3, h, w]).into())
        .unwrap()
        .into_optimized()
        .expect("tract types and optimises the graph")
        .into_runnable()
        .unwrap();
    let t = Tensor::from_shape(&[n, 3, h, w], x).unwrap();
    let out = plan.run(tvec!(t.into())).expect("tract runs the graph");
    out[0].clone().into_tensor()
}

fn values<D: Datum + Copy>(t: &Tensor) -> Vec<D> {
    let view = t.to_plain_array_view::<D>().expect("an output of the expected type");
    view.iter().copied().collect()
}

fn logits_agree(name: &str, fast: &FastModel, bytes: &[u8], [n, h, w]: [usize; 3]) -> f64 {
    let x = input(n, h, w);
    let ours = fast.logits(&Feat::from_nchw(n, 3, h, w, &x)).to_nchw();
    let theirs = run_tract(bytes, &x, [n, h, w]);
    assert_eq!(theirs.shape(), &[n, fast.classes, h, w], "{name}: logits shape");
    let theirs = values::<f32>(&theirs);
    let reference: Vec<f64> = ours.iter().map(|&v| v as f64).collect();
    let a = agreement(&theirs, &reference);
    assert!(
        a.relative <= TOL,
        "{name}: tract's logits differ from the runtime's: {a:?}"
    );
    a.relative
}

#[test]
fn every_registry_entry_exports_and_matches_in_tract() {
    let (h, w) = (33, 45);
    let mut worst = (0.0, String::new());
    for name in all_names() {
        let fast = compiled(&name);
        let bytes = fast.to_onnx(&options(Some((h, w)), OnnxOutput::Logits)).unwrap();
        let rel = logits_agree(&name, &fast, &bytes, [1, h, w]);
        eprintln!("{name}: {} KB, relative difference {rel:.2e}", bytes.len() / 1024);
        if rel > worst.0 {
            worst = (rel, name);
        }
    }
    eprintln!("largest: {:.2e} ({})", worst.0, worst.1);
}

#[test]
fn symbolic_sizes_run_at_other_sizes_and_batches() {
    for name in [
        "resnet18-os8-deeplabv3-mem",
        "hrnetv2w48-os4-upsampling-mem",
        "resnet18-os8-danet",
    ] {
        let fast = compiled(name);
        let bytes = fast.to_onnx(&options(None, OnnxOutput::Logits)).unwrap();
        for shape in [[1, 40, 36], [2, 29, 51]] {
            logits_agree(name, &fast, &bytes, shape);
        }
    }
}

#[test]
fn winograd_weights_are_not_exported() {
    let (spec, _) = lookup("resnet18-os8-upsampling").unwrap();
    let device = Device::flex();
    let model = fill_by_formula(Segmentor::new(spec, &BuildOptions::new(5), &device));
    let fast = FastModel::compile_with(&model, WinogradPolicy::F4);
    let err = fast.to_onnx(&options(None, OnnxOutput::Logits)).unwrap_err();
    assert!(err.contains("Winograd") && err.contains("WinogradPolicy::Off"), "{err}");
}

#[test]
fn pspnet_needs_a_fixed_size() {
    let fast = compiled("resnet18-os8-pspnet-mem");
    let err = fast.to_onnx(&options(None, OnnxOutput::Logits)).unwrap_err();
    assert!(err.contains("PSPNet") && err.contains("fixed"), "{err}");
}

#[test]
fn in_graph_argmax_gives_the_runtime_mask() {
    let (n, h, w) = (2, 37, 30);
    for name in ["mobilenetv2-os16-upsampling-mem", "resnet18-os8-pspnet-mem"] {
        let fast = compiled(name);
        let bytes = fast.to_onnx(&options(Some((h, w)), OnnxOutput::Mask)).unwrap();
        let x = input(n, h, w);
        let ours = fast.predict(&Feat::from_nchw(n, 3, h, w, &x));
        let theirs = run_tract(&bytes, &x, [n, h, w]);
        assert_eq!(theirs.shape(), &[n, h, w]);
        let theirs = values::<u8>(&theirs);
        let same = ours.iter().zip(&theirs).filter(|(a, b)| a == b).count();
        let share = same as f64 / ours.len() as f64;
        eprintln!("{name}: {same}/{} mask pixels agree", ours.len());
        assert!(share >= 0.999, "{name}: only {share:.4} of mask pixels agree");
    }
}

#[test]
fn normalisation_inside_the_graph_takes_raw_rgb() {
    let (mean, std) = ([123.675, 116.28, 103.53], [58.395, 57.12, 57.375]);
    let (h, w) = (32, 40);
    let fast = compiled("resnet18-os8-upsampling-mem");
    let mut o = options(Some((h, w)), OnnxOutput::Logits);
    o.normalize = Some((mean, std));
    let bytes = fast.to_onnx(&o).unwrap();
    let raw: Vec<f32> = (0..3 * h * w).map(|i| ((i * 37) % 256) as f32).collect();
    let normalised: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let c = i / (h * w);
            (v - mean[c]) / std[c]
        })
        .collect();
    let ours = fast.logits(&Feat::from_nchw(1, 3, h, w, &normalised)).to_nchw();
    let theirs = run_tract(&bytes, &raw, [1, h, w]);
    let reference: Vec<f64> = ours.iter().map(|&v| v as f64).collect();
    let a = agreement(&values::<f32>(&theirs), &reference);
    assert!(a.relative <= TOL, "{a:?}");
}
