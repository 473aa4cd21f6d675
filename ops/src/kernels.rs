//! Where SAMPO's own fused kernels stand on a device (`ops/kernels/fused.cu`: CUDA C++ that
//! NVRTC compiles for the GPU a run starts on; only the GPU build has them). A run logs this
//! once, so a step timed without them says so.

use std::fmt;

use burn::prelude::*;

/// The fused kernels on one GPU.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FusedKernels {
    /// Compiled for this GPU and launched this many times so far, none failed.
    Compiled {
        /// Kernel launches since the compile.
        launches: u64,
    },
    /// torch's ops run in their place, for this reason (no NVRTC, a failed compile or launch).
    Unavailable(String),
}

impl fmt::Display for FusedKernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FusedKernels::Compiled { launches } => write!(f, "compiled by NVRTC, {launches} launches"),
            FusedKernels::Unavailable(why) => write!(f, "unavailable, torch's ops run in their place: {why}"),
        }
    }
}

/// The fused kernels on `device`, compiled by the first ask: `None` where there are none to
/// run (a CPU, or a build without the `cuda` feature).
pub fn status(device: &Device) -> Option<FusedKernels> {
    #[cfg(feature = "cuda")]
    return crate::torch::gpu_of(device).map(crate::torch::kernels::status);
    #[cfg(not(feature = "cuda"))]
    {
        let _ = device;
        None
    }
}
