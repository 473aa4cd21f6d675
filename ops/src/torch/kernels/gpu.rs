//! The kernels of `SOURCE` loaded on each GPU and launched on torch's current stream.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use cudarc::driver::{CudaContext, CudaFunction, LaunchConfig, PushKernelArg};

use super::{compile, Grid, Kernel, ENTRIES};
use crate::kernels::FusedKernels;
use crate::torch::cuda_graph::current_stream;

/// The compiled kernels on one GPU, in the context torch runs on (the device's primary one),
/// and what their launches have done.
struct Loaded {
    context: Arc<CudaContext>,
    functions: Vec<(Kernel, tch::Kind, CudaFunction)>,
    launches: AtomicU64,
    /// The first launch that failed (torch's ops ran in its place, as for every one since).
    failed: Mutex<Option<String>>,
}

impl Loaded {
    fn failure(&self) -> MutexGuard<'_, Option<String>> {
        self.failed.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// `kernel`'s entry point for `kind`, if it has one.
    fn function(&self, kernel: Kernel, kind: tch::Kind) -> Option<&CudaFunction> {
        self.functions.iter().find(|(k, t, _)| *k == kernel && *t == kind).map(|(_, _, f)| f)
    }
}

/// GPU `index`'s entry point of `kernel` for `kind`, unless the kernels are not there or one
/// of their launches has failed.
fn usable(index: usize, kernel: Kernel, kind: tch::Kind) -> Option<(Arc<Loaded>, CudaFunction)> {
    let loaded = kernels_on(index).ok()?;
    if loaded.failure().is_some() {
        return None;
    }
    let function = loaded.function(kernel, kind)?.clone();
    Some((loaded, function))
}

/// Each GPU's kernels, or why it has none, by GPU index.
type ByGpu = HashMap<usize, Result<Arc<Loaded>, String>>;

/// GPU `index`'s kernels, or why it has none: compiled on first use, once.
fn kernels_on(index: usize) -> Result<Arc<Loaded>, String> {
    static LOADED: OnceLock<Mutex<ByGpu>> = OnceLock::new();
    let mut by_gpu = LOADED.get_or_init(Default::default).lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    by_gpu.entry(index).or_insert_with(|| load(index).map(Arc::new)).clone()
}

fn load(index: usize) -> Result<Loaded, String> {
    // SAFETY: only probes whether the library can be opened.
    if !unsafe { cudarc::driver::sys::is_culib_present() } {
        return Err("libcuda is not on the library path".into());
    }
    let context = CudaContext::new(index).map_err(|e| format!("GPU {index}'s primary context: {e:?}"))?;
    let (major, minor) = context.compute_capability().map_err(|e| format!("GPU {index}'s compute capability: {e:?}"))?;
    // Leaked once per GPU: NVRTC's options take the architecture's name as a static string.
    let arch: &'static str = Box::leak(format!("compute_{major}{minor}").into_boxed_str());
    let module = context.load_module(compile(arch)?).map_err(|e| format!("loading the {arch} PTX: {e:?}"))?;
    let functions = ENTRIES
        .iter()
        .map(|&(name, kernel, kind)| module.load_function(name).map(|f| (kernel, kind, f)).map_err(|e| format!("{name}: {e:?}")))
        .collect::<Result<_, _>>()?;
    Ok(Loaded { context, functions, launches: AtomicU64::new(0), failed: Mutex::new(None) })
}

/// Where the fused kernels stand on GPU `index`, compiling them if this is the first ask.
pub(crate) fn status(index: usize) -> FusedKernels {
    let loaded = match kernels_on(index) {
        Ok(loaded) => loaded,
        Err(why) => return FusedKernels::Unavailable(why),
    };
    let failed = loaded.failure().clone();
    match failed {
        Some(why) => FusedKernels::Unavailable(format!("a launch failed: {why}")),
        None => FusedKernels::Compiled { launches: loaded.launches.load(Ordering::Relaxed) },
    }
}

/// For `h` and `grad` of one shape, `[..., cols]`, of one GPU and kind (f32 or bf16):
/// `grad · gelu′(h)` (written over `grad`'s buffer), `gelu(h)`, and the sums of the first over
/// every axis but the last, in `grad`'s kind. `Err` hands `grad` back untouched where the
/// kernels are not available, a launch failed, or the tensors are not contiguous.
pub(crate) fn gelu_backward(h: &tch::Tensor, grad: tch::Tensor) -> Result<[tch::Tensor; 3], tch::Tensor> {
    let tch::Device::Cuda(index) = h.device() else { return Err(grad) };
    let fits = grad.size() == h.size() && grad.kind() == h.kind() && grad.device() == h.device() && h.is_contiguous() && grad.is_contiguous();
    let Some((loaded, function)) = fits.then(|| usable(index, Kernel::GeluBackward, h.kind())).flatten() else { return Err(grad) };
    let cols = h.size().last().copied().unwrap_or(1).max(1);
    let rows = h.numel() as i64 / cols;
    // `act` and `partial` are new allocations, which torch aligns to 512 bytes.
    let grid = Grid::of(rows, cols, h.kind().elt_size_in_bytes() as i64, aligned(&[h, &grad]));
    let act = h.empty_like();
    let partial = tch::Tensor::empty([grid.row_blocks as i64, cols], (tch::Kind::Float, h.device()));
    match launch(&loaded, &function, index, &[h, &grad, &act, &partial], [rows, cols], grid) {
        Ok(()) => Ok([grad, act, partial.sum_dim_intlist(0, false, tch::Kind::Float).to_kind(h.kind())]),
        Err(()) => Err(grad),
    }
}

/// The cross-entropy's gradient from the logits `x: [rows, vocab]` (contiguous, f32 or bf16,
/// on one GPU), each row's log-sum-exp `lse` and incoming gradient `g` (`[rows, 1]` f32) and
/// `target` (`[rows, 1]` int64): `g · (softmax(x) − onehot(target))` in `x`'s kind. `None`
/// where the kernels are not available, a launch failed, or an input is not laid out so.
pub(crate) fn cross_entropy_backward(x: &tch::Tensor, lse: &tch::Tensor, g: &tch::Tensor, target: &tch::Tensor) -> Option<tch::Tensor> {
    let tch::Device::Cuda(index) = x.device() else { return None };
    let &[rows, cols] = x.size().as_slice() else { return None };
    let per_row = |t: &tch::Tensor, kind| t.size() == [rows, 1] && t.kind() == kind && t.device() == x.device() && t.is_contiguous();
    let fits = x.is_contiguous() && per_row(lse, tch::Kind::Float) && per_row(g, tch::Kind::Float) && per_row(target, tch::Kind::Int64);
    let (loaded, function) = fits.then(|| usable(index, Kernel::CrossEntropyBackward, x.kind())).flatten()?;
    // `grad` is a new allocation, which torch aligns to 512 bytes.
    let grid = Grid::of(rows, cols, x.kind().elt_size_in_bytes() as i64, aligned(&[x]));
    let grad = x.empty_like();
    launch(&loaded, &function, index, &[x, lse, g, target, &grad], [rows, cols], grid).ok().map(|()| grad)
}

/// Whether every one of `tensors` starts on 16 bytes (what a thread's wide loads need).
fn aligned(tensors: &[&tch::Tensor]) -> bool {
    tensors.iter().all(|t| (t.data_ptr() as usize).is_multiple_of(16))
}

/// Queues `function` over `grid` on GPU `index`'s current stream, for the kernel's `buffers`
/// (in its parameters' order, of the shapes it indexes them by for `rows × cols`), and counts
/// the launch. A failed launch is kept as the kernels' failure: torch's ops run from then on.
fn launch(loaded: &Loaded, function: &CudaFunction, index: usize, buffers: &[&tch::Tensor], [rows, cols]: [i64; 2], grid: Grid) -> Result<(), ()> {
    match queue(loaded, function, index, buffers, [rows, cols], grid) {
        Ok(()) => {
            loaded.launches.fetch_add(1, Ordering::Relaxed);
            Ok(())
        }
        Err(why) => {
            loaded.failure().get_or_insert(why);
            Err(())
        }
    }
}

/// The launch itself: the buffers' addresses, then `rows`, `cols`, and the grid's rows a
/// block and columns a thread, the scalars every kernel of `fused.cu` takes last.
fn queue(loaded: &Loaded, function: &CudaFunction, index: usize, buffers: &[&tch::Tensor], [rows, cols]: [i64; 2], grid: Grid) -> Result<(), String> {
    let stream = current_stream(index)?;
    let pointers: Vec<u64> = buffers.iter().map(|t| t.data_ptr() as u64).collect();
    let config = LaunchConfig { grid_dim: (grid.col_blocks, grid.row_blocks, 1), block_dim: (grid.threads, 1, 1), shared_mem_bytes: 0 };
    // SAFETY: torch owns the stream and keeps it alive past this launch. The pointers are the
    // buffers the kernel indexes, of the shapes it indexes them by, and torch's allocator
    // reuses their memory only after the work queued on this stream.
    let launched = unsafe {
        let stream = loaded.context.wrap_borrowed_stream(stream as cudarc::driver::sys::CUstream);
        let mut launch = stream.launch_builder(function);
        for pointer in &pointers {
            launch.arg(pointer);
        }
        launch.arg(&rows).arg(&cols).arg(&grid.rows_per_block).arg(&grid.vector);
        launch.launch(config)
    };
    launched.map(|_| ()).map_err(|e| format!("{e:?}"))
}

#[cfg(test)]
mod tests {
    use super::super::tests::{loss_case, max_rel, LOSS_CASES};
    use super::*;

    /// `t`'s values `offset` elements into a larger buffer: contiguous, and for an offset of
    /// one no longer on a 16-byte boundary.
    fn at_offset(t: tch::Tensor, offset: i64) -> tch::Tensor {
        t.flatten(0, -1).pad([offset, 0], "constant", None).narrow(0, offset, t.numel() as i64).reshape(t.size())
    }

    /// The fused kernel against torch's GELU, GELU gradient and sum over rows, f32 and bf16, at
    /// the host test's shapes, one with more rows than 64 a block leaves the grid room for, and
    /// with every shape once more from buffers that start one element past a 16-byte boundary
    /// (where a thread must take one column, not 16 bytes of them).
    #[test]
    fn fused_gelu_backward_matches_torchs_ops() {
        if !tch::Cuda::is_available() {
            return;
        }
        if let FusedKernels::Unavailable(why) = status(0) {
            panic!("the fused kernels on GPU 0: {why}");
        }
        let gpu = tch::Device::Cuda(0);
        let more_rows_than_the_grid_takes_at_64 = ([4_200_000, 1, 1], tch::Kind::Float, 1e-6);
        let cases = super::super::tests::CASES.into_iter().chain([more_rows_than_the_grid_takes_at_64]);
        for ((shape, kind, tol), offset) in cases.flat_map(|case| [(case, 0), (case, 1)]) {
            tch::manual_seed(7);
            let h = at_offset((tch::Tensor::randn(shape, (tch::Kind::Float, gpu)) * 3.0).to_kind(kind), offset);
            let grad = at_offset(tch::Tensor::randn(shape, (tch::Kind::Float, gpu)).to_kind(kind), offset);
            let want_dh = h.gelu_backward(&grad, "none");
            let want = [want_dh.shallow_clone(), h.gelu("none"), want_dh.reshape([-1, shape[shape.len() - 1]]).sum_dim_intlist(0, false, kind)];
            let grad_in = at_offset(grad.copy(), offset);
            assert_eq!(!(grad_in.data_ptr() as usize).is_multiple_of(16), offset > 0, "the buffer's alignment");
            let got = gelu_backward(&h, grad_in).unwrap_or_else(|_| panic!("{shape:?} {kind:?}: the kernel did not run"));
            let FusedKernels::Compiled { launches } = status(0) else { panic!("{shape:?} {kind:?}: {:?}", status(0)) };
            assert!(launches > 0);
            for (name, (got, want)) in ["dh", "gelu", "sum"].iter().zip(got.iter().zip(&want)) {
                assert_eq!(got.size(), want.size(), "{name}");
                // A sum over up to 4.2 M rows in another order than torch's.
                let tol = if *name == "sum" { tol.max(1e-4) } else { tol };
                let err = max_rel(got, want);
                assert!(err <= tol, "{shape:?} {kind:?} offset {offset} {name}: {err:.2e}");
            }
        }
    }

    /// The cross-entropy backward against torch's softmax at the host test's cases, from
    /// logits on a 16-byte boundary and one element past one (a thread then takes one column).
    #[test]
    fn fused_cross_entropy_backward_matches_torchs_ops() {
        if !tch::Cuda::is_available() {
            return;
        }
        for ((shape, kind, tol), offset) in LOSS_CASES.into_iter().flat_map(|case| [(case, 0), (case, 1)]) {
            let ([x, lse, g, target], want) = loss_case(shape, kind, tch::Device::Cuda(0));
            let x = at_offset(x, offset);
            assert_eq!(!(x.data_ptr() as usize).is_multiple_of(16), offset > 0, "the buffer's alignment");
            let got = cross_entropy_backward(&x, &lse, &g, &target).unwrap_or_else(|| panic!("{shape:?} {kind:?}: the kernel did not run: {:?}", status(0)));
            assert_eq!(got.kind(), kind);
            let err = max_rel(&got, &want);
            assert!(err <= tol, "{shape:?} {kind:?} offset {offset}: {err:.2e}");
        }
    }
}
