//! `--device cpu | cuda[:N]`: the CPU (Burn Flex, and memseg's runtime) or Burn's CUDA backend,
//! which needs a build with the `cuda` feature.

use anyhow::{Result, bail};
use burn::tensor::Device;

pub fn parse(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::flex());
    }
    let Some(rest) = spec.strip_prefix("cuda") else {
        bail!("--device {spec}: expected cpu or cuda[:N]");
    };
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
fn cuda(index: usize, _spec: &str) -> Result<Device> {
    Ok(Device::cuda(index))
}

#[cfg(not(feature = "cuda"))]
fn cuda(_index: usize, spec: &str) -> Result<Device> {
    bail!(
        "--device {spec}: this memseg was built without CUDA; rebuild with `cargo build --release -p memseg-cli --features cuda`"
    )
}

/// The engine a command runs: `auto` is memseg's fast runtime on the CPU and Burn elsewhere.
pub fn engine(engine: &str, device: &str) -> Result<&'static str> {
    let cpu = device.trim() == "cpu";
    match (engine, cpu) {
        ("auto", true) | ("fast", true) => Ok("fast"),
        ("auto", false) | ("burn", _) => Ok("burn"),
        ("fast", false) => bail!("--engine fast is memseg's CPU runtime; with --device {device} use --engine burn"),
        (other, _) => bail!("--engine {other}: expected auto, fast or burn"),
    }
}
