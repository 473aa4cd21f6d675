//! Which burn device a [`DeviceSpec`] names: `flex` is burn's pure-Rust CPU backend, `cuda[:N]`
//! burn's LibTorch backend on that GPU and `libtorch-cpu` LibTorch's CPU device, both with the
//! `tch` feature; `cpu` is LibTorch's CPU device where the build has it (3-6× flex on the
//! tiny configs) and flex where it does not. The trainer and the evaluator both take it.

use burn::prelude::*;
use burn::tensor::FloatDType;
pub use sampo_config::{DeviceSpec, Precision};

/// A device this build cannot compute on.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// The build has no LibTorch backend.
    #[error("device `{0}`: this build has no LibTorch; `bash scripts/test.sh` builds it for the CPU, `bash bench/gpu.sh build` for the GPU (feature tch)")]
    NoLibTorch(DeviceSpec),
    /// LibTorch sees no GPU of that index (none at all in a build against its CPU library).
    #[error("device `{spec}`: GPU {index} is asked for and LibTorch sees {visible}; {}", no_gpu_hint(*spec, *visible))]
    NoGpu {
        /// The device as the config named it.
        spec: DeviceSpec,
        /// The GPU it resolved to (a bare `cuda`: the local rank).
        index: usize,
        /// How many GPUs LibTorch sees.
        visible: usize,
    },
}

/// What to do about [`DeviceError::NoGpu`], by how many GPUs LibTorch sees and how `spec`
/// named the GPU.
fn no_gpu_hint(spec: DeviceSpec, visible: usize) -> &'static str {
    match (visible, spec) {
        (0, _) => {
            "a build against LibTorch's CPU library (what `bash scripts/test.sh` makes) sees none: `bash bench/gpu.sh build` \
             builds the GPU binaries, and CUDA_VISIBLE_DEVICES may hide a GPU; off a GPU, `device = \"cpu\"`"
        }
        (_, DeviceSpec::Cuda(None)) => "a bare `cuda` is the GPU of the worker's local rank: start no more workers a host than it has GPUs",
        _ => "GPUs count from 0, among those CUDA_VISIBLE_DEVICES leaves",
    }
}

pub use sampo_config::worker_env::local_rank;

/// The tensor dtype of a precision.
pub fn float_dtype(precision: Precision) -> FloatDType {
    match precision {
        Precision::F32 => FloatDType::F32,
        Precision::Bf16 => FloatDType::BF16,
    }
}

/// What `spec` means in this build: `cpu` becomes `libtorch-cpu` where the build has LibTorch
/// and `flex` where it does not; every other spec names one backend already.
fn resolve(spec: DeviceSpec) -> DeviceSpec {
    match spec {
        DeviceSpec::Cpu if cfg!(feature = "tch") => DeviceSpec::LibTorchCpu,
        DeviceSpec::Cpu => DeviceSpec::Flex,
        other => other,
    }
}

/// The device `spec` names; a bare `cuda` is the GPU of `local_rank`. The first call also
/// sets how the process's host allocator keeps freed memory (see [`keep_freed_host_memory`]).
pub fn select(spec: DeviceSpec, local_rank: usize) -> Result<Device, DeviceError> {
    keep_freed_host_memory();
    match resolve(spec) {
        DeviceSpec::Cpu | DeviceSpec::Flex => Ok(Device::flex()),
        DeviceSpec::LibTorchCpu => libtorch_cpu(spec),
        DeviceSpec::Cuda(_) => cuda(spec, spec.gpu_index(local_rank).expect("a GPU spec")),
    }
}

/// Has glibc's malloc keep the memory a step frees for the next step's tensors, rather than
/// hand it back to the kernel and fault it in again page by page.
///
/// By default glibc maps every block above its mmap threshold (which it raises by itself only
/// up to 32 MiB) afresh and unmaps it when freed, and returns the top of its heap past the
/// trim threshold. A CPU step's activations and logits are such blocks, so every step touched
/// them anew: the tiny transformer at batch 4 took 11 000 page faults a step, 10–15 % of its
/// time. Both thresholds at 1 GiB keep them in the heap, where the next step finds them; the
/// process's resident size stays near its peak, as a training loop's would anyway. A thread
/// other than the main one allocates from an arena of heaps of 64 MiB at most, so there blocks
/// above that are still mapped each time. Thresholds the user set (`GLIBC_TUNABLES`, or the
/// older `MALLOC_MMAP_THRESHOLD_` and `MALLOC_TRIM_THRESHOLD_`) are left as they are.
fn keep_freed_host_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            let tunables = std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("mmap_threshold") || t.contains("trim_threshold"));
            let legacy = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"].iter().any(|v| std::env::var_os(v).is_some());
            if !tunables && !legacy {
                const ONE_GIB: libc::c_int = 1 << 30;
                // SAFETY: mallopt only sets the allocator's parameters; it is safe to call at any
                // time, from any thread. A glibc that refuses a value keeps its own: nothing
                // but speed depends on it.
                unsafe {
                    libc::mallopt(libc::M_MMAP_THRESHOLD, ONE_GIB);
                    libc::mallopt(libc::M_TRIM_THRESHOLD, ONE_GIB);
                }
            }
        });
    }
}

/// The backend [`select`] picks for `spec` in this build, for logs and reports.
pub fn backend_name(spec: DeviceSpec) -> &'static str {
    match resolve(spec) {
        DeviceSpec::Cpu | DeviceSpec::Flex => "flex",
        DeviceSpec::LibTorchCpu => "LibTorch CPU",
        DeviceSpec::Cuda(_) => "LibTorch CUDA",
    }
}

/// The CPU threads the backend of `spec` computes on, once [`select`] has set them up; `None`
/// on a GPU. For logs: LibTorch's CPU reductions give different bits at different counts.
pub fn compute_threads(spec: DeviceSpec) -> Option<usize> {
    match resolve(spec) {
        DeviceSpec::Cuda(_) => None,
        #[cfg(feature = "tch")]
        DeviceSpec::LibTorchCpu => Some(tch::get_num_threads().max(1) as usize),
        // flex's pool is rayon's, sized as rayon sizes its global pool.
        _ => Some(rank_cores()),
    }
}

/// The cores this rank may use: the launcher's threads per rank (its share of the host),
/// else all of the machine's.
pub fn rank_cores() -> usize {
    launcher_threads().unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from))
}

/// Host values as an f32 tensor of `shape` on `device`. On a LibTorch GPU the copy is queued
/// behind the kernels already launched instead of waiting for them (a plain upload from
/// pageable memory drains the GPU's queue first), so batches, tables and weights built on the
/// host can be uploaded while the GPU still runs the last step. On an autodiff device the
/// tensor is a constant of the graph, as `from_data` makes it.
///
/// # Panics
/// While this thread records a CUDA graph: the recording would keep the copy from host memory
/// that is reused once this returns, and every replay would read whatever is there then. The
/// panic fails the capture instead ([`crate::graph::CudaGraph::capture`]).
pub fn upload<const D: usize>(values: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    assert!(!crate::graph::recording(), "a host upload of {shape:?} while a CUDA graph records: each replay would read host memory since reused");
    #[cfg(feature = "tch")]
    if let Some(t) = crate::torch::upload(values, shape, &device.clone().inner()) {
        return if device.is_autodiff() { t.autodiff() } else { t };
    }
    Tensor::from_data(TensorData::new(values.to_vec(), shape), device)
}

/// A tensor's values on the host as f32, whatever its dtype: a read-back, so it waits for the
/// work queued before it on the tensor's stream.
pub fn download<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("a float tensor converts to f32")
}

/// `loss.backward()`. On a LibTorch GPU it runs on torch's autograd thread for that GPU,
/// where the torch backward of each island it meets runs in line: from any other thread each
/// would be queued for that thread and handed back, two thread switches while the GPU may sit
/// idle (see the shim's `OnAutogradThread`). That thread is then held for the whole backward:
/// another thread's torch backward on the same GPU waits for it. Elsewhere it runs here.
pub fn backward(loss: &Tensor<1>) -> burn::tensor::Gradients {
    #[cfg(feature = "tch")]
    if let Some(gpu) = crate::torch::gpu_of(&loss.device()) {
        let (loss, recording) = (loss.clone(), crate::graph::recording());
        return crate::torch::on_autograd_thread(Some(gpu), move || crate::graph::marked(recording, || loss.backward()));
    }
    loss.backward()
}

/// Copies `src`'s values into `dst`'s buffer in place, converting to `dst`'s precision, where
/// both are LibTorch tensors outside autodiff of one shape: every view of `dst` then reads the
/// new values, and nothing new is allocated. `false`, and nothing done, anywhere else.
pub fn refill<const D: usize>(dst: &Tensor<D>, src: &Tensor<D>) -> bool {
    #[cfg(feature = "tch")]
    return crate::torch::copy_into(dst, src);
    #[cfg(not(feature = "tch"))]
    {
        let _ = (dst, src);
        false
    }
}

/// Moves what this thread queues on `device` from here on to a stream of its own, so it runs
/// beside what other threads queue on theirs (batches tokenized while the step before trains)
/// instead of after it. On a LibTorch GPU; elsewhere a no-op, since every CPU backend computes
/// an op as it is called. Tensors made here that another thread reads must first be waited
/// for with [`sync_queued`], and what this thread reads that another stream wrote must be
/// finished before; a tensor made here and read on another stream must live until those reads
/// have run (torch's allocator hands its memory out again as soon as it is dropped).
pub fn use_side_stream(device: &Device) {
    #[cfg(feature = "tch")]
    crate::torch::use_side_stream(&device.clone().inner());
    #[cfg(not(feature = "tch"))]
    let _ = device;
}

/// Asks LibTorch for deterministic algorithms (or no longer): a GPU's attention backward and
/// scatter-adds then run without atomic adds, so a step repeats bit for bit (tests that compare
/// two ways of running one step), and an op that has no such algorithm panics with its name.
/// cuBLAS needs `CUBLAS_WORKSPACE_CONFIG=:4096:8` (or `:16:8`) in the environment first.
/// Elsewhere a no-op: burn's CPU backends are deterministic.
pub fn deterministic(on: bool) {
    #[cfg(feature = "tch")]
    crate::torch::set_deterministic(on);
    #[cfg(not(feature = "tch"))]
    let _ = on;
}

/// Seeds the generator `device` draws from (dropout masks, tensors drawn on it). On a LibTorch
/// GPU, CUDA's generators are seeded directly as well: after burn's seed alone (torch's
/// `manual_seed`), two dropouts on an H200 drew independent masks (BENCHMARKS, 2026-12-24).
pub fn seed(device: &Device, seed: u64) {
    device.seed(seed);
    #[cfg(feature = "tch")]
    crate::torch::seed_gpu(&device.clone().inner(), seed);
}

/// Waits until `device` has run everything this thread queued on it: on a LibTorch GPU the
/// thread's current stream (other streams keep running); elsewhere a no-op.
pub fn sync_queued(device: &Device) {
    #[cfg(feature = "tch")]
    crate::torch::sync_queued(&device.clone().inner());
    #[cfg(not(feature = "tch"))]
    let _ = device;
}

/// The peak of the bytes torch's caching allocator has handed out on the GPU `spec` names
/// since the last call (`torch.cuda.max_memory_allocated`'s measure after
/// `reset_peak_memory_stats`: tensors only, not the CUDA context or the allocator's cache);
/// the next peak begins here. `None` off a LibTorch GPU.
pub fn take_memory_peak(spec: DeviceSpec, local_rank: usize) -> Option<u64> {
    gpu_memory_peak(spec.gpu_index(local_rank)?)
}

/// The launcher's threads per rank, if it set them.
fn launcher_threads() -> Option<usize> {
    sampo_config::WorkerEnv::from_process().threads
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated in favour of CubeCL (see Cargo.toml)
fn cuda(spec: DeviceSpec, index: usize) -> Result<Device, DeviceError> {
    // Checked here: past this point burn's LibTorch backend panics on a GPU it cannot open.
    let visible = usize::try_from(tch::Cuda::device_count()).unwrap_or(0);
    if index >= visible {
        return Err(DeviceError::NoGpu { spec, index, visible });
    }
    Ok(Device::libtorch_cuda(index))
}

#[cfg(feature = "tch")]
#[allow(deprecated)]
fn libtorch_cpu(_: DeviceSpec) -> Result<Device, DeviceError> {
    // Ranks sharing a host split its cores (the launcher's threads per rank, which flex's
    // pool reads too); LibTorch would otherwise start one thread per core in every rank. Its
    // CPU reductions split their work by thread count, so equal threads per rank are also what
    // keeps two runs of the same batch bitwise equal.
    if let Some(threads) = launcher_threads() {
        tch::set_num_threads(threads as i32);
    }
    Ok(Device::libtorch())
}

#[cfg(feature = "tch")]
fn gpu_memory_peak(index: usize) -> Option<u64> {
    Some(crate::torch::take_memory_peak(index))
}

#[cfg(not(feature = "tch"))]
fn gpu_memory_peak(_: usize) -> Option<u64> {
    None
}

#[cfg(not(feature = "tch"))]
fn cuda(spec: DeviceSpec, _: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NoLibTorch(spec))
}

#[cfg(not(feature = "tch"))]
fn libtorch_cpu(spec: DeviceSpec) -> Result<Device, DeviceError> {
    Err(DeviceError::NoLibTorch(spec))
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// The page faults this thread has taken so far (Linux counts them per thread, so the
    /// tests running beside this one add none).
    fn minor_faults() -> libc::c_long {
        let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
        // SAFETY: getrusage fills the struct it is given.
        unsafe {
            assert_eq!(libc::getrusage(libc::RUSAGE_THREAD, usage.as_mut_ptr()), 0);
            usage.assume_init().ru_minflt
        }
    }

    /// After `select`, a 48 MiB block freed and allocated again (a batch-8 CPU step's logits)
    /// comes back without its 12 288 pages faulted in anew: glibc's default maps a block that
    /// size afresh every time.
    #[test]
    fn a_freed_block_is_reused_without_page_faults() {
        select(DeviceSpec::Flex, 0).unwrap();
        let touch = || std::hint::black_box(vec![1u8; 48 << 20]).len();
        touch();
        let before = minor_faults();
        touch();
        let faults = minor_faults() - before;
        assert!(faults < 1_000, "{faults} page faults to write 48 MiB a second time");
    }

    /// A GPU past those LibTorch sees is an error that says how many it sees, not a panic in
    /// the backend at the first tensor (a build against LibTorch's CPU library sees none).
    #[cfg(feature = "tch")]
    #[test]
    fn a_gpu_libtorch_does_not_see_is_refused_with_the_count_it_sees() {
        let visible = usize::try_from(tch::Cuda::device_count()).unwrap();
        let err = select(DeviceSpec::Cuda(None), visible).unwrap_err().to_string();
        assert!(err.starts_with(&format!("device `cuda`: GPU {visible} is asked for and LibTorch sees {visible};")), "{err}");
        let err = select(DeviceSpec::Cuda(Some(visible + 1)), 0).unwrap_err().to_string();
        assert!(err.contains(&format!("device `cuda:{}`: GPU {}", visible + 1, visible + 1)), "{err}");
    }
}
