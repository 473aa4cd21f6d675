// CUDA graphs of torch's work, for sampo_ops::graph (feature `cuda`, the GPU build only: it
// includes CUDA's headers and links libtorch_cuda). Same conventions as torch_shim.cpp: each
// entry returns nullptr or an error message the caller frees with sampo_shim_free_error
// (see guarded.h).

#include <ATen/cuda/CUDAGeneratorImpl.h>
#include <ATen/cuda/CUDAGraph.h>
#include <c10/cuda/CUDACachingAllocator.h>
#include <c10/core/DeviceGuard.h>
#include <c10/core/Event.h>
#include <c10/cuda/CUDAStream.h>

#include "guarded.h"

extern "C" void sampo_shim_free_error(char *error);

// A graph being captured or captured, with the side stream it is captured on, the stream that
// was current before (torch captures only on a stream other than the default one), the memory
// pool its buffers come from, and a copy of the GPU's generator from before the capture.
struct Graph {
    Graph(c10::cuda::CUDAStream stream, c10::cuda::CUDAStream caller) : stream(stream), caller(caller) {}
    at::cuda::CUDAGraph graph;
    c10::cuda::CUDAStream stream;
    c10::cuda::CUDAStream caller;
    at::cuda::MempoolId_t pool{0, 0};
    at::Generator generator_before;
    bool capturing = false;
};

// GPU `index` as a device: guarded through c10's device-generic guard, whose CUDA side lives
// in libc10_cuda (c10's CUDAGuard header would compile CUDA runtime calls into this file).
static c10::Device cuda_device(c10::DeviceIndex index) { return c10::Device(c10::DeviceType::CUDA, index); }

// `to` waits for what `from` has queued so far, without blocking the host: an event, through
// c10's device-generic one (which calls into libc10_cuda, so this file links no CUDA runtime).
static void wait_for(c10::cuda::CUDAStream from, c10::cuda::CUDAStream to) {
    c10::Event event(c10::DeviceType::CUDA);
    event.record(from.unwrap());
    event.block(to.unwrap());
}

// A new graph for GPU `index`, and its side stream made current (after it has waited for the
// current one): what runs from here on, until sampo_shim_graph_capture_begin, is the warm-up
// torch asks for before a capture (cuBLAS and cuDNN set up their workspaces on first use).
extern "C" char *sampo_shim_graph_new(int index, void **out) {
    return guarded([&] {
        auto device = static_cast<c10::DeviceIndex>(index);
        c10::DeviceGuard guard(cuda_device(device));
        auto caller = c10::cuda::getCurrentCUDAStream(device);
        // From the high-priority pool, which nothing else draws from: the warm-up's outputs
        // are read on the caller's stream without torch being told (recordStream), so their
        // memory, once freed, must not go to another thread's side stream (the batches'
        // preparation takes its stream from the low-priority pool) while those reads queue.
        auto side = c10::cuda::getStreamFromPool(/*isHighPriority=*/true, device);
        wait_for(caller, side);
        c10::cuda::setCurrentCUDAStream(side);
        *out = new Graph(side, caller);
    });
}

// Starts recording the side stream's work into the graph, on a memory pool of its own.
extern "C" char *sampo_shim_graph_capture_begin(void *graph) {
    return guarded([&] {
        auto g = static_cast<Graph *>(graph);
        c10::DeviceGuard device(cuda_device(g->stream.device_index()));
        g->pool = at::cuda::graph_pool_handle();
        g->generator_before = at::cuda::detail::getDefaultCUDAGenerator(g->stream.device_index()).clone();
        // Marked first: a capture_begin that throws part-way has set up the pool or the
        // generator already, and ending the capture undoes both.
        g->capturing = true;
        // Thread-local mode: CUDA work other threads queue meanwhile (a loader's uploads)
        // neither joins nor breaks the recording.
        g->graph.capture_begin(g->pool, cudaStreamCaptureModeThreadLocal);
    });
}

// What a capture that failed part-way leaves behind, undone: torch's capture_end throws before
// it hands the allocator's pool back and before the generator leaves capture mode, and every
// later draw on the GPU would then fail. Each step is tried whatever the others did.
static void undo_failed_capture(Graph *g) {
    auto index = g->stream.device_index();
    auto ignore = [](char *error) {
        if (error) sampo_shim_free_error(error);
    };
    ignore(guarded([&] { c10::cuda::CUDACachingAllocator::endAllocateToPool(index, g->pool); }));
    ignore(guarded([&] { c10::cuda::CUDACachingAllocator::releasePool(index, g->pool); }));
    ignore(guarded([&] {
        at::Generator generator = at::cuda::detail::getDefaultCUDAGenerator(index);
        generator.graphsafe_set_state(g->generator_before);
    }));
}

// Ends the recording (or, with `abandon`, ends a capture a failure cut short, discarding it)
// and makes the caller's stream current again, after the side stream's work.
extern "C" char *sampo_shim_graph_capture_end(void *graph, int abandon) {
    auto g = static_cast<Graph *>(graph);
    char *error = nullptr;
    if (g->capturing) {
        g->capturing = false;
        error = guarded([&] {
            c10::DeviceGuard device(cuda_device(g->stream.device_index()));
            g->graph.capture_end();
        });
        if (error) undo_failed_capture(g);
        if (abandon && error) {
            sampo_shim_free_error(error);
            error = nullptr;
        }
    }
    char *restore = guarded([&] {
        c10::cuda::setCurrentCUDAStream(g->caller);
        wait_for(g->stream, g->caller);
    });
    if (!error) return restore;
    if (restore) sampo_shim_free_error(restore);
    return error;
}

// Replays the recorded work on the current stream: same kernels, same buffers.
extern "C" char *sampo_shim_graph_replay(void *graph) {
    return guarded([&] {
        auto g = static_cast<Graph *>(graph);
        c10::DeviceGuard device(cuda_device(g->stream.device_index()));
        g->graph.replay();
    });
}

extern "C" void sampo_shim_graph_free(void *graph) { delete static_cast<Graph *>(graph); }

// GPU `index`'s current stream (torch's, or a capture's side stream), as the CUDA handle our
// own kernels are launched on.
extern "C" char *sampo_shim_current_stream(int index, void **out) {
    return guarded([&] { *out = c10::cuda::getCurrentCUDAStream(static_cast<c10::DeviceIndex>(index)).stream(); });
}
