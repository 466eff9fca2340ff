//! Settings the CLI takes from the environment: read once, at start-up, so that a bad value is
//! an error before any work. The libraries get them as arguments, except the kernel paths,
//! which are fixed for the whole process (`Isa::choose_paths_from_env`, shared with the
//! benchmark examples).

use anyhow::{Result, anyhow};
use memseg_runtime::WinogradPolicy;
use memseg_runtime::quant::Isa;
use std::sync::OnceLock;

static WINOGRAD: OnceLock<WinogradPolicy> = OnceLock::new();

/// Reads the environment: `MEMSEG_WINOGRAD` = `auto` (the default), `f4`, `f2` or `off`, the
/// fast runtime's Winograd policy (docs/runtime.md), `MEMSEG_F32_ISA` = `auto` (the default: the
/// widest the CPU has) or the float path of memseg's own loops (`avx512`, `avx2`, `baseline`),
/// `MEMSEG_INT8_ISA` = `auto` (the default: the widest the CPU has within the float path) or
/// one int8 kernel path (`avx512-vnni`, `avx512bw`, `avx-vnni`, `avx2`, `portable`), and
/// `MEMSEG_RUNTIME_PROFILE`.
pub fn init() -> Result<()> {
    let winograd = match std::env::var("MEMSEG_WINOGRAD") {
        Err(_) => WinogradPolicy::Auto,
        Ok(v) => v.parse().map_err(|e| anyhow!("MEMSEG_WINOGRAD={e}"))?,
    };
    let _ = WINOGRAD.set(winograd);
    Isa::choose_paths_from_env().map_err(anyhow::Error::msg)?;
    // `MEMSEG_RUNTIME_PROFILE` (any value): the fast runtime times its operators and `bench`
    // prints the table.
    if std::env::var_os("MEMSEG_RUNTIME_PROFILE").is_some() {
        memseg_runtime::profile::enable();
    }
    Ok(())
}

/// The Winograd policy every model the CLI compiles for the fast runtime gets.
pub fn winograd() -> WinogradPolicy {
    *WINOGRAD.get_or_init(|| WinogradPolicy::Auto)
}
