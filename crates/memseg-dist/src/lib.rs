//! Collectives for data-parallel training.
//!
//! Every reduction memseg's training needs goes through one [`Collective`]: a sum all-reduce
//! over `f64` host buffers, plus the maximum built from it (each rank writes its values in its
//! own slot, the slots are summed, then the maximum is taken), because device collectives such
//! as NCCL in Burn only offer sum and mean. Implementations: [`Solo`] (one process),
//! [`ThreadGroup`] (ranks as threads of one process) and [`mpi::MpiWorld`] (processes started by
//! `mpirun` or `srun`, one per device or CPU socket).
//!
//! What a training step synchronises travels as a [`Group`] (a collective and its [`Settings`]),
//! an argument of every function that reduces across ranks: the trainer holds one, the model's
//! training forward and the gradient all-reduce take it.

pub mod mpi;
mod threads;

pub use threads::{Aborter, ThreadGroup};

use std::fmt;
use std::sync::Arc;

/// A group of ranks that reduce host buffers together. Every rank must issue the same calls,
/// with the same lengths, in the same order. `Send + Sync` because the reductions of a backward
/// pass are recorded in Burn's autodiff graph, whose operations must be.
pub trait Collective: Send + Sync {
    fn rank(&self) -> usize;
    fn world(&self) -> usize;
    /// Element-wise sum over all ranks, in place; every rank gets the same result.
    fn all_reduce_sum(&self, buf: &mut [f64]);

    /// Element-wise maximum over all ranks, through the sum: rank r fills slot r of a
    /// world x len buffer with its values (zeros elsewhere), the slots are summed, and each rank
    /// takes the maximum over the slots.
    fn all_reduce_max(&self, buf: &mut [f64]) {
        let (n, world, rank) = (buf.len(), self.world(), self.rank());
        if world == 1 {
            return;
        }
        let mut slots = vec![0.0; n * world];
        slots[rank * n..(rank + 1) * n].copy_from_slice(buf);
        self.all_reduce_sum(&mut slots);
        for (i, v) in buf.iter_mut().enumerate() {
            *v = (0..world).map(|r| slots[r * n + i]).fold(f64::NEG_INFINITY, f64::max);
        }
    }

    /// Waits until every rank has arrived.
    fn barrier(&self) {
        self.all_reduce_sum(&mut [0.0]);
    }
}

/// A single process: every reduction is the identity.
#[derive(Debug, Default, Clone, Copy)]
pub struct Solo;

impl Collective for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn world(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, _buf: &mut [f64]) {}
}

/// What a data-parallel step synchronises beyond the gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Settings {
    /// Batch-norm statistics over the global batch (SyncBN) instead of each rank's share.
    pub sync_batch_norm: bool,
    /// One memory write from the global batch, so that every rank holds the same items, instead
    /// of each rank writing from its own share (the official code's per-GPU behaviour).
    pub sync_memory: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            sync_batch_norm: true,
            sync_memory: true,
        }
    }
}

/// A collective and what it synchronises: what the data-parallel parts of a training step take.
#[derive(Clone)]
pub struct Group {
    collective: Arc<dyn Collective>,
    settings: Settings,
}

impl Group {
    pub fn new(collective: Arc<dyn Collective>, settings: Settings) -> Self {
        Self { collective, settings }
    }

    /// One process: every reduction is the identity.
    pub fn solo() -> Self {
        Self::new(Arc::new(Solo), Settings::default())
    }

    pub fn rank(&self) -> usize {
        self.collective.rank()
    }

    pub fn world(&self) -> usize {
        self.collective.world()
    }

    pub fn settings(&self) -> Settings {
        self.settings
    }

    /// Batch-norm statistics over the global batch: several ranks and SyncBN on.
    pub fn syncs_batch_norm(&self) -> bool {
        self.world() > 1 && self.settings.sync_batch_norm
    }

    /// One memory write from the global batch: several ranks and `sync_memory` on.
    pub fn writes_memory_globally(&self) -> bool {
        self.world() > 1 && self.settings.sync_memory
    }

    pub fn all_reduce_sum(&self, buf: &mut [f64]) {
        self.collective.all_reduce_sum(buf);
    }

    pub fn all_reduce_max(&self, buf: &mut [f64]) {
        self.collective.all_reduce_max(buf);
    }

    pub fn barrier(&self) {
        self.collective.barrier();
    }
}

impl Default for Group {
    fn default() -> Self {
        Self::solo()
    }
}

impl fmt::Debug for Group {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Group")
            .field("rank", &self.rank())
            .field("world", &self.world())
            .field("settings", &self.settings)
            .finish()
    }
}

/// `(first, len)` of rank `rank`'s share of `total` items split over `world` ranks: contiguous,
/// the first `total % world` ranks one larger.
pub fn share(total: usize, rank: usize, world: usize) -> (usize, usize) {
    let (base, extra) = (total / world, total % world);
    (rank * base + rank.min(extra), base + usize::from(rank < extra))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_cover_the_range_in_order() {
        for total in [0, 1, 7, 8] {
            for world in 1..4 {
                let mut next = 0;
                for r in 0..world {
                    let (first, len) = share(total, r, world);
                    assert_eq!(first, next);
                    next += len;
                }
                assert_eq!(next, total);
            }
        }
    }

    #[test]
    fn a_group_says_what_it_synchronises() {
        let solo = Group::solo();
        assert_eq!((solo.rank(), solo.world()), (0, 1));
        assert!(
            !solo.syncs_batch_norm() && !solo.writes_memory_globally(),
            "one rank syncs nothing"
        );
        let ranks = ThreadGroup::new(2);
        let settings = Settings {
            sync_batch_norm: false,
            sync_memory: true,
        };
        let group = Group::new(Arc::new(ranks.into_iter().nth(1).unwrap()), settings);
        assert_eq!((group.rank(), group.world()), (1, 2));
        assert!(!group.syncs_batch_norm() && group.writes_memory_globally());
    }
}
