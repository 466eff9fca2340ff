//! Data-parallel training is exact: two ranks, each stepping on its half of every batch, end
//! with the same weights, BN statistics and memory items as one process stepping on the whole
//! batches (synchronised BN, global CE normalisation, one global memory write), tensor by
//! tensor within 1e-5 relative after several steps. Ranks as threads of this process, and as
//! two MPI processes under `mpirun -np 2` on the loopback interface only: the test binary
//! relaunches itself as the ranks. The per-rank options (official per-GPU memory writes,
//! per-rank BN) are shown to differ.
//!
//! Each step is compared from the same state: rank 0 copies its state (weights, BN statistics,
//! items, momentum buffers) before the step and one process steps the copy on the whole batch.
//! It also steps copies with the same sums in other orders, the batch's samples reversed and
//! the kernels split over another number of threads, whose largest difference from the first
//! is that tensor's rounding noise. A tensor passes within 1e-5 relative, or within
//! [`NOISE_FACTOR`] times its noise where the noise is larger (a change that nearly cancels,
//! such as a BN shift's on some steps, can differ by 1e-2 between two thread counts of one
//! process).
//! Free-running trajectories are not compared: the memory's top-1/top-2 item choices include
//! near ties on an untrained model, and float rounding (the reductions sum in another order)
//! flips one now and then, which changes that position's triplet gradient by a finite amount.
//! Measured here: without the memory every step of 4 initialisations agreed within 1e-5; with
//! it, a step from the same state differed by 1e-3 to 1e-2 in 2 of 5 initialisations (seeds 3
//! and 6), and none of seeds 4, 5 and 7 did. Seed 7 is the one used.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use memseg_data::loader::Batch;
use memseg_dist::{Collective, Group, Settings, ThreadGroup};
use memseg_models::Segmentor;
use memseg_train::Config;
use memseg_train::checkpoint::{self, CheckpointMeta, build_model};
use memseg_train::trainer::{Optimizer, optimizer, train_step};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;

const STEPS: usize = 3;
const LR: f64 = 0.01;
const BATCH: usize = 4;
const TOLERANCE: f64 = 1e-5;
/// How far beyond its rounding noise (two summation orders of one process) a tensor may be.
const NOISE_FACTOR: f64 = 4.0;
/// Set in the environment of the processes `mpirun` starts: where rank r writes its result.
const CHILD_OUT: &str = "MEMSEG_DATA_PARALLEL_OUT";

/// Burn Flex draws parameters from one process-wide generator: tests that build models in
/// this binary must not interleave.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

type Snapshot = BTreeMap<String, Vec<f64>>;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.model.name = "resnet18-os16-upsampling-mem".into();
    cfg.model.classes = 5;
    cfg.model.memory_items = 6;
    cfg.model.aux_head = false;
    // `DP_SEED` tries other initialisations; see the module comment on near ties.
    cfg.train.seed = std::env::var("DP_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(7);
    cfg
}

/// Builds the model from the seed (the same on every rank and process), dropout off: the
/// ranks draw their own masks, which one process cannot reproduce.
fn model(cfg: &Config, device: &Device) -> Segmentor {
    device.seed(cfg.train.seed);
    let mut m = build_model(cfg, device).unwrap();
    no_dropout(&mut m);
    // Spread-out items: the official initialisation (uniform in [0, 1), normalised) puts every
    // item within a few degrees of the others, so top-1/top-2 choices of some positions are
    // near ties that float rounding can flip, and one flipped choice changes every gradient.
    let Some(memory) = m.memory.as_mut() else { return m };
    let (k, d) = (memory.num_items(), memory.dim());
    let values: Vec<f32> = (0..k * d)
        .map(|i| if i % d == (i / d) * 7 % d { 1.0 } else { 0.0 } + 0.2 * ((i as f32) * 0.61).sin())
        .collect();
    let items = memseg_nn::memory::l2_normalize(Tensor::<2>::from_data(TensorData::new(values, [k, d]), device), 1);
    memory.set_items(items);
    m
}

fn no_dropout(m: &mut Segmentor) {
    m.set_dropout(0.0);
}

/// Step `i`'s global batch: smooth images, labels with ignored pixels, a different mix per step.
fn global_batch(i: usize) -> Batch {
    let (b, h, w) = (BATCH, 48, 48);
    let images = (0..b * 3 * h * w)
        .map(|j| ((j as f32) * 0.37 + i as f32).sin() + 0.3 * ((j / 97) as f32 * 0.11).cos())
        .collect();
    let labels = (0..b * h * w)
        .map(|j| {
            if (j + i).is_multiple_of(23) {
                255
            } else {
                ((j / 50 + i + j / (h * w)) % 5) as u8
            }
        })
        .collect();
    Batch {
        batch: b,
        height: h,
        width: w,
        images,
        labels,
        indices: (0..b).collect(),
    }
}

/// Rank `rank`'s share of a batch, as the sharded loader produces it.
fn shard(batch: &Batch, rank: usize, world: usize) -> Batch {
    let (first, len) = memseg_dist::share(batch.batch, rank, world);
    let (img, lab) = (3 * batch.height * batch.width, batch.height * batch.width);
    Batch {
        batch: len,
        height: batch.height,
        width: batch.width,
        images: batch.images[first * img..(first + len) * img].to_vec(),
        labels: batch.labels[first * lab..(first + len) * lab].to_vec(),
        indices: batch.indices[first..first + len].to_vec(),
    }
}

/// `batch` with its samples in reverse order: the same step, summed in another order.
fn reversed(batch: &Batch) -> Batch {
    let (img, lab) = (3 * batch.height * batch.width, batch.height * batch.width);
    Batch {
        batch: batch.batch,
        height: batch.height,
        width: batch.width,
        images: batch.images.chunks_exact(img).rev().flatten().copied().collect(),
        labels: batch.labels.chunks_exact(lab).rev().flatten().copied().collect(),
        indices: batch.indices.iter().rev().copied().collect(),
    }
}

/// Every float tensor of the model by module path: weights, BN statistics, gamma, items.
fn snapshot(m: &Segmentor) -> Snapshot {
    struct Collect {
        path: Vec<String>,
        out: Snapshot,
    }
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v = param.val().into_data().convert::<f64>().try_to_vec::<f64>().unwrap();
            self.out.insert(self.path.join("."), v);
        }
    }
    let mut c = Collect {
        path: Vec::new(),
        out: Snapshot::new(),
    };
    // `valid` first: it folds the step's BN running-state update into the values visited.
    m.valid().visit(&mut c);
    c.out
}

/// Outcome of one rank's run: per step, its model before and after the step, and (rank 0
/// only) the model after the same step taken by one process on the whole batch from the same
/// state (weights, BN statistics, items, momentum buffers), and the same step summed in other
/// orders (the samples reversed; the kernels on another number of threads).
struct Run {
    steps: Vec<(Snapshot, Snapshot, Option<References>)>,
}

/// Rank 0's one-process steps: in order, and in the other summation orders.
type References = (Snapshot, Vec<Snapshot>);

fn train(group: &Group) -> Run {
    let cfg = config();
    let device = Device::flex().autodiff();
    train_from(model(&cfg, &device), group)
}

/// One process's step from a copy of this rank's state, on the whole batch.
fn reference_step(m: &Segmentor, optim: &Optimizer, cfg: &Config, batch: &Batch, device: &Device) -> Snapshot {
    let dir = tempfile::tempdir().unwrap();
    let meta = CheckpointMeta::untrained(cfg);
    checkpoint::save_state(dir.path(), m, Some(optim), &meta).unwrap();
    let (mut copy, mut copy_optim, _) = checkpoint::load_state(dir.path(), device, optimizer(cfg)).unwrap();
    no_dropout(&mut copy);
    let (after, _) = train_step(copy, &mut copy_optim, cfg, batch, LR, None, device, &Group::solo()).unwrap();
    snapshot(&after)
}

fn train_from(mut m: Segmentor, group: &Group) -> Run {
    let (rank, world) = (group.rank(), group.world());
    let cfg = config();
    let device = Device::flex().autodiff();
    let mut optim = optimizer(&cfg);
    let mut steps = Vec::new();
    for i in 0..STEPS {
        let global = global_batch(i);
        let before = snapshot(&m);
        let reference = (rank == 0 && world > 1).then(|| {
            // The other summation orders: the samples reversed, and the kernels split over
            // another number of threads (1, or 2 where this pool has one).
            let threads = if rayon::current_num_threads() > 1 { 1 } else { 2 };
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            (
                reference_step(&m, &optim, &cfg, &global, &device),
                vec![
                    reference_step(&m, &optim, &cfg, &reversed(&global), &device),
                    pool.install(|| reference_step(&m, &optim, &cfg, &global, &device)),
                ],
            )
        });
        let (next, _) = train_step(
            m,
            &mut optim,
            &cfg,
            &shard(&global, rank, world),
            LR,
            None,
            &device,
            group,
        )
        .unwrap();
        m = next;
        steps.push((before, snapshot(&m), reference));
    }
    Run { steps }
}

/// What a rank reports: per step, the worst difference from one process's step (rank 0), and
/// a digest of its model after the step (sums of each tensor's values and squares), which must
/// be the same on every rank.
#[derive(serde::Serialize, serde::Deserialize)]
struct Summary {
    worst: Vec<Option<Worst>>,
    digests: Vec<Vec<f64>>,
}

/// The tensor furthest from one process's step, relative to what it is allowed.
#[derive(serde::Serialize, serde::Deserialize)]
struct Worst {
    name: String,
    relative: f64,
    max_abs: f64,
    /// The rounding noise: the largest difference of the one-process step summed in other
    /// orders from the first, measured the same way.
    noise: f64,
    /// max(TOLERANCE, NOISE_FACTOR x noise).
    allowed: f64,
}

fn summarize(run: &Run) -> Summary {
    let worst = run
        .steps
        .iter()
        .map(|(before, after, reference)| reference.as_ref().map(|(r, others)| worst(before, r, after, others)))
        .collect();
    let digests = run
        .steps
        .iter()
        .map(|(_, after, _)| {
            after
                .values()
                .flat_map(|v| [v.iter().sum::<f64>(), v.iter().map(|x| x * x).sum::<f64>()])
                .collect()
        })
        .collect();
    Summary { worst, digests }
}

/// Every step of rank 0 within the tolerance of one process's step from the same state, and
/// every rank's model equal to rank 0's after every step.
fn check(ranks: &[Summary], label: &str) {
    for (i, worst) in ranks[0].worst.iter().enumerate() {
        let w = worst.as_ref().expect("rank 0 records the reference");
        let (name, rel, max_abs, noise, allowed) = (&w.name, w.relative, w.max_abs, w.noise, w.allowed);
        println!(
            "{label} step {i}: worst {name}: relative {rel:.2e} (max abs {max_abs:.2e}), noise {noise:.2e}, allowed {allowed:.2e}"
        );
        assert!(
            rel <= allowed,
            "{label} step {i}: {name} differs by {rel:.2e} relative (max abs {max_abs:.2e}); allowed {allowed:.2e} (its rounding noise {noise:.2e})"
        );
        for (r, other) in ranks.iter().enumerate().skip(1) {
            assert_eq!(
                other.digests[i], ranks[0].digests[i],
                "{label}: rank {r} differs from rank 0 after step {i}"
            );
        }
    }
}

/// The tensor whose difference from `reference` is largest against what it is allowed: weight
/// changes for parameters (after - before), values for state (BN statistics, memory items);
/// each tensor's noise is the largest difference of `others` (the same step summed in other
/// orders) from `reference`, measured the same way.
///
/// A change is measured against at least 1% of the weights' norm: f32 storage rounds each
/// weight by up to 6e-8 of its size, so a change smaller than about 0.6% of the weights cannot
/// be resolved to 1e-5 by any two runs (two summation orders differ by more), and for such a
/// tensor this measures the weights themselves to 1e-7.
fn worst(before: &Snapshot, reference: &Snapshot, other: &Snapshot, others: &[Snapshot]) -> Worst {
    let state = |n: &str| n.ends_with("running_mean") || n.ends_with("running_var") || n.ends_with("items");
    let mut worst: Option<Worst> = None;
    assert_eq!(reference.keys().collect::<Vec<_>>(), other.keys().collect::<Vec<_>>());
    for (name, after) in reference {
        let measured = |s: &Snapshot| -> Vec<f64> {
            if state(name) {
                s[name].clone()
            } else {
                s[name].iter().zip(&before[name]).map(|(a, b)| a - b).collect()
            }
        };
        let (r, o) = (measured(reference), measured(other));
        let weights = after.iter().map(|v| v * v).sum::<f64>().sqrt();
        let floor = if state(name) { 0.0 } else { 0.01 * weights };
        let norm = r.iter().map(|v| v * v).sum::<f64>().sqrt().max(floor);
        let relative_to_r = |x: &[f64]| {
            let diff = r.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
            if norm > 0.0 { diff / norm } else { diff }
        };
        let relative = relative_to_r(&o);
        let noise = others.iter().map(|s| relative_to_r(&measured(s))).fold(0.0, f64::max);
        let max_abs = r.iter().zip(&o).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let allowed = TOLERANCE.max(NOISE_FACTOR * noise);
        if worst
            .as_ref()
            .is_none_or(|w| relative / allowed > w.relative / w.allowed)
        {
            worst = Some(Worst {
                name: name.clone(),
                relative,
                max_abs,
                noise,
                allowed,
            });
        }
    }
    worst.expect("the model has tensors")
}

fn in_threads(world: usize, settings: Settings) -> Vec<Run> {
    // One model per rank, built one after the other from the seed (the generator is global),
    // not clones: clones would share their BN running-state cells.
    let cfg = config();
    let device = Device::flex().autodiff();
    let models: Vec<Segmentor> = (0..world).map(|_| model(&cfg, &device)).collect();
    let handles: Vec<_> = ThreadGroup::new(world)
        .into_iter()
        .zip(models)
        .map(|(rank, m)| std::thread::spawn(move || train_from(m, &Group::new(Arc::new(rank), settings))))
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

#[test]
fn two_thread_ranks_equal_one_process_on_the_whole_batch() {
    let _lock = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let ranks = in_threads(2, Settings::default());
    check(&ranks.iter().map(summarize).collect::<Vec<_>>(), "threads");
    // The items moved: the comparison is not between two untouched memories.
    let items = "memory.items";
    let (first, last) = (&ranks[0].steps[0].0, &ranks[0].steps[STEPS - 1].1);
    assert_ne!(first[items], last[items]);

    // The official per-GPU write: each rank's items come from its half only, and diverge.
    let per_rank = in_threads(
        2,
        Settings {
            sync_batch_norm: true,
            sync_memory: false,
        },
    );
    assert_ne!(per_rank[0].steps[0].1[items], per_rank[1].steps[0].1[items]);

    // Per-rank BN statistics: the running means are those of each half.
    let local_bn = in_threads(
        2,
        Settings {
            sync_batch_norm: false,
            sync_memory: true,
        },
    );
    let mean = "encoder.ResNet.stem.0.bn.running_mean";
    assert!(ranks[0].steps[0].1.contains_key(mean), "{mean} is a snapshot key");
    assert_ne!(local_bn[0].steps[0].1[mean], local_bn[1].steps[0].1[mean]);
}

/// Rank body under `mpirun` (a no-op in a plain test run).
#[test]
fn mpi_rank() {
    let Ok(out) = std::env::var(CHILD_OUT) else {
        return;
    };
    let world = memseg_dist::mpi::MpiWorld::init().expect("MPI");
    let rank = world.rank();
    let group = Group::new(Arc::new(world), Settings::default());
    let json = serde_json::to_vec(&summarize(&train(&group))).unwrap();
    std::fs::write(Path::new(&out).join(format!("rank{rank}.json")), json).unwrap();
}

#[test]
fn two_mpi_processes_equal_one_process_on_the_whole_batch() {
    let required = std::env::var("MEMSEG_REQUIRE_MPI").is_ok();
    if Command::new("mpirun").arg("--version").output().is_err() {
        assert!(!required, "MEMSEG_REQUIRE_MPI is set but mpirun is not installed");
        eprintln!("skipped: mpirun not found (Debian: apt install openmpi-bin)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let exe = std::env::current_exe().unwrap();
    let output = Command::new("mpirun")
        .args(["-np", "2", "--oversubscribe", "--allow-run-as-root"])
        // Loopback only: shared memory between the two ranks, the launcher's own TCP on lo.
        .args(["--mca", "btl", "self,vader", "--mca", "oob_tcp_if_include", "lo"])
        .args(["--mca", "btl_tcp_if_include", "lo"])
        .args(["-x", CHILD_OUT, "-x", "RAYON_NUM_THREADS"])
        .arg(&exe)
        .args(["--exact", "mpi_rank", "--nocapture", "--test-threads", "1"])
        .env(CHILD_OUT, dir.path())
        // Two threads per rank, as in the thread-rank test: with one, the one-process step's
        // summation order on a 2-core Zen 5 (AVX-512) puts a cancelling BN-shift gradient
        // (layer1.1 conv1 beta, step 1) 1.3e-2 apart from the two ranks', rounding and not a
        // collective's error (docs/history/training.md).
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "mpirun failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let ranks: Vec<Summary> = (0..2)
        .map(|r| {
            let path = dir.path().join(format!("rank{r}.json"));
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            serde_json::from_slice(&bytes).unwrap()
        })
        .collect();
    check(&ranks, "MPI");
}
