//! `--device cpu | cuda[:N]`: the CPU (Burn Flex, and memseg's runtime) or Burn's CUDA backend,
//! which needs a build with the `cuda` feature.

use anyhow::{Result, bail};
use burn::tensor::Device;
use memseg_dist::Collective;
use std::sync::Arc;

/// [`parse`], where `cuda:local` is the GPU numbered by the process's rank on its node (one
/// process per GPU under `mpirun`/`srun`).
pub fn parse_for_rank(spec: &str, local_rank: usize) -> Result<Device> {
    match spec.trim() {
        "cuda:local" => parse(&format!("cuda:{local_rank}")),
        other => parse(other),
    }
}

/// Joins the MPI job when a launcher started several processes: this process's rank (the
/// collective a run trains with) and its rank on this node. `None` when training alone.
pub fn distributed() -> Result<(Option<Arc<dyn Collective>>, usize)> {
    let Some(size) = memseg_dist::mpi::launched_size().filter(|&n| n > 1) else {
        return Ok((None, 0));
    };
    if std::env::var("MEMSEG_MPI").is_ok_and(|v| v == "off") {
        tracing::warn!("launched as one of {size} MPI processes, but MEMSEG_MPI=off: training alone");
        return Ok((None, 0));
    }
    let world = memseg_dist::mpi::MpiWorld::init()
        .map_err(|e| anyhow::anyhow!("launched as one of {size} MPI processes: {e}"))?;
    let (rank, size) = (world.rank(), world.world());
    tracing::info!("MPI rank {rank} of {size}");
    // MPI is finalised when the last holder of the world (the run, this caller) drops it.
    Ok((Some(Arc::new(world)), memseg_dist::mpi::local_rank().unwrap_or(rank)))
}

pub fn parse(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::flex());
    }
    let Some(rest) = spec.strip_prefix("cuda") else {
        bail!("--device {spec}: expected cpu or cuda[:N]");
    };
    if rest == ":local" {
        bail!("--device {spec}: only `memseg train` under mpirun or srun picks the GPU by the process's local rank");
    }
    let index: usize = match rest.strip_prefix(':') {
        Some(n) => n
            .parse()
            .map_err(|_| anyhow::anyhow!("--device {spec}: '{n}' is not a device number"))?,
        None if rest.is_empty() => 0,
        None => bail!("--device {spec}: expected cpu or cuda[:N]"),
    };
    cuda(index, spec)
}

#[cfg(feature = "cuda")]
fn cuda(index: usize, spec: &str) -> Result<Device> {
    // Burn's CUDA backend loads the driver and NVRTC on its first operation and panics on a
    // worker thread when either is missing; say what is missing before that.
    let found = crate::cuda_check::preflight(index).map_err(|e| anyhow::anyhow!("--device {spec}: {e}"))?;
    tracing::info!("--device {spec}: {found}");
    Ok(Device::cuda(index))
}

#[cfg(not(feature = "cuda"))]
fn cuda(_index: usize, spec: &str) -> Result<Device> {
    bail!(
        "--device {spec}: this memseg was built without CUDA; rebuild with `cargo build --release -p memseg-cli --features cuda`"
    )
}

/// The engine a command runs: `auto` is memseg's fast runtime on the CPU and Burn elsewhere;
/// `int8` is the fast runtime with the checkpoint's int8 calibration (`memseg quantize`).
pub fn engine(engine: &str, device: &str) -> Result<&'static str> {
    let cpu = device.trim() == "cpu";
    match (engine, cpu) {
        ("auto", true) | ("fast", true) => Ok("fast"),
        ("int8", true) => Ok("int8"),
        ("auto", false) | ("burn", _) => Ok("burn"),
        ("fast" | "int8", false) => {
            bail!("--engine {engine} is memseg's CPU runtime; with --device {device} use --engine burn")
        }
        (other, _) => bail!("--engine {other}: expected auto, fast, int8 or burn"),
    }
}

/// The network `engine` (from [`engine`]) runs for the checkpoint at `checkpoint`.
pub fn net<'a>(
    model: &'a memseg_models::Segmentor,
    engine: &str,
    checkpoint: &std::path::Path,
    name: &str,
) -> Result<memseg_train::inference::Net<'a>> {
    use memseg_train::quantize;
    if engine == "int8" {
        let path = quantize::calibration_path(checkpoint);
        let calibration = quantize::load(&path, name)?;
        let fast = quantize::compile(model, &calibration, &path, crate::settings::winograd())?;
        return Ok(memseg_train::inference::Net::Fast(Box::new(fast)));
    }
    memseg_train::inference::Net::new(model, engine, crate::settings::winograd())
}
