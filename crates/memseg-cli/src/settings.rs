//! Settings the CLI takes from the environment: read once, at start-up, so that a bad value is
//! an error before any work; the libraries get them as arguments.

use anyhow::{Result, anyhow};
use memseg_nn::simd::FloatIsa;
use memseg_runtime::WinogradPolicy;
use memseg_runtime::quant::Isa;
use std::str::FromStr;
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
    // Before the int8 path, whose default follows the float path.
    choose_path("MEMSEG_F32_ISA", FloatIsa::choose)?;
    choose_path("MEMSEG_INT8_ISA", Isa::choose)?;
    // `MEMSEG_RUNTIME_PROFILE` (any value): the fast runtime times its operators and `bench`
    // prints the table.
    if std::env::var_os("MEMSEG_RUNTIME_PROFILE").is_some() {
        memseg_runtime::profile::enable();
    }
    Ok(())
}

/// A kernel path from `var`: unset or `auto` keeps the default (the widest), any other value
/// must name a path the CPU has, chosen before the first kernel runs.
fn choose_path<T: FromStr<Err = String>>(var: &str, choose: fn(T) -> Result<(), String>) -> Result<()> {
    match std::env::var(var) {
        Err(_) => Ok(()),
        Ok(v) if v == "auto" => Ok(()),
        Ok(v) => {
            let isa: T = v.parse().map_err(|e| anyhow!("{var}: {e}"))?;
            choose(isa).map_err(|e| anyhow!("{var}={v}: {e}"))
        }
    }
}

/// The Winograd policy every model the CLI compiles for the fast runtime gets.
pub fn winograd() -> WinogradPolicy {
    *WINOGRAD.get_or_init(|| WinogradPolicy::Auto)
}
