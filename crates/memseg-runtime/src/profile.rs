//! Per-operator timing of the runtime, off until [`enable`] (the CLI turns it on when
//! `MEMSEG_RUNTIME_PROFILE` is set): `take_report()` lists the time spent per operator kind (what
//! `memseg bench` prints then).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);

/// Times every operator from now on, for this process.
pub fn enable() {
    ON.store(true, Ordering::Relaxed);
}

fn enabled() -> bool {
    ON.load(Ordering::Relaxed)
}

fn table() -> &'static Mutex<BTreeMap<String, (f64, usize)>> {
    static T: OnceLock<Mutex<BTreeMap<String, (f64, usize)>>> = OnceLock::new();
    T.get_or_init(|| Mutex::new(BTreeMap::new()))
}

/// Runs `f`, adding its time to `kind` when profiling is on.
pub fn timed<T>(kind: impl FnOnce() -> String, f: impl FnOnce() -> T) -> T {
    if !enabled() {
        return f();
    }
    let t = Instant::now();
    let out = f();
    let mut m = table().lock().expect("profile table");
    let e = m.entry(kind()).or_insert((0.0, 0));
    e.0 += t.elapsed().as_secs_f64();
    e.1 += 1;
    out
}

/// The accumulated (kind, seconds, calls), largest first, and clears them.
pub fn take_report() -> Vec<(String, f64, usize)> {
    let mut m = table().lock().expect("profile table");
    let mut v: Vec<(String, f64, usize)> = std::mem::take(&mut *m)
        .into_iter()
        .map(|(k, (s, n))| (k, s, n))
        .collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1));
    v
}
