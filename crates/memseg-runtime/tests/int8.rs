//! The int8 runtime on registry networks: calibrated on two inputs, its logits stay within
//! quantisation error of the f32 runtime's per tensor and its masks mostly agree; the QDQ ONNX
//! export, run by an independent runtime (tract), computes what the int8 runtime computes.

use burn::tensor::Device;
use memseg_models::formula::fill_by_formula;
use memseg_models::registry::all_names;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::compare::agreement;
use memseg_runtime::onnx::{OnnxOptions, OnnxOutput};
use memseg_runtime::quant::Isa;
use memseg_runtime::{FastModel, Feat, Int8Layers, WinogradPolicy};
use tract_onnx::prelude::*;

/// Largest relative difference of the int8 logits from the f32 ones, per tensor.
const TOL: f64 = 0.03;

fn input(n: usize, h: usize, w: usize, phase: f32) -> Feat {
    let x: Vec<f32> = (0..n * 3 * h * w)
        .map(|i| (i as f32 * 0.13 + phase).sin() + 0.5 * (i as f32 * 0.05).cos())
        .collect();
    Feat::from_nchw(n, 3, h, w, &x)
}

fn model(name: &str) -> Segmentor {
    let (spec, _) = lookup(name).unwrap();
    let mut options = BuildOptions::new(5);
    options.memory_items = 6;
    fill_by_formula(Segmentor::new(spec, &options, &Device::flex()))
}

/// (f32 runtime, int8 runtime calibrated on two inputs other than the test input with int8
/// Winograd wherever it applies, the same int8 network on the direct kernel only).
fn pair(name: &str, (h, w): (usize, usize)) -> (FastModel, FastModel, FastModel) {
    let m = model(name);
    let f32 = FastModel::compile_with(&m, WinogradPolicy::Off);
    let mut q = FastModel::compile_with(&m, WinogradPolicy::Off);
    let calibration = q.calibrate([&input(1, h, w, 1.0), &input(1, h, w, 2.0)]);
    assert_eq!(calibration.images, 2);
    let mut direct = FastModel::compile_with(&m, WinogradPolicy::Off);
    q.apply_calibration(&calibration, WinogradPolicy::F2).unwrap();
    direct.apply_calibration(&calibration, WinogradPolicy::Off).unwrap();
    (f32, q, direct)
}

/// The int8 network's logits on `x` within [`TOL`] of the f32 network's per tensor, and its
/// masks the same on at least 99% of the pixels.
fn assert_within_quantisation_error(case: &str, (f32, q): (&FastModel, &FastModel), x: &Feat) {
    let want: Vec<f64> = f32.logits(x).data.iter().map(|&v| v as f64).collect();
    let a = agreement(&q.logits(x).data, &want);
    let (m32, m8) = (f32.predict(x), q.predict(x));
    let same = m32.iter().zip(&m8).filter(|(a, b)| a == b).count() as f64 / m32.len() as f64;
    eprintln!(
        "{case}: int8 logits against f32 {a:?}, masks equal on {:.2}%",
        100.0 * same
    );
    assert!(a.relative < TOL, "{case}: {a:?}");
    assert!(same >= 0.99, "{case}: masks equal on only {same}");
}

/// Every registry network with memory (so every encoder, decoder and output stride): the
/// int8 logits within quantisation error of the f32 ones, and the same bit for bit with and
/// without int8 Winograd.
#[test]
fn int8_logits_stay_within_quantisation_error() {
    let (h, w) = (33, 45);
    for name in all_names().into_iter().filter(|n| n.ends_with("-mem")) {
        let (f32, q, direct) = pair(&name, (h, w));
        let x = input(1, h, w, 0.2);
        let got = q.logits(&x).data;
        let differing = got
            .iter()
            .zip(&direct.logits(&x).data)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differing, 0, "{name}: int8 Winograd changes {differing} logits");
        assert_within_quantisation_error(&name, (&f32, &q), &x);
    }
}

/// A calibration without ranges for the depthwise layers (a file from before they took them)
/// still applies: those layers stay f32 between int8 1x1 layers, the logits stay within
/// quantisation error of f32, and they differ from the fully int8 blocks' logits.
#[test]
fn depthwise_layers_without_ranges_stay_f32() {
    let (h, w) = (33, 45);
    let name = "mobilenetv2-os16-upsampling-mem";
    let m = model(name);
    let f32 = FastModel::compile_with(&m, WinogradPolicy::Off);
    let mut q = FastModel::compile_with(&m, WinogradPolicy::Off);
    let mut calibration = q.calibrate([&input(1, h, w, 1.0), &input(1, h, w, 2.0)]);
    let depthwise: Vec<usize> = q
        .convs_mut()
        .iter()
        .enumerate()
        .filter(|(_, c)| c.depthwise)
        .map(|(i, _)| i)
        .collect();
    let ranged = depthwise.iter().filter(|&&i| calibration.ranges[i].is_some()).count();
    assert!(
        ranged > 0,
        "the calibration gives the depthwise layers between int8 layers ranges"
    );
    let mut full = FastModel::compile_with(&m, WinogradPolicy::Off);
    full.apply_calibration(&calibration, WinogradPolicy::Off).unwrap();
    for &i in &depthwise {
        calibration.ranges[i] = None;
    }
    q.apply_calibration(&calibration, WinogradPolicy::Off).unwrap();
    assert!(q.convs_mut().iter().filter(|c| c.depthwise).all(|c| c.int8.is_none()));
    let x = input(1, h, w, 0.2);
    let want: Vec<f64> = f32.logits(&x).data.iter().map(|&v| v as f64).collect();
    let (mixed, int8) = (q.logits(&x).data, full.logits(&x).data);
    let a = agreement(&mixed, &want);
    eprintln!("{name}: f32 depthwise layers ({ranged} left f32) against f32 {a:?}");
    assert!(a.relative < TOL, "{a:?}");
    assert!(
        mixed.iter().zip(&int8).any(|(a, b)| a != b),
        "the depthwise layers made no difference"
    );
}

/// MobileNetV2's thin blocks (expand layers of 16 to 63 inputs) run in int8 where the int8
/// path has VNNI ([`Int8Layers::Paying`]) and, for [`Int8Layers::Calibrated`] (the QDQ
/// export's), on every CPU: then their logits stay within quantisation error of f32's and the
/// masks agree.
#[test]
fn thin_blocks_are_int8_where_it_pays() {
    let (h, w) = (33, 45);
    let m = model("mobilenetv2-os16-upsampling-mem");
    let f32 = FastModel::compile_with(&m, WinogradPolicy::Off);
    let calibration =
        FastModel::compile_with(&m, WinogradPolicy::Off).calibrate([&input(1, h, w, 1.0), &input(1, h, w, 2.0)]);
    let x = input(1, h, w, 0.2);
    let pays = Isa::in_use().thin_blocks_pay();
    eprintln!("int8 path {}: thin blocks in int8 {pays}", Isa::in_use());
    for layers in [Int8Layers::Paying, Int8Layers::Calibrated] {
        let mut q = FastModel::compile_int8_to(&m, &calibration, WinogradPolicy::Off, layers).unwrap();
        // The thin expand layers: 1x1, six times as many outputs as inputs, 16 to 63 of those.
        let thin: Vec<bool> = q
            .convs_mut()
            .iter()
            .filter(|c| c.k == 1 && !c.depthwise && (16..64).contains(&c.cin) && c.cout == 6 * c.cin)
            .map(|c| c.int8.is_some())
            .collect();
        assert_eq!(thin.len(), 6, "MobileNetV2's thin expand layers");
        let int8 = layers == Int8Layers::Calibrated || pays;
        assert!(thin.iter().all(|&q| q == int8), "{layers:?}: {thin:?}");
        assert_within_quantisation_error(&format!("{layers:?}"), (&f32, &q), &x);
    }
}

#[test]
fn calibration_that_does_not_fit_is_refused() {
    let (_, q, _) = pair("mobilenetv2-os16-upsampling", (32, 32));
    let mut other = FastModel::compile_with(&model("resnet18-os16-deeplabv3"), WinogradPolicy::Off);
    let mut calibration = other.calibrate([&input(1, 32, 32, 0.0)]);
    drop(q);
    let mut mv2 = FastModel::compile_with(&model("mobilenetv2-os16-upsampling"), WinogradPolicy::Off);
    let err = mv2.apply_calibration(&calibration, WinogradPolicy::Auto).unwrap_err();
    assert!(err.contains("convolutions"), "{err}");
    let n = calibration.ranges.len();
    calibration.ranges[n - 1] = Some((1.0, f32::NAN));
    let err = other.apply_calibration(&calibration, WinogradPolicy::Auto).unwrap_err();
    assert!(err.contains("bad range"), "{err}");
}

#[test]
fn qdq_export_runs_in_tract_as_the_int8_runtime_computes() {
    let (h, w) = (40, 56);
    for name in ["mobilenetv2-os16-upsampling-mem", "resnet18-os16-deeplabv3-mem"] {
        // The layers the export takes (`memseg export onnx --int8`): every calibrated one.
        let m = model(name);
        let f32 = FastModel::compile_with(&m, WinogradPolicy::Off);
        let calibration =
            FastModel::compile_with(&m, WinogradPolicy::Off).calibrate([&input(1, h, w, 1.0), &input(1, h, w, 2.0)]);
        let q = FastModel::compile_int8_to(&m, &calibration, WinogradPolicy::Off, Int8Layers::Calibrated).unwrap();
        let options = OnnxOptions {
            size: Some((h, w)),
            batch: Some(1),
            output: OnnxOutput::Logits,
            normalize: None,
            metadata: vec![],
        };
        let bytes = q.to_onnx(&options).unwrap();
        let x = input(1, h, w, 0.2);
        let plan = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .expect("tract reads the QDQ file")
            .into_optimized()
            .expect("tract optimises the QDQ graph")
            .into_runnable()
            .unwrap();
        let t = Tensor::from_shape(&[1, 3, h, w], &x.to_nchw()).unwrap();
        let out = plan.run(tvec!(t.into())).expect("tract runs the QDQ graph");
        let theirs: Vec<f32> = out[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect();
        let ours: Vec<f64> = q.logits(&x).to_nchw().iter().map(|&v| v as f64).collect();
        let exact: Vec<f64> = f32.logits(&x).to_nchw().iter().map(|&v| v as f64).collect();
        let a = agreement(&theirs, &ours);
        let e = agreement(&theirs, &exact);
        eprintln!("{name}: tract's QDQ logits against the int8 runtime {a:?}, against f32 {e:?}");
        assert!(a.relative < 1e-2, "{name}: {a:?}");
    }
}
