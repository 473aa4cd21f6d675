//! Gradient all-reduce in GPU memory with NCCL (feature `nccl`, through `cudarc`'s bindings;
//! `libnccl` and `libcuda` are opened at run time, so the build needs no CUDA toolkit).
//!
//! The host collective (MPI, or one process) stays underneath for everything that is not a
//! device gradient — the start-up broadcast of the weights, barriers — and hands out NCCL's
//! unique id. The flat gradient is summed in place on the default CUDA stream, the stream
//! torch runs every kernel of ours on: the sum starts after the backward that wrote the
//! gradient and finishes before AdamW reads it, with no host round trip.

// burn marks its LibTorch backend deprecated (see the trainer's `tch` feature).
#![allow(deprecated)]

use std::ptr;

use anyhow::{anyhow, Context};
use burn::backend::libtorch::TchTensor;
use burn::backend::{BackendTensor, DispatchKindConversion, DispatchTensor, LibTorch};
use burn::prelude::*;
use burn::tensor::FloatDType;
use cudarc::driver::result as cuda;
use cudarc::nccl::{result as nccl, sys};

use crate::collective::{broadcast_bytes, Collective};

/// NCCL for device gradients over `host` for the rest.
pub struct NcclCollective {
    host: Box<dyn Collective>,
    comm: sys::ncclComm_t,
}

impl NcclCollective {
    /// Binds this process to `gpu` and joins the communicator of all of `host`'s ranks (rank 0
    /// draws the unique id, `host` hands it out; every rank blocks here until all have joined).
    pub fn init(host: Box<dyn Collective>, gpu: usize) -> anyhow::Result<Self> {
        bind(gpu).with_context(|| format!("binding rank {} to GPU {gpu}", host.rank()))?;
        let mut id = sys::ncclUniqueId { internal: [0; 128] };
        if host.rank() == 0 {
            id = nccl::get_uniqueid().map_err(|e| anyhow!("ncclGetUniqueId: {e:?}"))?;
        }
        let mut bytes = id.internal.map(|c| c as u8);
        broadcast_bytes(host.as_ref(), &mut bytes);
        id.internal = bytes.map(|b| b as std::ffi::c_char);
        let mut comm = ptr::null_mut();
        // SAFETY: `comm` is a valid out-pointer; the id is the one every rank received.
        unsafe { nccl::comm_init_rank(&mut comm, host.world_size() as i32, id, host.rank() as i32) }
            .map_err(|e| anyhow!("ncclCommInitRank (rank {} of {}): {e:?}", host.rank(), host.world_size()))?;
        Ok(Self { host, comm })
    }
}

/// Makes `gpu`'s primary context current: NCCL binds a communicator to the current device,
/// and torch runs on the primary context too.
fn bind(gpu: usize) -> anyhow::Result<()> {
    cuda::init().map_err(|e| anyhow!("cuInit: {e:?}"))?;
    let device = cuda::device::get(gpu as i32).map_err(|e| anyhow!("no GPU {gpu}: {e:?}"))?;
    // SAFETY: `device` is a valid device handle; the retained context lives as long as the process.
    unsafe {
        let context = cuda::primary_ctx::retain(device).map_err(|e| anyhow!("cuDevicePrimaryCtxRetain: {e:?}"))?;
        cuda::ctx::set_current(context).map_err(|e| anyhow!("cuCtxSetCurrent: {e:?}"))?;
    }
    Ok(())
}

impl Collective for NcclCollective {
    fn rank(&self) -> usize {
        self.host.rank()
    }
    fn world_size(&self) -> usize {
        self.host.world_size()
    }
    fn local_rank(&self) -> usize {
        self.host.local_rank()
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) {
        self.host.all_reduce_sum(buf)
    }
    fn broadcast(&self, buf: &mut [f32]) {
        self.host.broadcast(buf)
    }
    fn barrier(&self) {
        self.host.barrier()
    }

    fn all_reduce_sum_device(&self, buf: Tensor<1>) -> Tensor<1> {
        let buf = buf.cast(FloatDType::F32).into_dispatch();
        let Ok(BackendTensor::Float(t)) = <DispatchTensor as DispatchKindConversion<LibTorch>>::try_into_backend(buf) else {
            panic!("NCCL sums LibTorch CUDA tensors (the gradient of a `device = \"cuda\"` run)");
        };
        let t = TchTensor::new(t.tensor.contiguous());
        let count = t.tensor.numel();
        let data = t.tensor.data_ptr();
        // SAFETY: `data` is `count` contiguous f32 on this rank's GPU, held by `t` until the
        // reduction is queued; in place is allowed (send = receive buffer). Stream null: the
        // default stream, ordered with torch's kernels.
        unsafe { nccl::all_reduce(data, data, count, sys::ncclDataType_t::ncclFloat32, sys::ncclRedOp_t::ncclSum, self.comm, ptr::null_mut()) }
            .unwrap_or_else(|e| panic!("ncclAllReduce of {count} floats (rank {}): {e:?}", self.rank()));
        Tensor::from_dispatch(<DispatchTensor as DispatchKindConversion<LibTorch>>::from_backend(BackendTensor::Float(t)))
    }
}

impl Drop for NcclCollective {
    fn drop(&mut self) {
        // SAFETY: the communicator was initialised in `init` and is destroyed once.
        let _ = unsafe { nccl::comm_destroy(self.comm) };
    }
}
