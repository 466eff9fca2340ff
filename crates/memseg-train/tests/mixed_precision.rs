//! Mixed-precision training steps (`train.precision = "bf16" | "f16"`) on the CPU: the loss
//! parts against the f32 step's from the same weights and batch, the weights kept as f32
//! tensors, the loss falling as under f32 over a few steps, a loss scale dividing out exactly.
//! f16's dynamic loss scale skips a step whose gradients overflow, leaving weights, momentum
//! and items as they were, and a training state carries the scale to a resumed run. (The
//! convolution's own rounding, forward and backward, is checked against its definition in
//! memseg-nn's tests/conv_ops.rs.)

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{DType, Device, Tensor};
use memseg_data::loader::Batch;
use memseg_models::Segmentor;
use memseg_nn::compare::agreement_f64 as agreement;
use memseg_nn::dist::Group;
use memseg_nn::precision::Precision;
use memseg_train::Config;
use memseg_train::checkpoint::{self, CheckpointMeta, build_model};
use memseg_train::loss_scale::{self, LossScale};
use memseg_train::trainer::{Optimizer, optimizer, train_step};
use std::collections::BTreeMap;

mod common;
use common::{batch, snapshot};

/// Loss parts against the f32 step's: bf16 keeps 8 bits of mantissa, f16 11, and their
/// roundings set the scale (measured on an AVX2 machine: 2.1e-3 and 3.9e-4). Per-tensor weight
/// changes are not compared with f32's: at this test's size (random weights, 4 x 4 features,
/// batch 2) most gradients are small differences of large terms that batch norm's backward
/// cancels, and a rounding of 2^-9 in the terms moves them by their own size (measured: f32
/// and bf16 steps' changes 1.0-1.3 apart, median over tensors). What the gradients must do is
/// checked instead by what they are for: the loss falls as under f32 over a few steps on a
/// fixed batch, and f16's loss scale divides out exactly.
const LOSS_TOL: [(Precision, f64); 2] = [(Precision::Bf16, 5e-3), (Precision::F16, 1e-3)];

fn config(precision: Precision) -> Config {
    let mut cfg = Config::default();
    cfg.model.name = "mobilenetv2-os16-upsampling-mem".into();
    cfg.model.classes = 5;
    cfg.model.memory_items = 5;
    cfg.train.precision = precision;
    cfg
}

/// The device's generator is shared by the tests running in parallel: whatever draws from it
/// (building a network, loading one) holds this lock, so that each seeded build draws the same
/// weights.
fn generator_lock() -> std::sync::MutexGuard<'static, ()> {
    static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    GENERATOR.lock().unwrap_or_else(|e| e.into_inner())
}

/// The network from seed 1.
fn build(cfg: &Config) -> Segmentor {
    let _one_at_a_time = generator_lock();
    let device = Device::flex().autodiff();
    device.seed(1);
    let mut model = build_model(cfg, &device).unwrap();
    model.set_dropout(0.0);
    model
}

fn step(model: Segmentor, optim: &mut Optimizer, cfg: &Config) -> (Segmentor, [f64; 5]) {
    step_on(model, optim, cfg, &batch(), 0.01)
}

/// A batch a network learns in a few steps: the left half of each image bright and class 0,
/// the right half dark and class 1 (with a little texture).
fn halves() -> Batch {
    let (b, h, w) = (2, 64, 64);
    let left = |i: usize| i % w < w / 2;
    Batch {
        batch: b,
        height: h,
        width: w,
        images: (0..b * 3 * h * w)
            .map(|i| if left(i) { 0.8 } else { -0.8 } + 0.2 * ((i as f32) * 0.37).sin())
            .collect(),
        labels: (0..b * h * w).map(|i| u8::from(!left(i))).collect(),
        indices: vec![0, 1],
    }
}

fn step_on(model: Segmentor, optim: &mut Optimizer, cfg: &Config, batch: &Batch, lr: f64) -> (Segmentor, [f64; 5]) {
    let device = Device::flex().autodiff();
    let (m, parts) = train_step(model, optim, cfg, batch, lr, None, &device, &Group::solo()).unwrap();
    (m, parts.to_array())
}

/// The dtype of every float parameter.
fn dtypes(m: &Segmentor) -> Vec<DType> {
    struct D(Vec<DType>);
    impl ModuleVisitor for D {
        fn visit_float<const N: usize>(&mut self, p: &Param<Tensor<N>>) {
            self.0.push(p.val().dtype());
        }
    }
    let mut d = D(Vec::new());
    m.visit(&mut d);
    d.0
}

/// The parameters a step's gradients move: all but batch norm's running statistics, which the
/// forward pass moves.
fn trained(m: &Segmentor) -> BTreeMap<String, Vec<f64>> {
    let mut s = snapshot(m);
    s.retain(|k, _| !k.contains("running_"));
    s
}

#[test]
fn a_mixed_precision_step_computes_the_f32_losses_and_keeps_f32_weights() {
    let f32_cfg = config(Precision::F32);
    let (_, loss_ref) = step(build(&f32_cfg), &mut optimizer(&f32_cfg), &f32_cfg);
    for (precision, tol) in LOSS_TOL {
        let cfg = config(precision);
        let mut optim = optimizer(&cfg);
        // A scale at which this step's f16 gradients neither overflow nor flush.
        optim.loss_scale.scale = optim.loss_scale.scale.min(1024.0);
        let start = optim.loss_scale;
        let (after, loss) = step(build(&cfg), &mut optim, &cfg);
        assert!(
            dtypes(&after).iter().all(|&d| d == DType::F32),
            "{precision}: the weights stay f32"
        );
        let a = agreement(&loss, &loss_ref);
        println!("{precision}: losses {loss:?} against f32 {loss_ref:?}: {a:?}");
        assert!(a.relative <= tol, "{precision}: losses differ: {a:?}");
        assert!(
            a.relative > 1e-6,
            "{precision}: the losses equal f32's: no convolution ran narrow"
        );
        let expected = LossScale {
            good_steps: u32::from(precision == Precision::F16),
            ..start
        };
        assert_eq!(optim.loss_scale, expected, "{precision}: one clean step counted");
    }
}

/// 16 steps on a batch a network learns fast: each precision's loss falls as f32's does.
/// Measured on an AVX2 machine, the total loss from 2.39-2.41 to 0.054 (f32), 0.062 (bf16) and
/// 0.068 (f16). f16 starts at the initial scale 2^16, at which this network's gradients
/// overflow: its first steps are skipped (the same loss again, the weights untouched) and the
/// scale halves each time until they fit (2^11 here, after 5 skips); then it learns.
#[test]
fn mixed_precision_training_lowers_the_loss_as_f32_does() {
    let run = |precision: Precision| -> (Vec<f64>, LossScale) {
        let cfg = config(precision);
        let mut optim = optimizer(&cfg);
        let mut model = build(&cfg);
        let mut losses = Vec::new();
        for _ in 0..16 {
            let (m, parts) = step_on(model, &mut optim, &cfg, &halves(), 0.02);
            model = m;
            losses.push(parts[0]);
        }
        (losses, optim.loss_scale)
    };
    let (reference, _) = run(Precision::F32);
    println!("f32: {reference:?}");
    let last = |l: &[f64]| *l.last().unwrap();
    assert!(
        last(&reference) < 0.1 * reference[0],
        "the f32 run learns: {reference:?}"
    );
    for (precision, _) in LOSS_TOL {
        let (losses, scale) = run(precision);
        println!("{precision}: {losses:?}, loss scale {scale:?}");
        assert!(
            last(&losses) < 0.1 * losses[0],
            "{precision}: the loss did not fall: {losses:?}"
        );
        assert!(
            last(&losses) <= 2.0 * last(&reference),
            "{precision}: ends at {:.4}, f32 at {:.4}",
            last(&losses),
            last(&reference)
        );
        if precision == Precision::F16 {
            let skipped = losses.iter().take_while(|&&l| l == losses[0]).count() - 1;
            assert!(
                skipped >= 1,
                "this network's gradients overflow at the initial scale: {losses:?}"
            );
            assert_eq!(
                scale.scale,
                loss_scale::INITIAL / 2f64.powi(skipped as i32),
                "one halving per skip"
            );
            assert_eq!(scale.good_steps as usize, 16 - skipped);
        }
    }
}

/// A loss scale divides out exactly: bf16 has f32's exponent range, so multiplying the loss by
/// a power of two scales every gradient exactly (no overflow, no subnormals), and the division
/// takes it out again; the step equals the unscaled one bit for bit. (f16's own scale moves
/// gradients out of its subnormals, which changes their rounding: that is what it is for.)
#[test]
fn a_loss_scale_divides_out_exactly() {
    let cfg = config(Precision::Bf16);
    let at = |scale: f64| {
        let mut optim = optimizer(&cfg);
        optim.loss_scale.scale = scale;
        let (m, _) = step(build(&cfg), &mut optim, &cfg);
        trained(&m)
    };
    let (unscaled, scaled) = (at(1.0), at(1024.0));
    assert!(unscaled == scaled, "the scale did not divide out");
    assert!(unscaled != trained(&build(&cfg)), "the step moved the weights");
}

/// A scale at which the f16 gradients overflow (the f32 loss times 2^40 is finite, its f16
/// gradients are not): the step is skipped and the scale halved; the next, at half the scale,
/// still overflows and halves again. Weights, momentum buffers and memory items stay as they
/// were, bit for bit (batch norm's running statistics move in the forward pass, as in PyTorch).
#[test]
fn an_f16_overflow_skips_the_step_and_halves_the_scale() {
    let cfg = config(Precision::F16);
    let mut optim = optimizer(&cfg);
    // A clean step first, so that momentum buffers exist.
    let (model, _) = step(build(&cfg), &mut optim, &cfg);
    let momentum = optim.sgd.into_bytes().unwrap().to_vec();
    let before = trained(&model);
    let huge = 2f64.powi(40);
    optim.loss_scale.scale = huge;
    let (model, parts) = step(model, &mut optim, &cfg);
    assert!(
        parts.iter().all(|v| v.is_finite()),
        "the loss itself is finite: {parts:?}"
    );
    assert_eq!(optim.loss_scale.scale, huge / 2.0);
    assert_eq!(optim.loss_scale.good_steps, 0);
    assert!(trained(&model) == before, "a skipped step moved the weights or items");
    assert!(
        optim.sgd.into_bytes().unwrap().to_vec() == momentum,
        "a skipped step moved the momentum"
    );
    let (model, _) = step(model, &mut optim, &cfg);
    assert_eq!(optim.loss_scale.scale, huge / 4.0);
    assert!(trained(&model) == before);
    // Without a dynamic scale (bf16, f32) an overflowing gradient stops the run instead.
    let bf16 = config(Precision::Bf16);
    let mut fixed = optimizer(&bf16);
    fixed.loss_scale.scale = huge * huge * huge * huge;
    let device = Device::flex().autodiff();
    let e = train_step(
        build(&bf16),
        &mut fixed,
        &bf16,
        &batch(),
        0.01,
        None,
        &device,
        &Group::solo(),
    )
    .expect_err("an overflow without a dynamic scale is an error")
    .to_string();
    assert!(e.contains("non-finite gradient"), "{e}");
}

/// The scale travels with a training state (a resumed f16 run scales as a straight one); a run
/// at another precision resumes with its own fresh scale.
#[test]
fn a_training_state_carries_the_loss_scale() {
    let cfg = config(Precision::F16);
    let device = Device::flex().autodiff();
    let model = build(&cfg);
    let mut optim = optimizer(&cfg);
    optim.loss_scale = LossScale {
        dynamic: true,
        scale: 512.0,
        good_steps: 17,
    };
    let dir = tempfile::tempdir().unwrap();
    let meta = CheckpointMeta::untrained(&cfg);
    checkpoint::save_state(dir.path(), &model, Some(&optim), &meta).unwrap();
    let _drawing = generator_lock();
    let (_, loaded, meta) = checkpoint::load_state(dir.path(), &device, optimizer(&cfg)).unwrap();
    assert_eq!(loaded.loss_scale, optim.loss_scale);
    assert_eq!(meta.loss_scale, Some(optim.loss_scale));
    let bf16 = config(Precision::Bf16);
    let (_, other, _) = checkpoint::load_state(dir.path(), &device, optimizer(&bf16)).unwrap();
    assert_eq!(other.loss_scale, LossScale::NONE);
    assert_eq!(LossScale::for_precision(Precision::F16).scale, loss_scale::INITIAL);
}

#[test]
fn an_unknown_precision_is_refused_naming_the_key() {
    let e = Config::from_toml("[train]\nprecision = \"fp16\"\n", std::path::Path::new("run.toml")).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains("run.toml") && e.contains("precision") && e.contains("bf16"),
        "{e}"
    );
    let ok = Config::from_toml("[train]\nprecision = \"bf16\"\n", std::path::Path::new("run.toml")).unwrap();
    assert_eq!(ok.train.precision, Precision::Bf16);
}
