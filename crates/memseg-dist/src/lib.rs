//! Collectives for data-parallel training.
//!
//! Every reduction memseg's training needs goes through one [`Collective`]: a sum all-reduce
//! over `f64` host buffers, plus the maximum built from it (each rank writes its values in its
//! own slot, the slots are summed, then the maximum is taken), because device collectives such
//! as NCCL in Burn only offer sum and mean. Implementations: [`Solo`] (one process),
//! [`ThreadGroup`] (ranks as threads of one process) and [`mpi::MpiWorld`] (processes started by
//! `mpirun` or `srun`, one per device or CPU socket).
//!
//! The collective of the running thread is installed with [`install`]; model code asks
//! [`current`] and its [`Settings`] what to synchronise.

pub mod mpi;
mod threads;

pub use threads::{Aborter, ThreadGroup};

use std::cell::RefCell;
use std::rc::Rc;

/// A group of ranks that reduce host buffers together. Every rank must issue the same calls,
/// with the same lengths, in the same order.
pub trait Collective {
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

struct Installed {
    collective: Rc<dyn Collective>,
    settings: Settings,
}

thread_local! {
    static CURRENT: RefCell<Option<Installed>> = const { RefCell::new(None) };
}

/// Makes `collective` the running thread's collective until the guard drops.
pub fn install(collective: Rc<dyn Collective>, settings: Settings) -> InstallGuard {
    let previous = CURRENT.with(|c| c.replace(Some(Installed { collective, settings })));
    InstallGuard { previous }
}

/// Restores the previously installed collective when dropped.
pub struct InstallGuard {
    previous: Option<Installed>,
}

impl Drop for InstallGuard {
    fn drop(&mut self) {
        let previous = self.previous.take();
        CURRENT.with(|c| *c.borrow_mut() = previous);
    }
}

/// The running thread's collective ([`Solo`] when none is installed).
pub fn current() -> Rc<dyn Collective> {
    CURRENT.with(|c| {
        c.borrow()
            .as_ref()
            .map(|i| i.collective.clone())
            .unwrap_or_else(|| Rc::new(Solo))
    })
}

/// The running thread's settings; only meaningful when [`world`] > 1.
pub fn settings() -> Settings {
    CURRENT.with(|c| c.borrow().as_ref().map(|i| i.settings).unwrap_or_default())
}

/// Number of ranks of the running thread's collective.
pub fn world() -> usize {
    CURRENT.with(|c| c.borrow().as_ref().map_or(1, |i| i.collective.world()))
}

/// Rank of the running thread's collective.
pub fn rank() -> usize {
    CURRENT.with(|c| c.borrow().as_ref().map_or(0, |i| i.collective.rank()))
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
    fn install_is_scoped() {
        assert_eq!(world(), 1);
        let group = ThreadGroup::new(1).pop().unwrap();
        {
            let _g = install(Rc::new(group), Settings::default());
            assert_eq!(world(), 1);
            assert!(settings().sync_memory);
        }
        assert_eq!(rank(), 0);
    }
}
