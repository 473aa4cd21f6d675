//! Which burn device a [`DeviceSpec`] names: `cpu` is burn's flex backend, `cuda[:N]` burn's
//! LibTorch backend on that GPU and `libtorch-cpu` LibTorch's CPU device (the GPU code path
//! run end to end on a machine without a GPU), both with the `tch` feature. The trainer and
//! the evaluator both take it.

use burn::prelude::*;
use burn::tensor::FloatDType;
pub use sampo_config::{DeviceSpec, Precision};

/// A GPU asked of a CPU-only build.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The build has no LibTorch backend.
    #[error("device `{0}`: this build has no GPU support; build with `bash bench/gpu.sh build` (feature tch)")]
    NoGpuSupport(DeviceSpec),
}

/// The local rank of this process on its host (Open MPI's or Slurm's), 0 when alone.
pub fn local_rank() -> usize {
    ["OMPI_COMM_WORLD_LOCAL_RANK", "SLURM_LOCALID", "LOCAL_RANK"]
        .iter()
        .find_map(|k| std::env::var(k).ok()?.parse().ok())
        .unwrap_or(0)
}

/// The tensor dtype of a precision.
pub fn float_dtype(precision: Precision) -> FloatDType {
    match precision {
        Precision::F32 => FloatDType::F32,
        Precision::Bf16 => FloatDType::BF16,
    }
}

/// The device `spec` names; a bare `cuda` is the GPU of `local_rank`.
pub fn select(spec: DeviceSpec, local_rank: usize) -> Result<Device, DeviceError> {
    match spec {
        DeviceSpec::Cpu => Ok(Device::flex()),
        DeviceSpec::LibTorchCpu => libtorch_cpu(spec),
        DeviceSpec::Cuda(_) => cuda(spec, spec.gpu_index(local_rank).expect("a GPU spec")),
    }
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated in favour of CubeCL (see Cargo.toml)
fn cuda(_: DeviceSpec, index: usize) -> Result<Device, DeviceError> {
    Ok(Device::libtorch_cuda(index))
}

#[cfg(feature = "tch")]
#[allow(deprecated)]
fn libtorch_cpu(_: DeviceSpec) -> Result<Device, DeviceError> {
    Ok(Device::libtorch())
}

#[cfg(not(feature = "tch"))]
fn cuda(spec: DeviceSpec, _: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NoGpuSupport(spec))
}

#[cfg(not(feature = "tch"))]
fn libtorch_cpu(spec: DeviceSpec) -> Result<Device, DeviceError> {
    Err(DeviceError::NoGpuSupport(spec))
}
