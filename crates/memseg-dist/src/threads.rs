//! Ranks as threads of one process (tests, and several devices driven from one process).

use crate::Collective;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};

struct Round {
    slots: Vec<Option<Vec<f64>>>,
    result: Vec<f64>,
    /// Ranks yet to copy the result of a finished round out; 0 while a round fills.
    readers: usize,
    generation: u64,
}

struct Shared {
    round: Mutex<Round>,
    changed: Condvar,
    /// The first rank that gave up (`usize::MAX`: none); the others would wait for it forever.
    aborted_by: AtomicUsize,
}

/// One rank of a group of threads. [`ThreadGroup::new`] makes all of them; move each to its
/// thread. Sums are taken in rank order, so results do not depend on arrival order.
pub struct ThreadGroup {
    rank: usize,
    world: usize,
    shared: Arc<Shared>,
}

impl ThreadGroup {
    /// The `world` ranks of a new group, rank 0 first.
    pub fn new(world: usize) -> Vec<ThreadGroup> {
        assert!(world > 0, "a group needs at least one rank");
        let shared = Arc::new(Shared {
            round: Mutex::new(Round {
                slots: vec![None; world],
                result: Vec::new(),
                readers: 0,
                generation: 0,
            }),
            changed: Condvar::new(),
            aborted_by: AtomicUsize::new(NOT_ABORTED),
        });
        (0..world)
            .map(|rank| ThreadGroup {
                rank,
                world,
                shared: shared.clone(),
            })
            .collect()
    }
}

impl ThreadGroup {
    /// A handle with which this rank, once it has failed, aborts the group from outside the
    /// reductions.
    pub fn aborter(&self) -> Aborter {
        Aborter {
            shared: self.shared.clone(),
            rank: self.rank,
        }
    }
}

const NOT_ABORTED: usize = usize::MAX;

/// Ends a group: every rank waiting in, or later entering, a reduction panics with a message
/// saying another rank failed, instead of waiting forever.
#[derive(Clone)]
pub struct Aborter {
    shared: Arc<Shared>,
    rank: usize,
}

impl Aborter {
    pub fn abort(&self) {
        // Only the first failure is recorded: later ones are ranks stopped by it.
        let _ = self
            .shared
            .aborted_by
            .compare_exchange(NOT_ABORTED, self.rank, Ordering::SeqCst, Ordering::SeqCst);
        let _round = self.shared.round.lock();
        self.shared.changed.notify_all();
    }

    /// The rank whose failure aborted the group, if one did.
    pub fn aborted_by(&self) -> Option<usize> {
        Some(self.shared.aborted_by.load(Ordering::SeqCst)).filter(|&r| r != NOT_ABORTED)
    }
}

fn check_aborted(shared: &Shared) {
    if shared.aborted_by.load(Ordering::SeqCst) != NOT_ABORTED {
        panic!("another data-parallel rank failed; this rank stops too");
    }
}

impl Collective for ThreadGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world(&self) -> usize {
        self.world
    }

    fn all_reduce_sum(&self, buf: &mut [f64]) {
        let shared = &self.shared;
        check_aborted(shared);
        let mut round = shared.round.lock().expect("collective lock");
        // Wait for the previous round's readers to finish.
        while round.readers > 0 {
            round = shared.changed.wait(round).expect("collective lock");
            check_aborted(shared);
        }
        let generation = round.generation;
        round.slots[self.rank] = Some(buf.to_vec());
        if round.slots.iter().all(Option::is_some) {
            let mut sum = vec![0.0; buf.len()];
            for slot in round.slots.iter_mut() {
                let values = slot.take().expect("filled slot");
                assert_eq!(values.len(), sum.len(), "ranks reduced buffers of different lengths");
                for (s, v) in sum.iter_mut().zip(values) {
                    *s += v;
                }
            }
            round.result = sum;
            round.readers = self.world;
            round.generation += 1;
            shared.changed.notify_all();
        } else {
            while round.generation == generation {
                round = shared.changed.wait(round).expect("collective lock");
                check_aborted(shared);
            }
        }
        buf.copy_from_slice(&round.result);
        round.readers -= 1;
        if round.readers == 0 {
            shared.changed.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_aborted_group_releases_its_waiting_ranks() {
        let mut ranks = ThreadGroup::new(2);
        let aborter = ranks[0].aborter();
        let waiting = ranks.pop().unwrap();
        let h = std::thread::spawn(move || waiting.all_reduce_sum(&mut [1.0]));
        std::thread::sleep(std::time::Duration::from_millis(50));
        aborter.abort();
        let err = h.join().unwrap_err();
        let msg = err.downcast_ref::<&str>().copied().unwrap_or_default();
        assert!(msg.contains("another data-parallel rank failed"), "{msg}");
    }

    #[test]
    fn sums_and_maxima_agree_on_every_rank() {
        let handles: Vec<_> = ThreadGroup::new(3)
            .into_iter()
            .map(|g| {
                std::thread::spawn(move || {
                    let mut out = Vec::new();
                    for round in 0..50 {
                        let r = g.rank() as f64;
                        let mut s = [r, round as f64, 1.0];
                        g.all_reduce_sum(&mut s);
                        let mut m = [r, -r, (round as f64) * r];
                        g.all_reduce_max(&mut m);
                        out.push((s, m));
                    }
                    out
                })
            })
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        for (round, (s, m)) in results[0].iter().enumerate() {
            assert_eq!(*s, [3.0, 3.0 * round as f64, 3.0]);
            assert_eq!(*m, [2.0, 0.0, 2.0 * round as f64]);
        }
        assert!(results.iter().all(|r| *r == results[0]));
    }
}
