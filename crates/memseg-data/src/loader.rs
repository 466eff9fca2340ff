//! Batches for training and evaluation: decoding and augmentation in parallel worker threads
//! (rayon), a bounded prefetch queue, and seeded, order-independent randomness so that a run is
//! reproducible whatever the thread timing.

use crate::augment::{AugmentConfig, Example, normalize_chw, train_augment};
use crate::dataset::SegDataset;
use anyhow::Result;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, sync_channel};

/// A batch in the layout the networks take: images B x 3 x H x W (normalised), labels B x H x W.
#[derive(Clone, Debug)]
pub struct Batch {
    pub batch: usize,
    pub height: usize,
    pub width: usize,
    pub images: Vec<f32>,
    pub labels: Vec<u8>,
    /// Dataset indices of the samples.
    pub indices: Vec<usize>,
}

/// The sample order of one epoch: a seeded shuffle of all indices.
pub fn epoch_order(len: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    order.shuffle(&mut rng);
    order
}

/// Decodes and augments the samples `indices` into one batch. Sample `j` of the epoch uses a
/// generator seeded by (seed, epoch, position), so results do not depend on thread timing.
pub fn make_train_batch(
    ds: &SegDataset,
    indices: &[usize],
    aug: &AugmentConfig,
    seed: u64,
    epoch: usize,
    first_position: usize,
) -> Result<Batch> {
    let examples: Vec<Example> = indices
        .par_iter()
        .enumerate()
        .map(|(j, &i)| -> Result<Example> {
            let d = ds.load(i)?;
            let ex = Example::from_rgb(&d.image, d.labels);
            let mut rng = ChaCha8Rng::seed_from_u64(
                seed.wrapping_mul(31)
                    .wrapping_add(epoch as u64 * 1_000_003)
                    .wrapping_add((first_position + j) as u64),
            );
            Ok(train_augment(&ex, aug, &mut rng))
        })
        .collect::<Result<_>>()?;
    Ok(stack(examples, indices.to_vec()))
}

fn stack(examples: Vec<Example>, indices: Vec<usize>) -> Batch {
    let (h, w) = (examples[0].height, examples[0].width);
    let mut images = Vec::with_capacity(examples.len() * 3 * h * w);
    let mut labels = Vec::with_capacity(examples.len() * h * w);
    for ex in &examples {
        assert_eq!((ex.height, ex.width), (h, w), "batch members must share a size");
        images.extend(normalize_chw(ex));
        labels.extend_from_slice(&ex.labels);
    }
    Batch {
        batch: examples.len(),
        height: h,
        width: w,
        images,
        labels,
        indices,
    }
}

/// A background producer of training batches for one epoch, at most `prefetch` ahead.
pub struct TrainLoader {
    rx: Receiver<Result<Batch>>,
}

impl TrainLoader {
    /// Starts producing the batches of `epoch`, skipping the first `skip_batches` (resume).
    pub fn spawn(
        ds: Arc<SegDataset>,
        aug: AugmentConfig,
        batch_size: usize,
        seed: u64,
        epoch: usize,
        skip_batches: usize,
        prefetch: usize,
    ) -> Self {
        Self::spawn_in(None, ds, aug, batch_size, seed, epoch, skip_batches, prefetch)
    }

    /// [`TrainLoader::spawn`] for data-parallel rank `rank` of `world`: every batch is this
    /// rank's contiguous share of the global batch, decoded and augmented exactly as in the
    /// global batch (the same per-position seeds).
    #[allow(clippy::too_many_arguments)]
    pub fn spawn_shard(
        ds: Arc<SegDataset>,
        aug: AugmentConfig,
        batch_size: usize,
        seed: u64,
        epoch: usize,
        skip_batches: usize,
        prefetch: usize,
        shard: (usize, usize),
    ) -> Self {
        Self::start(None, ds, aug, batch_size, seed, epoch, skip_batches, prefetch, shard)
    }

    /// [`TrainLoader::spawn`] with the decoding and augmentation run on `pool` (rayon's global
    /// pool when `None`), e.g. to measure throughput per thread count.
    #[allow(clippy::too_many_arguments)]
    pub fn spawn_in(
        pool: Option<Arc<rayon::ThreadPool>>,
        ds: Arc<SegDataset>,
        aug: AugmentConfig,
        batch_size: usize,
        seed: u64,
        epoch: usize,
        skip_batches: usize,
        prefetch: usize,
    ) -> Self {
        Self::start(pool, ds, aug, batch_size, seed, epoch, skip_batches, prefetch, (0, 1))
    }

    #[allow(clippy::too_many_arguments)]
    fn start(
        pool: Option<Arc<rayon::ThreadPool>>,
        ds: Arc<SegDataset>,
        aug: AugmentConfig,
        batch_size: usize,
        seed: u64,
        epoch: usize,
        skip_batches: usize,
        prefetch: usize,
        (rank, world): (usize, usize),
    ) -> Self {
        let (first, len) = memseg_dist::share(batch_size, rank, world);
        let (tx, rx) = sync_channel(prefetch.max(1));
        std::thread::spawn(move || {
            let produce = || {
                let order = epoch_order(ds.len(), seed, epoch);
                // Drop the last incomplete batch, as the official loader (drop_last=True).
                for (b, chunk) in order.chunks_exact(batch_size).enumerate().skip(skip_batches) {
                    let part = &chunk[first..first + len];
                    let batch = make_train_batch(&ds, part, &aug, seed, epoch, b * batch_size + first);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        return;
                    }
                }
            };
            match &pool {
                Some(p) => p.install(produce),
                None => produce(),
            }
        });
        Self { rx }
    }

    /// The next batch, or `None` at the end of the epoch.
    pub fn next_batch(&self) -> Option<Result<Batch>> {
        self.rx.recv().ok()
    }
}

/// Number of full batches per epoch.
pub fn batches_per_epoch(len: usize, batch_size: usize) -> usize {
    len / batch_size
}
