//! Safe calls into `shim/cuda_graph.cpp` (feature `cuda`): torch's `CUDAGraph`, captured on a
//! side stream of its own and replayed on the current one; and the current stream itself.

use std::ffi::{c_char, c_int, c_void};

use super::shim::shim_result;

extern "C" {
    fn sampo_shim_graph_new(index: c_int, out: *mut *mut c_void) -> *mut c_char;
    fn sampo_shim_graph_capture_begin(graph: *mut c_void) -> *mut c_char;
    fn sampo_shim_graph_capture_end(graph: *mut c_void, abandon: c_int) -> *mut c_char;
    fn sampo_shim_graph_replay(graph: *mut c_void) -> *mut c_char;
    fn sampo_shim_graph_free(graph: *mut c_void);
    fn sampo_shim_current_stream(index: c_int, out: *mut *mut c_void) -> *mut c_char;
}

/// A torch `CUDAGraph` and the side stream it is captured on.
#[derive(Debug)]
pub(crate) struct Graph(*mut c_void);

// SAFETY: torch's CUDAGraph may be replayed and freed from any thread (a replay launches on
// that thread's current stream). Not Sync: two replays at once would write the same buffers.
unsafe impl Send for Graph {}

impl Graph {
    /// A graph for GPU `index`, its side stream now current (after it has waited for the
    /// stream that was): the warm-up runs there, then [`Graph::begin`] starts the recording.
    pub(crate) fn new(index: usize) -> Result<Graph, String> {
        let mut out = std::ptr::null_mut();
        // SAFETY: a plain index in; on success the shim wrote a new graph into `out`.
        shim_result(unsafe { sampo_shim_graph_new(index as c_int, &mut out) })?;
        Ok(Graph(out))
    }

    pub(crate) fn begin(&self) -> Result<(), String> {
        // SAFETY: a live graph of ours.
        shim_result(unsafe { sampo_shim_graph_capture_begin(self.0) })
    }

    /// Ends the recording, or with `abandon` discards one a failure cut short, and makes the
    /// caller's stream current again. Safe to call once the warm-up alone has run.
    pub(crate) fn end(&self, abandon: bool) -> Result<(), String> {
        // SAFETY: a live graph of ours.
        shim_result(unsafe { sampo_shim_graph_capture_end(self.0, abandon as c_int) })
    }

    pub(crate) fn replay(&self) {
        // SAFETY: a live, captured graph of ours.
        if let Err(message) = shim_result(unsafe { sampo_shim_graph_replay(self.0) }) {
            panic!("torch CUDA graph replay: {message}");
        }
    }
}

impl Drop for Graph {
    fn drop(&mut self) {
        // SAFETY: freed once; nothing replays it after this.
        unsafe { sampo_shim_graph_free(self.0) }
    }
}

/// GPU `index`'s current CUDA stream (a `cudaStream_t`): where torch queues its next kernel,
/// and where a capture records.
pub(crate) fn current_stream(index: usize) -> Result<*mut c_void, String> {
    let mut out = std::ptr::null_mut();
    // SAFETY: a plain index in; on success the shim wrote the stream's handle into `out`.
    shim_result(unsafe { sampo_shim_current_stream(index as c_int, &mut out) })?;
    Ok(out)
}
