//! Which device a worker trains on: `cpu` (burn's flex backend) or `cuda[:N]` (burn's
//! LibTorch backend on that GPU, with the `tch` feature). A bare `cuda` binds each rank to
//! the GPU of its local rank, as torchrun does.

use anyhow::bail;
use burn::prelude::*;

/// The local rank of this process on its host (Open MPI's or Slurm's), 0 when alone.
pub fn local_rank() -> usize {
    ["OMPI_COMM_WORLD_LOCAL_RANK", "SLURM_LOCALID", "LOCAL_RANK"]
        .iter()
        .find_map(|k| std::env::var(k).ok()?.parse().ok())
        .unwrap_or(0)
}

/// Whether `spec` trains on the host (then the optimiser runs on host buffers).
pub fn is_host(spec: &str) -> bool {
    spec == "cpu"
}

/// The device `spec` names (checked when the config loads: `cpu`, `cuda` or `cuda:N`).
pub fn select(spec: &str, local_rank: usize) -> anyhow::Result<Device> {
    match gpu_index(spec, local_rank)? {
        None => Ok(Device::flex()),
        Some(index) => cuda(spec, index),
    }
}

/// Which GPU `spec` binds this process to: `None` for `cpu`, the local rank for a bare `cuda`.
pub fn gpu_index(spec: &str, local_rank: usize) -> anyhow::Result<Option<usize>> {
    if is_host(spec) {
        return Ok(None);
    }
    match spec.strip_prefix("cuda") {
        Some("") => Ok(Some(local_rank)),
        Some(rest) => match rest.strip_prefix(':').and_then(|n| n.parse().ok()) {
            Some(n) => Ok(Some(n)),
            None => bail!("device `{spec}`: expected cpu, cuda or cuda:N"),
        },
        None => bail!("device `{spec}`: expected cpu, cuda or cuda:N"),
    }
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated in favour of CubeCL (see Cargo.toml)
fn cuda(_: &str, index: usize) -> anyhow::Result<Device> {
    Ok(Device::libtorch_cuda(index))
}

#[cfg(not(feature = "tch"))]
fn cuda(spec: &str, _: usize) -> anyhow::Result<Device> {
    bail!("device `{spec}`: this build has no GPU support; build with `bash bench/gpu.sh build` (feature tch)")
}
