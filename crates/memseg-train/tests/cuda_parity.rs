//! The CUDA backend against the CPU (Flex): the same weights give the same eval logits, and one
//! training step the same losses and weight changes. Built only with `--features cuda`; run on a
//! GPU by tools/gpu/check.sh. GPU matmuls may use TF32 or another summation order, hence the
//! tolerances (relative per tensor): 1e-3 for logits and losses, 1e-2 for weight changes.
#![cfg(feature = "cuda")]

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use memseg_train::Config;
use memseg_train::checkpoint::{self, CheckpointMeta, build_model};
use memseg_train::trainer::{optimizer, train_step};

mod common;
use common::{batch, snapshot, values};

fn relative(a: &[f64], b: &[f64]) -> (f64, f64) {
    let norm = b.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-30);
    let diff = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt();
    let max_abs = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    (diff / norm, max_abs)
}

/// Whether a GPU is here to test on. Builds with `cuda` run everywhere (CI has no GPU);
/// tools/gpu/check.sh sets MEMSEG_REQUIRE_GPU so that a GPU machine fails instead of skipping.
fn gpu_present() -> bool {
    if std::path::Path::new("/proc/driver/nvidia").exists() {
        return true;
    }
    assert!(
        std::env::var_os("MEMSEG_REQUIRE_GPU").is_none(),
        "MEMSEG_REQUIRE_GPU is set but this machine has no NVIDIA driver (/proc/driver/nvidia)"
    );
    eprintln!("skipped: no NVIDIA driver on this machine");
    false
}

#[test]
fn cuda_matches_the_cpu() {
    if !gpu_present() {
        return;
    }
    for name in ["mobilenetv2-os16-upsampling-mem", "resnet18-os16-deeplabv3-mem"] {
        let mut cfg = Config::default();
        cfg.model.name = name.into();
        cfg.model.classes = 5;
        cfg.model.memory_items = 5;
        let cpu = Device::flex().autodiff();
        cpu.seed(1);
        let mut model = build_model(&cfg, &cpu).unwrap();
        // Dropout off: the two devices draw different masks.
        model.set_dropout(0.0);
        let dir = tempfile::tempdir().unwrap();
        let meta = CheckpointMeta::untrained(&cfg);
        checkpoint::save(dir.path(), &model, &meta).unwrap();
        let gpu = Device::cuda(0).autodiff();
        let (mut on_gpu, _) = checkpoint::load(dir.path(), &gpu).unwrap();
        on_gpu.set_dropout(0.0);

        let x = |d: &Device| {
            Tensor::<4>::from_data(
                TensorData::new(
                    (0..3 * 64 * 64)
                        .map(|i| ((i as f32) * 0.11).cos())
                        .collect::<Vec<f32>>(),
                    [1, 3, 64, 64],
                ),
                d,
            )
        };
        let (lc, lg) = (
            values(model.valid().forward(x(&Device::flex()))),
            values(on_gpu.valid().forward(x(&Device::cuda(0)))),
        );
        let (rel, max_abs) = relative(&lg, &lc);
        println!("{name}: eval logits relative {rel:.2e}, max abs {max_abs:.2e}");
        assert!(rel < 1e-3, "{name}: eval logits differ by {rel:.2e}");

        let before = snapshot(&model);
        let (mc, pc) = train_step(
            model,
            &mut optimizer(&cfg),
            &cfg,
            &batch(),
            0.01,
            None,
            &cpu,
            &memseg_dist::Group::solo(),
        )
        .unwrap();
        let (mg, pg) = train_step(
            on_gpu,
            &mut optimizer(&cfg),
            &cfg,
            &batch(),
            0.01,
            None,
            &gpu,
            &memseg_dist::Group::solo(),
        )
        .unwrap();
        let (pc, pg) = (pc.to_array(), pg.to_array());
        let (rel, _) = relative(&pg, &pc);
        println!("{name}: losses {pc:?} (CPU) {pg:?} (GPU), relative {rel:.2e}");
        assert!(rel < 1e-3, "{name}: losses differ by {rel:.2e}");
        let (sc, sg) = (snapshot(&mc), snapshot(&mg));
        let mut worst = (String::new(), 0.0);
        for (k, after) in &sc {
            let dc: Vec<f64> = after.iter().zip(&before[k]).map(|(a, b)| a - b).collect();
            let dg: Vec<f64> = sg[k].iter().zip(&before[k]).map(|(a, b)| a - b).collect();
            if dc.iter().any(|v| *v != 0.0) {
                let (rel, _) = relative(&dg, &dc);
                if rel > worst.1 {
                    worst = (k.clone(), rel);
                }
            }
        }
        println!("{name}: worst weight change {} relative {:.2e}", worst.0, worst.1);
        assert!(
            worst.1 < 1e-2,
            "{name}: {} changed differently ({:.2e})",
            worst.0,
            worst.1
        );
    }
}

/// SyncBN and the memory's global write on CUDA ranks: two thread ranks sharing the GPU, each
/// stepping on its half of a batch, end one step where one rank stepping on the whole batch
/// does, per tensor within 1e-3 (GPU reductions sum in another order), and both ranks agree.
#[test]
fn two_cuda_ranks_equal_one_on_the_whole_batch() {
    use memseg_dist::{Group, Settings, ThreadGroup};
    if !gpu_present() {
        return;
    }
    let mut cfg = Config::default();
    cfg.model.name = "mobilenetv2-os16-upsampling-mem".into();
    cfg.model.classes = 5;
    cfg.model.memory_items = 5;
    let cpu = Device::flex().autodiff();
    cpu.seed(2);
    let mut model = build_model(&cfg, &cpu).unwrap();
    model.set_dropout(0.0);
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(dir.path(), &model, &CheckpointMeta::untrained(&cfg)).unwrap();
    let gpu = Device::cuda(0).autodiff();
    let load = || {
        let (mut m, _) = checkpoint::load(dir.path(), &gpu).unwrap();
        m.set_dropout(0.0);
        m
    };
    let whole = batch();
    let half = |rank: usize| {
        let (img, lab) = (3 * whole.height * whole.width, whole.height * whole.width);
        memseg_data::loader::Batch {
            batch: 1,
            height: whole.height,
            width: whole.width,
            images: whole.images[rank * img..(rank + 1) * img].to_vec(),
            labels: whole.labels[rank * lab..(rank + 1) * lab].to_vec(),
            indices: vec![rank],
        }
    };
    let before = snapshot(&model);
    let (alone, _) = train_step(
        load(),
        &mut optimizer(&cfg),
        &cfg,
        &whole,
        0.01,
        None,
        &gpu,
        &memseg_dist::Group::solo(),
    )
    .unwrap();
    let alone = snapshot(&alone);
    let models = [load(), load()];
    let ranks: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = ThreadGroup::new(2)
            .into_iter()
            .zip(models)
            .enumerate()
            .map(|(r, (rank, m))| {
                let (cfg, gpu, shard) = (&cfg, &gpu, half(r));
                scope.spawn(move || {
                    let group = Group::new(std::sync::Arc::new(rank), Settings::default());
                    let (m, _) = train_step(m, &mut optimizer(cfg), cfg, &shard, 0.01, None, gpu, &group).unwrap();
                    snapshot(&m)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut worst = (String::new(), 0.0);
    for (k, after) in &alone {
        let state = k.ends_with("running_mean") || k.ends_with("running_var") || k.ends_with("items");
        let change = |s: &[f64]| -> Vec<f64> {
            if state {
                s.to_vec()
            } else {
                s.iter().zip(&before[k]).map(|(a, b)| a - b).collect()
            }
        };
        let (rel, _) = relative(&change(&ranks[0][k]), &change(after));
        if rel > worst.1 {
            worst = (k.clone(), rel);
        }
        let (between, _) = relative(&ranks[1][k], &ranks[0][k]);
        assert!(
            between < 1e-6,
            "{k}: the two ranks hold different values ({between:.2e})"
        );
    }
    println!("two CUDA ranks: worst {} relative {:.2e}", worst.0, worst.1);
    assert!(
        worst.1 < 1e-3,
        "{} differs from one rank's step by {:.2e}",
        worst.0,
        worst.1
    );
}
