//! The runtime's thread team: the parallel loops of every operator run on it.
//!
//! A forward is a chain of short operators (MobileNetV2's int8 layers take 50-500 µs each), and
//! the rayon pool's workers park a few microseconds after they run out of work: on a virtual
//! machine each operator then starts by waking a halted vCPU, which cost 20-30 µs a call and
//! about a tenth of MobileNetV2's forward. The team's workers instead spin for [`spin`] after
//! their last task (then yield, then park), as OpenMP runtimes and ONNX Runtime's pool do by
//! default, so that the next operator finds them awake. `MEMSEG_SPIN_US` sets how long (0:
//! park at once).
//!
//! Each participant (the calling thread and the workers) takes a contiguous share of the tasks
//! first and then steals from the others' shares, so that in the common case the same core
//! handles the same rows from one operator to the next, as in its cache.
//!
//! One forward at a time uses the team; a loop started while another thread holds it runs on
//! rayon instead, and a loop inside a task runs on its own thread.

use rayon::prelude::*;
use std::any::Any;
use std::cell::Cell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long an idle worker stays awake by default.
const DEFAULT_SPIN: Duration = Duration::from_millis(2);
/// Of that, how long it spins before it yields its core between looks.
const BUSY_SPIN: Duration = Duration::from_micros(100);

thread_local! {
    /// Whether this thread is running a task of the team (a nested loop then runs in place).
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
}

/// A participant's share of the tasks: its next one and its end. On its own cache line, as each
/// is taken by atomic increments.
#[repr(align(128))]
struct Share {
    next: AtomicUsize,
    end: usize,
}

/// One parallel loop, on the calling thread's stack while the team runs it.
struct Job<'a> {
    run: &'a (dyn Fn(&mut dyn Iterator<Item = usize>) + Sync),
    shares: Vec<Share>,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

impl Job<'_> {
    /// Participant `me`'s tasks: its own share, then whatever is left of the others'.
    fn tasks(&self, me: usize) -> impl Iterator<Item = usize> + '_ {
        let n = self.shares.len();
        (0..n).flat_map(move |k| {
            let s = &self.shares[(me + k) % n];
            std::iter::from_fn(move || {
                let i = s.next.fetch_add(1, SeqCst);
                (i < s.end).then_some(i)
            })
        })
    }

    /// Runs participant `me`'s tasks; a panic stops every share and is kept for the caller.
    fn take_part(&self, me: usize) {
        IN_TASK.with(|t| t.set(true));
        let result = catch_unwind(AssertUnwindSafe(|| (self.run)(&mut self.tasks(me))));
        IN_TASK.with(|t| t.set(false));
        if let Err(payload) = result {
            for s in &self.shares {
                s.next.store(s.end, SeqCst);
            }
            self.panic
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .get_or_insert(payload);
        }
    }
}

struct Team {
    workers: usize,
    spin: Duration,
    /// The current job (a `*const Job`), valid while `generation` names it and the caller waits.
    job: AtomicUsize,
    generation: AtomicUsize,
    /// Workers done with the current generation.
    finished: AtomicUsize,
    parked: AtomicUsize,
    busy: AtomicBool,
    lock: Mutex<()>,
    wake: Condvar,
}

/// How long idle workers stay awake: `MEMSEG_SPIN_US` (microseconds), else [`DEFAULT_SPIN`].
pub fn spin() -> Duration {
    spin_from(std::env::var("MEMSEG_SPIN_US").ok().as_deref())
}

/// [`spin`] from the variable's value; one that is no number of microseconds is ignored, with
/// a warning.
fn spin_from(value: Option<&str>) -> Duration {
    match value.map(|v| v.trim().parse::<u64>()) {
        None => DEFAULT_SPIN,
        Some(Ok(us)) => Duration::from_micros(us),
        Some(Err(e)) => {
            tracing::warn!(
                "MEMSEG_SPIN_US={:?} is no number of microseconds ({e}): {DEFAULT_SPIN:?}",
                value.unwrap_or("")
            );
            DEFAULT_SPIN
        }
    }
}

/// The team, started on first use with rayon's thread count (`--threads`, RAYON_NUM_THREADS,
/// else every core), less the calling thread; none for one thread.
fn team() -> Option<&'static Team> {
    static TEAM: OnceLock<Option<&'static Team>> = OnceLock::new();
    *TEAM.get_or_init(|| {
        let workers = rayon::current_num_threads().saturating_sub(1);
        if workers == 0 {
            return None;
        }
        let team: &'static Team = Box::leak(Box::new(Team {
            workers,
            spin: spin(),
            job: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            finished: AtomicUsize::new(0),
            parked: AtomicUsize::new(0),
            busy: AtomicBool::new(false),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        }));
        for me in 1..=workers {
            std::thread::Builder::new()
                .name(format!("memseg-team-{me}"))
                .spawn(move || team.work(me))
                .expect("spawning the runtime's worker threads");
        }
        Some(team)
    })
}

impl Team {
    fn work(&self, me: usize) {
        let mut seen = 0;
        loop {
            seen = self.next_generation(seen);
            // SAFETY: the caller of this generation's loop keeps its job alive until every
            // worker has counted itself in `finished`, which this one does only after its part.
            let job = unsafe { &*(self.job.load(SeqCst) as *const Job) };
            job.take_part(me);
            self.finished.fetch_add(1, SeqCst);
        }
    }

    /// Waits for a generation after `seen`: spinning, then yielding, then parked.
    fn next_generation(&self, seen: usize) -> usize {
        let start = Instant::now();
        let mut looks = 0u32;
        loop {
            let g = self.generation.load(SeqCst);
            if g != seen {
                return g;
            }
            looks = looks.wrapping_add(1);
            if !looks.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            let idle = start.elapsed();
            if idle < BUSY_SPIN.min(self.spin) {
                std::hint::spin_loop();
            } else if idle < self.spin {
                std::thread::yield_now();
            } else {
                let mut guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
                self.parked.fetch_add(1, SeqCst);
                while self.generation.load(SeqCst) == seen {
                    guard = self.wake.wait(guard).unwrap_or_else(|e| e.into_inner());
                }
                self.parked.fetch_sub(1, SeqCst);
                return self.generation.load(SeqCst);
            }
        }
    }

    /// Runs `job` on the calling thread and every worker; returns once all are done with it.
    fn run(&self, job: &Job) {
        self.finished.store(0, SeqCst);
        self.job.store(job as *const Job as usize, SeqCst);
        self.generation.fetch_add(1, SeqCst);
        // A worker counts itself parked before it looks at the generation for the last time
        // (both under the lock), so either it sees the new one or it is woken here.
        if self.parked.load(SeqCst) > 0 {
            let _guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
            self.wake.notify_all();
        }
        job.take_part(0);
        let mut looks = 0u32;
        while self.finished.load(SeqCst) < self.workers {
            looks = looks.wrapping_add(1);
            if looks.is_multiple_of(1024) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// Runs `run` over the team with tasks `0..tasks` (each once), handing each participant its
/// tasks as an iterator; the rayon fallback and the nested case hand them out one by one.
fn run_tasks(tasks: usize, run: &(dyn Fn(&mut dyn Iterator<Item = usize>) + Sync)) {
    if tasks == 0 {
        return;
    }
    let nested = IN_TASK.with(|t| t.get());
    let team = team().filter(|_| tasks > 1 && !nested);
    let Some(team) = team else {
        return run(&mut (0..tasks));
    };
    if team.busy.compare_exchange(false, true, SeqCst, SeqCst).is_err() {
        return (0..tasks).into_par_iter().for_each(|i| run(&mut std::iter::once(i)));
    }
    let parts = team.workers + 1;
    let shares = (0..parts)
        .map(|p| Share {
            next: AtomicUsize::new(p * tasks / parts),
            end: (p + 1) * tasks / parts,
        })
        .collect();
    let job = Job {
        run,
        shares,
        panic: Mutex::new(None),
    };
    team.run(&job);
    team.busy.store(false, SeqCst);
    if let Some(payload) = job.panic.into_inner().unwrap_or_else(|e| e.into_inner()) {
        resume_unwind(payload);
    }
}

/// `f(i)` for every `i` in `0..tasks`, in parallel.
pub(crate) fn for_each(tasks: usize, f: impl Fn(usize) + Sync) {
    run_tasks(tasks, &|it: &mut dyn Iterator<Item = usize>| it.for_each(&f));
}

/// `f(state, i)` for every `i` in `0..tasks`, each thread with its own `state` from `init`
/// (made when it takes its first task).
pub(crate) fn for_each_init<S>(tasks: usize, init: impl Fn() -> S + Sync, f: impl Fn(&mut S, usize) + Sync) {
    run_tasks(tasks, &|it: &mut dyn Iterator<Item = usize>| {
        let mut state = None;
        for i in it {
            f(state.get_or_insert_with(&init), i);
        }
    });
}

/// A slice that tasks write in disjoint chunks.
struct SharedSlice<T>(*mut T, usize);
// SAFETY: the chunks handed out are disjoint (see `chunks_mut`), so tasks on different threads
// never touch the same element.
unsafe impl<T: Send> Sync for SharedSlice<T> {}

/// `f(index, chunk)` for `data`'s chunks of `size` elements (the last one shorter), in
/// parallel, as rayon's `par_chunks_mut(size).enumerate()`.
pub(crate) fn chunks_mut<T: Send>(data: &mut [T], size: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    assert!(size > 0, "chunks of no elements");
    let shared = SharedSlice(data.as_mut_ptr(), data.len());
    let shared = &shared;
    for_each(data.len().div_ceil(size), |i| {
        let start = i * size;
        let len = size.min(shared.1 - start);
        // SAFETY: chunk i covers start..start + len inside the slice, and no other task
        // (another i) overlaps it; the slice is borrowed mutably for the whole call.
        f(i, unsafe { std::slice::from_raw_parts_mut(shared.0.add(start), len) });
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spin_time_comes_from_the_variable() {
        assert_eq!(spin_from(None), DEFAULT_SPIN);
        assert_eq!(spin_from(Some("0")), Duration::ZERO);
        assert_eq!(spin_from(Some(" 500 ")), Duration::from_micros(500));
        assert_eq!(spin_from(Some("fast")), DEFAULT_SPIN);
    }

    #[test]
    fn every_task_runs_once() {
        for tasks in [0usize, 1, 2, 3, 7, 64, 1000] {
            let counts: Vec<AtomicUsize> = (0..tasks).map(|_| AtomicUsize::new(0)).collect();
            for_each(tasks, |i| {
                counts[i].fetch_add(1, SeqCst);
            });
            assert!(counts.iter().all(|c| c.load(SeqCst) == 1), "{tasks} tasks");
        }
    }

    #[test]
    fn chunks_cover_the_slice_and_nested_loops_run() {
        let mut data = vec![0usize; 1003];
        chunks_mut(&mut data, 10, |i, chunk| {
            // A loop inside a task runs on that thread.
            for_each(chunk.len(), |_| {});
            for (j, v) in chunk.iter_mut().enumerate() {
                *v += i * 10 + j + 1;
            }
        });
        assert!(data.iter().enumerate().all(|(i, &v)| v == i + 1));
    }

    #[test]
    fn state_is_per_thread_and_loops_from_many_threads_complete() {
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| {
                    for _ in 0..50 {
                        let total = AtomicUsize::new(0);
                        for_each_init(
                            100,
                            || 0usize,
                            |seen, i| {
                                *seen += 1;
                                total.fetch_add(i, SeqCst);
                            },
                        );
                        assert_eq!(total.load(SeqCst), 4950);
                    }
                });
            }
        });
    }

    #[test]
    fn a_panicking_task_reaches_the_caller() {
        let result = catch_unwind(|| {
            for_each(64, |i| {
                if i == 40 {
                    panic!("task 40");
                }
            })
        });
        let payload = result.expect_err("the task's panic");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"task 40"));
        // The team still runs loops after it.
        let n = AtomicUsize::new(0);
        for_each(64, |_| {
            n.fetch_add(1, SeqCst);
        });
        assert_eq!(n.load(SeqCst), 64);
    }
}
