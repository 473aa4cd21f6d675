//! Which device a process runs on: `cpu` (burn's flex backend) or `cuda[:N]` (burn's
//! LibTorch backend on that GPU, with the `tch` feature). A bare `cuda` binds each rank to
//! the GPU of its local rank, as torchrun does. The trainer and the evaluator both take it.
//!
//! `libtorch-cpu` runs the GPU code path (LibTorch tensors, the device optimiser, bf16) on
//! LibTorch's CPU device: a GPU build can be run end to end on a machine without a GPU
//! before it spends GPU time.

use burn::prelude::*;

/// A device name that is not `cpu`, `cuda` or `cuda:N`, or a GPU asked of a CPU-only build.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not a device name.
    #[error("device `{0}`: expected cpu, cuda, cuda:N or libtorch-cpu")]
    Unknown(String),
    /// The build has no LibTorch backend.
    #[error("device `{0}`: this build has no GPU support; build with `bash bench/gpu.sh build` (feature tch)")]
    NoGpuSupport(String),
}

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

/// The spec of LibTorch's CPU device.
pub const LIBTORCH_CPU: &str = "libtorch-cpu";

/// The device `spec` names (checked when the config loads: `cpu`, `cuda`, `cuda:N` or
/// `libtorch-cpu`).
pub fn select(spec: &str, local_rank: usize) -> Result<Device, DeviceError> {
    match gpu_index(spec, local_rank)? {
        None if spec == LIBTORCH_CPU => libtorch_cpu(spec),
        None => Ok(Device::flex()),
        Some(index) => cuda(spec, index),
    }
}

/// Which GPU `spec` binds this process to: `None` for `cpu` and `libtorch-cpu`, the local rank
/// for a bare `cuda`.
pub fn gpu_index(spec: &str, local_rank: usize) -> Result<Option<usize>, DeviceError> {
    if is_host(spec) || spec == LIBTORCH_CPU {
        return Ok(None);
    }
    match spec.strip_prefix("cuda") {
        Some("") => Ok(Some(local_rank)),
        Some(rest) => match rest.strip_prefix(':').and_then(|n| n.parse().ok()) {
            Some(n) => Ok(Some(n)),
            None => Err(DeviceError::Unknown(spec.to_string())),
        },
        None => Err(DeviceError::Unknown(spec.to_string())),
    }
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated in favour of CubeCL (see Cargo.toml)
fn cuda(_: &str, index: usize) -> Result<Device, DeviceError> {
    Ok(Device::libtorch_cuda(index))
}

#[cfg(feature = "tch")]
#[allow(deprecated)]
fn libtorch_cpu(_: &str) -> Result<Device, DeviceError> {
    Ok(Device::libtorch())
}

#[cfg(not(feature = "tch"))]
fn cuda(spec: &str, _: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NoGpuSupport(spec.to_string()))
}

#[cfg(not(feature = "tch"))]
fn libtorch_cpu(spec: &str) -> Result<Device, DeviceError> {
    Err(DeviceError::NoGpuSupport(spec.to_string()))
}
