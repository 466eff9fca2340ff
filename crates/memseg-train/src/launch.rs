//! Data-parallel training over several devices of one machine: one thread per device, its
//! reductions through the host (`memseg_nn::dist::ThreadGroup`). Across machines, `mpirun` starts
//! one process per device instead, and each calls [`crate::trainer::train`].

use crate::config::Config;
use crate::trainer::{TrainOptions, TrainResult, train};
use anyhow::{Result, bail};
use std::path::Path;

/// Trains `cfg` into `run_dir` with one rank per entry of `per_rank` (rank i with options i,
/// its device among them), as [`train`] does with one. A rank that fails or panics aborts the
/// group, whose other ranks would wait for it in their next reduction forever; the error
/// returned is that of the rank that failed first, else rank 0's result.
pub fn train_data_parallel(cfg: &Config, run_dir: &Path, per_rank: Vec<TrainOptions>) -> Result<TrainResult> {
    if per_rank.is_empty() {
        bail!("data-parallel training needs at least one device");
    }
    let group = memseg_nn::dist::ThreadGroup::new(per_rank.len());
    let aborter = group[0].aborter();
    let mut results: Vec<std::thread::Result<Result<TrainResult>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = group
            .into_iter()
            .zip(per_rank)
            .map(|(rank, opts)| {
                let aborter = rank.aborter();
                let opts = TrainOptions {
                    collective: Some(std::sync::Arc::new(rank)),
                    ..opts
                };
                scope.spawn(move || {
                    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| train(cfg, run_dir, &opts)));
                    if !matches!(result, Ok(Ok(_))) {
                        aborter.abort();
                    }
                    result
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("panics are caught"))
            .collect()
    });
    let rank = aborter.aborted_by().unwrap_or(0);
    match results.swap_remove(rank) {
        Ok(result) => result,
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("no message");
            bail!("data-parallel rank {rank} panicked: {msg}");
        }
    }
}
