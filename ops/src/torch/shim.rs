//! Safe calls into `shim/torch_shim.cpp`: torch's autograd engine run from a graph edge with
//! incoming gradients, block-causal attention by query chunks with its own backward,
//! torch's fused AdamW kernel, its GPU allocator's peak, and uploads through its pinned host
//! allocator. A C++ exception comes back as a panic carrying torch's message, as `tch`'s own
//! unchecked calls do.

use std::ffi::{c_char, c_double, c_int, c_void, CStr};

type Handle = *mut c_void;

extern "C" {
    fn sampo_shim_free_error(error: *mut c_char);
    fn sampo_shim_grad_edge(output: Handle, edge: *mut *mut c_void) -> *mut c_char;
    fn sampo_shim_free_edge(edge: *mut c_void);
    fn sampo_shim_backward(
        edges: *const *mut c_void,
        grads: *const Handle,
        noutputs: c_int,
        inputs: *const Handle,
        ninputs: c_int,
        results: *mut Handle,
    ) -> *mut c_char;
    fn sampo_shim_take_memory_peak(index: c_int, peak: *mut i64) -> *mut c_char;
    fn sampo_shim_use_side_stream(index: c_int) -> *mut c_char;
    fn sampo_shim_sync_current_stream(index: c_int) -> *mut c_char;
    fn sampo_shim_set_deterministic(on: c_int) -> *mut c_char;
    fn sampo_shim_rng_state(index: c_int, out: *mut Handle) -> *mut c_char;
    fn sampo_shim_trace_start(cuda: c_int) -> *mut c_char;
    fn sampo_shim_trace_save(path: *const c_char) -> *mut c_char;
    fn sampo_shim_set_rng_state(index: c_int, state: Handle) -> *mut c_char;
    fn sampo_shim_upload_pinned(data: *const f32, sizes: *const i64, ndim: c_int, index: c_int, out: *mut Handle) -> *mut c_char;
    fn sampo_shim_chunked_attention(q: Handle, k: Handle, v: Handle, sizes: *const i64, allowed: *const Handle, n: c_int, out: *mut Handle) -> *mut c_char;
    fn sampo_shim_on_autograd_thread(gpu: c_int, work: extern "C" fn(*mut c_void) -> c_int, context: *mut c_void) -> *mut c_char;
    fn sampo_shim_qkv_attention(qkv: Handle, heads: i64, sizes: *const i64, allowed: *const Handle, n: c_int, out: *mut Handle) -> *mut c_char;
    fn sampo_shim_fused_adamw(
        params: *const Handle,
        grads: *const Handle,
        exp_avgs: *const Handle,
        exp_avg_sqs: *const Handle,
        n: c_int,
        step: Handle,
        grad_scale: Handle,
        lr: c_double,
        beta1: c_double,
        beta2: c_double,
        weight_decay: c_double,
        eps: c_double,
    ) -> *mut c_char;
}

fn handle(t: &tch::Tensor) -> Handle {
    t.as_ptr() as Handle
}

/// Panics with torch's message if the call failed.
fn check(error: *mut c_char, what: &str) {
    if let Err(message) = shim_result(error) {
        panic!("torch {what}: {message}");
    }
}

/// torch's message if the call failed (the shim's copy, freed here).
pub(crate) fn shim_result(error: *mut c_char) -> Result<(), String> {
    if error.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null error is a NUL-terminated string the shim allocated for us to free.
    let message = unsafe { CStr::from_ptr(error) }.to_string_lossy().into_owned();
    // SAFETY: freed once, by the shim that allocated it.
    unsafe { sampo_shim_free_error(error) };
    Err(message)
}

/// Where torch's autograd graph of one output begins (its grad_fn and output slot): what
/// the graph's backward starts from, without holding the output's buffer.
#[derive(Debug)]
pub(crate) struct GradEdge(*mut c_void);

// SAFETY: an edge is a shared pointer to a graph node (atomic reference count); torch's engine
// runs nodes on its own threads and locks a node it mutates. Sync because burn's graph holds
// the edge behind an Arc; nothing here touches the node but the engine.
unsafe impl Send for GradEdge {}
unsafe impl Sync for GradEdge {}

impl GradEdge {
    /// The edge of `output`, which torch's autograd recorded.
    pub(crate) fn of(output: &tch::Tensor) -> Self {
        let mut edge = std::ptr::null_mut();
        // SAFETY: a live tensor; on success the shim wrote a new edge we now own.
        check(unsafe { sampo_shim_grad_edge(handle(output), &mut edge) }, "gradient edge");
        GradEdge(edge)
    }
}

impl Drop for GradEdge {
    fn drop(&mut self) {
        // SAFETY: the edge was made by sampo_shim_grad_edge and is freed once.
        unsafe { sampo_shim_free_edge(self.0) }
    }
}

/// The gradients of the leaves `inputs`, given the gradient `grads[i]` of the output whose
/// graph starts at `edges[i]`; leaves the outputs do not reach get zeros. Frees the graph's
/// buffers.
pub(crate) fn backward(edges: &[&GradEdge], grads: &[&tch::Tensor], inputs: &[&tch::Tensor]) -> Vec<tch::Tensor> {
    assert_eq!(edges.len(), grads.len(), "one incoming gradient per output");
    let roots: Vec<*mut c_void> = edges.iter().map(|e| e.0).collect();
    let gs: Vec<Handle> = grads.iter().map(|t| handle(t)).collect();
    let ins: Vec<Handle> = inputs.iter().map(|t| handle(t)).collect();
    let mut results: Vec<Handle> = vec![std::ptr::null_mut(); ins.len()];
    // SAFETY: live edges and tensors for the call's duration; on success the shim wrote one
    // new tensor handle per input into `results`, which the tch tensors now own.
    unsafe {
        check(sampo_shim_backward(roots.as_ptr(), gs.as_ptr(), roots.len() as c_int, ins.as_ptr(), ins.len() as c_int, results.as_mut_ptr()), "backward");
        results.into_iter().map(|r| tch::Tensor::from_ptr(r as *mut _)).collect()
    }
}

/// The peak of the bytes torch's caching allocator has handed out on GPU `index` since the
/// last call (`torch.cuda.max_memory_allocated` after `reset_peak_memory_stats`); the next
/// peak begins here.
pub(crate) fn take_memory_peak(index: usize) -> u64 {
    let mut peak = 0i64;
    // SAFETY: `peak` outlives the call, which writes it on success.
    check(unsafe { sampo_shim_take_memory_peak(index as c_int, &mut peak) }, "memory peak");
    peak as u64
}

/// Moves the calling thread's work on GPU `index` to a stream of its own (torch's pool).
pub(crate) fn use_side_stream(index: usize) {
    // SAFETY: plain values in, an error message or null out.
    check(unsafe { sampo_shim_use_side_stream(index as c_int) }, "side stream");
}

/// Waits for what the calling thread queued on its current stream of GPU `index`.
pub(crate) fn sync_current_stream(index: usize) {
    // SAFETY: plain values in, an error message or null out.
    check(unsafe { sampo_shim_sync_current_stream(index as c_int) }, "stream sync");
}

/// Torch's deterministic algorithms on or off, for every device (an error from an op without one).
pub(crate) fn set_deterministic(on: bool) {
    // SAFETY: a plain value in, an error message or null out.
    check(unsafe { sampo_shim_set_deterministic(on as c_int) }, "deterministic algorithms");
}

/// Runs `work` on torch's autograd thread for GPU `gpu` (for `None`, the CPU's: this thread),
/// as the backward of a node of torch's graph, and returns its result; a panic in `work`
/// resumes here. See the shim's `OnAutogradThread`: torch backward passes `work` runs there
/// run in line.
pub(crate) fn on_autograd_thread<T: Send, F: FnOnce() -> T + Send>(gpu: Option<usize>, work: F) -> T {
    struct Slot<F, T> {
        work: Option<F>,
        result: Option<std::thread::Result<T>>,
    }
    extern "C" fn run<F: FnOnce() -> T, T>(context: *mut c_void) -> c_int {
        // SAFETY: `context` is the `Slot` below, alive and not otherwise touched until the shim
        // returns, which is after this ran.
        let slot = unsafe { &mut *(context as *mut Slot<F, T>) };
        let work = slot.work.take().expect("the work runs once");
        slot.result = Some(std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)));
        0
    }
    let mut slot: Slot<F, T> = Slot { work: Some(work), result: None };
    // SAFETY: `run::<F, T>` reads `slot` through the pointer only while the shim runs.
    let error = unsafe { sampo_shim_on_autograd_thread(gpu.map_or(-1, |g| g as c_int), run::<F, T>, &mut slot as *mut Slot<F, T> as *mut c_void) };
    match slot.result {
        Some(Ok(value)) => {
            check(error, "backward on the autograd thread");
            value
        }
        Some(Err(panic)) => {
            // The shim's message, if any, says no more than the panic does; it is freed.
            let _ = shim_result(error);
            std::panic::resume_unwind(panic)
        }
        None => {
            check(error, "backward on the autograd thread");
            unreachable!("torch's autograd thread returned without running the work")
        }
    }
}

/// Starts torch's profiler: the operators this thread runs, and with `cuda` the GPU's kernels
/// and copies too.
pub(crate) fn trace_start(cuda: bool) {
    // SAFETY: a plain flag in.
    check(unsafe { sampo_shim_trace_start(cuda as c_int) }, "profiler start");
}

/// Stops the profiler and writes its Chrome trace to `path`, or drops it for `None`.
pub(crate) fn trace_save(path: Option<&std::path::Path>) {
    let path = path.map(|p| std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).expect("a trace path without NUL bytes"));
    // SAFETY: a NUL-terminated string live for the call, or null.
    check(unsafe { sampo_shim_trace_save(path.as_ref().map_or(std::ptr::null(), |p| p.as_ptr())) }, "profiler save");
}

/// The state of torch's default generator on GPU `gpu`, or on the CPU for `None`: what its
/// next draws are (dropout masks among them).
pub(crate) fn rng_state(gpu: Option<usize>) -> tch::Tensor {
    let mut out: Handle = std::ptr::null_mut();
    // SAFETY: a plain index in; on success the shim wrote a new tensor handle into `out`,
    // which the tch tensor owns.
    unsafe {
        check(sampo_shim_rng_state(gpu.map_or(-1, |i| i as c_int), &mut out), "generator state");
        tch::Tensor::from_ptr(out as *mut _)
    }
}

/// Puts that generator back into a state [`rng_state`] returned.
pub(crate) fn set_rng_state(gpu: Option<usize>, state: &tch::Tensor) {
    // SAFETY: `state` is a live tensor handle for the duration of the call, which copies it.
    check(unsafe { sampo_shim_set_rng_state(gpu.map_or(-1, |i| i as c_int), handle(state)) }, "generator state");
}

/// `values` as an f32 tensor of `sizes` on GPU `index`, staged in pinned host memory and
/// copied without waiting for the kernels already queued there.
pub(crate) fn upload_pinned(values: &[f32], sizes: &[i64], index: usize) -> tch::Tensor {
    assert_eq!(values.len() as i64, sizes.iter().product::<i64>(), "one value per element");
    let mut out: Handle = std::ptr::null_mut();
    // SAFETY: `values` holds the elements `sizes` describes and outlives the call, which copies
    // them; on success the shim wrote a new tensor handle into `out`, which the tch tensor owns.
    unsafe {
        let error = sampo_shim_upload_pinned(values.as_ptr(), sizes.as_ptr(), sizes.len() as c_int, index as c_int, &mut out);
        check(error, "pinned upload");
        tch::Tensor::from_ptr(out as *mut _)
    }
}

/// Attention under a block-causal mask by query chunks, as one node of torch's graph: chunk
/// `i` (the next `sizes[i]` queries of `q: [batch, heads, len, d]`) attends to the keys up to
/// its own end under SDPA's `allowed[i]` (`true` = may attend; none = every such key). Its
/// backward adds each chunk's key and value gradients into one buffer of the whole length
/// (a composition of `narrow`s would pad each to the whole length with zeros first). The last
/// chunk ends at `len`.
pub(crate) fn chunked_attention(q: &tch::Tensor, k: &tch::Tensor, v: &tch::Tensor, sizes: &[i64], allowed: &[Option<tch::Tensor>]) -> tch::Tensor {
    with_chunk_masks(sizes, allowed, "chunked attention", |masks, out| {
        // SAFETY: the tensors and the masks' handles outlive the call.
        unsafe { sampo_shim_chunked_attention(handle(q), handle(k), handle(v), sizes.as_ptr(), masks, sizes.len() as c_int, out) }
    })
}

/// [`chunked_attention`] straight from the fused projection `qkv: [batch, len, 3·width]`
/// (each position's queries, keys and values side by side, `heads` heads in order within each)
/// → `[batch, len, width]`: the heads are views of `qkv`, the output comes out with its heads
/// merged, and the backward writes the three gradients into one buffer of `qkv`'s layout.
pub(crate) fn qkv_attention(qkv: &tch::Tensor, heads: i64, sizes: &[i64], allowed: &[Option<tch::Tensor>]) -> tch::Tensor {
    with_chunk_masks(sizes, allowed, "qkv attention", |masks, out| {
        // SAFETY: the tensors and the masks' handles outlive the call.
        unsafe { sampo_shim_qkv_attention(handle(qkv), heads, sizes.as_ptr(), masks, sizes.len() as c_int, out) }
    })
}

/// Runs `call` with the chunks' masks as handles (null for none) and a slot for the output
/// handle, and takes ownership of the tensor the shim wrote there.
fn with_chunk_masks(sizes: &[i64], allowed: &[Option<tch::Tensor>], what: &str, call: impl FnOnce(*const Handle, *mut Handle) -> *mut c_char) -> tch::Tensor {
    assert_eq!(sizes.len(), allowed.len(), "one mask (or none) per chunk");
    let masks: Vec<Handle> = allowed.iter().map(|m| m.as_ref().map_or(std::ptr::null_mut(), handle)).collect();
    let mut out: Handle = std::ptr::null_mut();
    check(call(masks.as_ptr(), &mut out), what);
    // SAFETY: on success the shim wrote a new tensor handle into `out`, which the tch tensor
    // now owns.
    unsafe { tch::Tensor::from_ptr(out as *mut _) }
}

/// The scalars of one fused AdamW step (torch's `_fused_adamw_` arguments).
#[derive(Debug, Clone, Copy)]
pub(crate) struct FusedAdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub weight_decay: f64,
    pub eps: f64,
}

/// One AdamW step of torch's fused kernel over one parameter group, in place on `params`,
/// `exp_avgs` and `exp_avg_sqs` (each list element the shape, kind and device of its
/// gradient in `grads`; views into larger buffers are updated where they lie); `step` is the
/// step number, from 1, as a one-element f32 tensor on their device. With `grad_scale` (the
/// same kind of tensor) the kernel divides each gradient by it and writes the quotient back
/// into `grads`.
pub(crate) fn fused_adamw(
    params: &[tch::Tensor],
    grads: &[tch::Tensor],
    exp_avgs: &[tch::Tensor],
    exp_avg_sqs: &[tch::Tensor],
    step: &tch::Tensor,
    grad_scale: Option<&tch::Tensor>,
    s: FusedAdamW,
) {
    let n = params.len();
    assert!(grads.len() == n && exp_avgs.len() == n && exp_avg_sqs.len() == n, "one gradient and two moments per parameter");
    let handles = |ts: &[tch::Tensor]| ts.iter().map(handle).collect::<Vec<_>>();
    let [p, g, m, v] = [params, grads, exp_avgs, exp_avg_sqs].map(handles);
    let grad_scale = grad_scale.map_or(std::ptr::null_mut(), handle);
    // SAFETY: live tch tensors (a null grad_scale is none); the shim writes into the
    // parameters, the moments and, with a grad_scale, the gradients only.
    let error = unsafe {
        sampo_shim_fused_adamw(
            p.as_ptr(),
            g.as_ptr(),
            m.as_ptr(),
            v.as_ptr(),
            n as c_int,
            handle(step),
            grad_scale,
            s.lr,
            s.beta1,
            s.beta2,
            s.weight_decay,
            s.eps,
        )
    };
    check(error, "_fused_adamw_");
}
