//! CUDA graphs: GPU work recorded once and replayed with the same kernels on the same buffers,
//! without the host launching each kernel again. Work of many small kernels at fixed shapes (a
//! rollout's frame decoder, run once a frame) is paced by the host's launches, not by the GPU;
//! a replay is one launch.
//!
//! A graph exists only in the GPU build (feature `cuda`) on a LibTorch GPU. Everywhere else
//! [`CudaGraph::capture`] says why not, and the caller runs its work as it is.

use burn::prelude::*;
use burn::tensor::kind::Basic;

/// Why work runs without a graph.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    /// The build has no CUDA graphs.
    #[error("this build has no CUDA graphs (the GPU build's `cuda` feature: bash bench/gpu.sh build)")]
    NotBuilt,
    /// The work is not on a LibTorch GPU.
    #[error("CUDA graphs need a LibTorch GPU, not {0}")]
    NotAGpu(String),
    /// torch refused the capture, or the work failed while recorded (it read a result back to
    /// the host, say).
    #[error("the CUDA graph capture failed: {0}")]
    Capture(String),
}

/// Recorded GPU work; [`CudaGraph::replay`] runs it again on the current stream.
#[derive(Debug)]
pub struct CudaGraph {
    #[cfg(feature = "cuda")]
    graph: crate::torch::cuda_graph::Graph,
}

/// A capture that failed: why, and the warm-up's result where the warm-up itself ran (the
/// work computed once, as any call would).
#[derive(Debug)]
pub struct CaptureFailed<T> {
    /// Why there is no graph.
    pub reason: GraphError,
    /// The warm-up's result, when it ran.
    pub warm_up: Option<T>,
}

/// What [`CudaGraph::capture`] gives back.
#[derive(Debug)]
pub struct Captured<T> {
    /// The graph.
    pub graph: CudaGraph,
    /// The result of the warm-up run, which computed it as any call would.
    pub warm_up: T,
    /// The result of the recorded run: the buffers each replay writes into.
    pub output: T,
}

impl CudaGraph {
    /// `work` run twice on a side stream of `device`'s GPU: once to warm up (torch asks for
    /// this, so libraries set up their workspaces outside the recording), then recorded.
    ///
    /// `work` must read its inputs from buffers that outlive the graph (refilled in place with
    /// [`copy_into`] before a replay) and must not wait for the GPU. A failure during the
    /// recording, a panic included, ends it and comes back as [`GraphError::Capture`], with the
    /// caller's stream current again, torch's allocator pool and generator restored, and the
    /// warm-up's result.
    pub fn capture<T>(device: &Device, work: impl Fn() -> T) -> Result<Captured<T>, CaptureFailed<T>> {
        #[cfg(feature = "cuda")]
        {
            let failed = |reason, warm_up| CaptureFailed { reason, warm_up };
            let index = crate::torch::gpu_of(device).ok_or_else(|| failed(GraphError::NotAGpu(format!("{device:?}")), None))?;
            let graph = crate::torch::cuda_graph::Graph::new(index).map_err(|m| failed(GraphError::Capture(m), None))?;
            let run = || std::panic::catch_unwind(std::panic::AssertUnwindSafe(&work)).map_err(|e| panic_message(&*e));
            let warm_up = match run() {
                Ok(value) => value,
                Err(message) => return Err(failed(abandon(&graph, message), None)),
            };
            if let Err(message) = graph.begin() {
                return Err(failed(abandon(&graph, message), Some(warm_up)));
            }
            let output = match marked(true, run) {
                Ok(value) => value,
                Err(message) => return Err(failed(abandon(&graph, message), Some(warm_up))),
            };
            if let Err(message) = graph.end(false) {
                return Err(failed(GraphError::Capture(message), Some(warm_up)));
            }
            Ok(Captured { graph: CudaGraph { graph }, warm_up, output })
        }
        #[cfg(not(feature = "cuda"))]
        {
            let _ = work;
            let reason = if on_a_gpu(device) { GraphError::NotBuilt } else { GraphError::NotAGpu(format!("{device:?}")) };
            Err(CaptureFailed { reason, warm_up: None })
        }
    }

    /// Runs the recorded work again, on the current stream, after what is queued there.
    pub fn replay(&self) {
        #[cfg(feature = "cuda")]
        self.graph.replay();
    }
}

thread_local! {
    /// Whether this thread is recording a graph.
    static RECORDING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread is recording a CUDA graph: work that must not be recorded (an upload
/// from host memory) checks it. A backward the recording hands to torch's autograd thread
/// carries the mark there ([`crate::device::backward`]).
pub fn recording() -> bool {
    RECORDING.with(|r| r.get())
}

/// `work` with this thread marked as recording a graph, or not, while it runs.
pub(crate) fn marked<T>(on: bool, work: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            RECORDING.with(|r| r.set(self.0));
        }
    }
    let _restore = Restore(RECORDING.with(|r| r.replace(on)));
    work()
}

/// `work` run as a recording would run it, a host upload a panic: how a test shows that some
/// work uploads nothing.
pub fn refusing_uploads<T>(work: impl FnOnce() -> T) -> T {
    marked(true, work)
}

/// Whether `device` is a LibTorch GPU, where a graph can be captured in the GPU build.
pub fn on_a_gpu(device: &Device) -> bool {
    #[cfg(feature = "tch")]
    return crate::torch::gpu_of(device).is_some();
    #[cfg(not(feature = "tch"))]
    {
        let _ = device;
        false
    }
}

/// Ends a capture a failure cut short; the failure's message as the error.
#[cfg(feature = "cuda")]
fn abandon(graph: &crate::torch::cuda_graph::Graph, message: String) -> GraphError {
    let _ = graph.end(true);
    GraphError::Capture(message)
}

#[cfg(feature = "cuda")]
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload.downcast_ref::<String>().cloned().or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_else(|| "a panic".into())
}

/// Copies `src` into `dst`'s buffer in place: a graph's input, refilled before a replay.
///
/// # Panics
/// Unless both are LibTorch tensors of one shape outside autodiff (what a graph's inputs are).
pub fn copy_into<const D: usize, K: Basic>(dst: &Tensor<D, K>, src: &Tensor<D, K>) {
    #[cfg(feature = "tch")]
    if crate::torch::copy_into(dst, src) {
        return;
    }
    panic!("copy_into: a graph's input is a LibTorch tensor of {:?}, given {:?}", dst.dims(), src.dims());
}

/// `t` in a buffer of its own: a graph's output kept before the next replay writes over it,
/// or a graph's input buffer made from a first batch.
///
/// # Panics
/// Unless `t` is a LibTorch tensor outside autodiff.
pub fn deep_copy<const D: usize, K: Basic>(t: &Tensor<D, K>) -> Tensor<D, K> {
    #[cfg(feature = "tch")]
    if let Some(copy) = crate::torch::deep_copy(t) {
        return copy;
    }
    panic!("deep_copy: a graph's output is a LibTorch tensor, given one of {:?}", t.dims())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Off a GPU there is no graph, and the reason says so.
    #[test]
    fn no_graph_off_a_gpu() {
        let failed = CudaGraph::capture(&Device::flex(), || 1).unwrap_err();
        assert!(matches!(failed.reason, GraphError::NotAGpu(_)), "{}", failed.reason);
        assert_eq!(failed.warm_up, None, "nothing ran");
    }

    /// GPU 0 on LibTorch, where the machine has one (the GPU tests pass without one).
    #[cfg(feature = "cuda")]
    fn gpu() -> Option<Device> {
        #[allow(deprecated)]
        tch::Cuda::is_available().then(|| Device::libtorch_cuda(0))
    }

    /// On a GPU (the GPU build's `bash bench/gpu.sh test`): replaying a captured chain of
    /// kernels on refilled input gives what running it gives, bit for bit, and the warm-up's
    /// result is that of the input at capture time.
    #[cfg(feature = "cuda")]
    #[test]
    fn replays_equal_running_the_work() {
        let Some(device) = gpu() else { return };
        let _rng = crate::testing::lock_backend_rng();
        let weight = Tensor::<2>::random([64, 64], burn::tensor::Distribution::Normal(0.0, 0.1), &device);
        let work = |x: &Tensor<2>| burn::tensor::activation::gelu(x.clone().matmul(weight.clone())).exp().sum_dim(1);
        let input = Tensor::<2>::random([32, 64], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let first = input.clone();
        let captured = CudaGraph::capture(&device, || work(&input)).expect("a capture on a GPU");
        assert_eq!(captured.warm_up.to_data(), work(&first).to_data());
        for seed in 0..3 {
            let next = Tensor::<2>::random([32, 64], burn::tensor::Distribution::Normal(seed as f64, 1.0), &device);
            copy_into(&input, &next);
            captured.graph.replay();
            assert_eq!(deep_copy(&captured.output).to_data(), work(&next).to_data(), "replay {seed}");
        }
    }

    /// Work that reads a result back to the host cannot be recorded: the capture fails with a
    /// reason and the warm-up's result, and the GPU computes and draws as before on the
    /// caller's stream (torch's generator is out of capture mode again).
    #[cfg(feature = "cuda")]
    #[test]
    fn a_read_back_fails_the_capture_cleanly() {
        let Some(device) = gpu() else { return };
        let _rng = crate::testing::lock_backend_rng();
        let x = Tensor::<1>::ones([8], &device);
        let failed = CudaGraph::capture(&device, || x.clone().sum().into_scalar::<f32>()).unwrap_err();
        assert!(matches!(failed.reason, GraphError::Capture(_)), "{}", failed.reason);
        assert_eq!(failed.warm_up, Some(8.0));
        assert_eq!(x.sum().into_scalar::<f32>(), 8.0);
        let drawn = Tensor::<1>::random([4], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(drawn.dims(), [4], "a draw after the failed capture");
    }

    /// An upload from host memory inside the recording fails the capture (a replay would read
    /// that memory after it is reused) and leaves this thread free to upload again.
    #[cfg(feature = "cuda")]
    #[test]
    fn an_upload_fails_the_capture() {
        let Some(device) = gpu() else { return };
        let _rng = crate::testing::lock_backend_rng();
        let failed = CudaGraph::capture(&device, || crate::device::upload(&[2.0], [1], &device).sum()).unwrap_err();
        assert!(failed.reason.to_string().contains("host upload"), "{}", failed.reason);
        assert!(!recording());
        assert_eq!(crate::device::upload(&[3.0], [1], &device).into_scalar::<f32>(), 3.0);
    }
}
