// Torch entry points tch does not bind, called from sampo_ops::torch::shim. Each returns
// nullptr on success or an error message the caller frees with sampo_shim_free_error; no C++
// exception crosses into Rust. Tensors are tch's handles (`torch::Tensor *`, i.e. `at::Tensor *`).

#include <ATen/Context.h>
#include <ATen/DeviceAccelerator.h>
#include <ATen/ops/_fused_adamw.h>
#include <ATen/ops/cat.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/scaled_dot_product_attention.h>
#include <ATen/ops/ones_like.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <torch/csrc/autograd/autograd.h>
#include <torch/csrc/autograd/custom_function.h>
#include <torch/csrc/autograd/edge.h>
#include <torch/csrc/autograd/engine.h>
#include <torch/csrc/autograd/profiler_kineto.h>
#include <torch/csrc/autograd/variable.h>
#include <c10/core/impl/VirtualGuardImpl.h>

#include "guarded.h"

#include <cstdlib>
#include <cstring>
#include <exception>
#include <mutex>
#include <set>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

using tensor = at::Tensor *;

// What an error message is when copying the message itself fails; never freed.
static char out_of_memory[] = "out of memory (copying a torch error message)";

extern "C" char *sampo_shim_error_of(const char *what) {
    char *copy = strdup(what);
    return copy ? copy : out_of_memory;
}

extern "C" void sampo_shim_free_error(char *error) {
    if (error != out_of_memory) free(error);
}

// The entry into the autograd graph that produced `output` (its grad_fn and output slot),
// held in place of the tensor, so an island's output buffer is freed when nothing else
// needs it rather than kept alive until backward by the graph's root.
extern "C" char *sampo_shim_grad_edge(tensor output, void **edge) {
    return guarded([&] {
        auto e = torch::autograd::impl::gradient_edge(*output);
        TORCH_CHECK(e.is_valid(), "the island's output has no autograd graph (does it require grad?)");
        *edge = new torch::autograd::Edge(std::move(e));
    });
}

extern "C" void sampo_shim_free_edge(void *edge) { delete static_cast<torch::autograd::Edge *>(edge); }

// Runs torch's engine from `edges` (one per output, see sampo_shim_grad_edge) with `grads` as
// the outputs' gradients, and writes the gradients of the leaves `inputs` into `results`
// (new handles; zeros for a leaf the outputs do not reach). Frees the graph's buffers.
extern "C" char *sampo_shim_backward(void **edges, tensor *grads, int noutputs, tensor *inputs, int ninputs,
                                     tensor *results) {
    return guarded([&] {
        torch::autograd::edge_list roots, leaves;
        torch::autograd::variable_list gs;
        for (int i = 0; i < noutputs; ++i) {
            roots.push_back(*static_cast<torch::autograd::Edge *>(edges[i]));
            gs.push_back(*grads[i]);
        }
        for (int i = 0; i < ninputs; ++i) leaves.push_back(torch::autograd::impl::gradient_edge(*inputs[i]));
        auto got = torch::autograd::Engine::get_default_engine().execute(roots, gs, /*keep_graph=*/false,
                                                                          /*create_graph=*/false,
                                                                          /*accumulate_grad=*/false, leaves);
        for (int i = 0; i < ninputs; ++i) {
            if (!got[i].defined()) got[i] = at::zeros_like(*inputs[i]);
        }
        // Nothing below throws: either every result is handed over or none is.
        for (int i = 0; i < ninputs; ++i) results[i] = new at::Tensor(std::move(got[i]));
    });
}

// The peak of the bytes the accelerator's caching allocator (CUDA's) has handed out on device
// `index` since the last reset (what torch.cuda.max_memory_allocated reports), and a new peak
// begun from here.
extern "C" char *sampo_shim_take_memory_peak(int index, int64_t *peak) {
    return guarded([&] {
        auto stats = at::accelerator::getDeviceStats(index);
        *peak = stats.allocated_bytes[static_cast<size_t>(c10::CachingAllocator::StatType::AGGREGATE)].peak;
        at::accelerator::resetPeakStats(index);
    });
}

// `sizes` of f32 host data as a new tensor on GPU `index`: copied into a pinned block of torch's
// host allocator, then to the GPU asynchronously on the current stream. A copy from pageable
// memory first waits for every kernel already queued; this one does not. The allocator keeps
// the pinned block until the copy has run, so `data` may be reused as soon as this returns.
extern "C" char *sampo_shim_upload_pinned(const float *data, const int64_t *sizes, int ndim, int index, tensor *out) {
    return guarded([&] {
        auto host = at::from_blob(const_cast<float *>(data), at::IntArrayRef(sizes, ndim), at::kFloat);
        auto device = at::Device(at::kCUDA, static_cast<c10::DeviceIndex>(index));
        *out = new at::Tensor(host.pin_memory().to(device, /*non_blocking=*/true));
    });
}

// The default generator of GPU `index`, or the CPU's for a negative index.
static at::Generator default_generator(int index) {
    auto device = index < 0 ? c10::Device(c10::DeviceType::CPU) : c10::Device(c10::DeviceType::CUDA, static_cast<c10::DeviceIndex>(index));
    return at::globalContext().defaultGenerator(device);
}

// That generator's state (as torch.cuda.get_rng_state returns it): what it draws next.
extern "C" char *sampo_shim_rng_state(int index, tensor *out) {
    return guarded([&] {
        auto generator = default_generator(index);
        std::lock_guard<std::mutex> lock(generator.mutex());
        *out = new at::Tensor(generator.get_state());
    });
}

// Sets that generator back to a state sampo_shim_rng_state returned.
extern "C" char *sampo_shim_set_rng_state(int index, tensor state) {
    return guarded([&] {
        auto generator = default_generator(index);
        std::lock_guard<std::mutex> lock(generator.mutex());
        generator.set_state(*state);
    });
}

// Makes a stream of torch's pool the calling thread's current one on GPU `index`: what this
// thread queues from here on runs beside the kernels other threads queue on theirs.
extern "C" char *sampo_shim_use_side_stream(int index) {
    return guarded([&] {
        c10::impl::VirtualGuardImpl cuda(c10::DeviceType::CUDA);
        auto device = c10::Device(c10::DeviceType::CUDA, static_cast<c10::DeviceIndex>(index));
        at::accelerator::setCurrentStream(cuda.getStreamFromGlobalPool(device));
    });
}

// Waits until the calling thread's current stream on GPU `index` has run everything queued on
// it (and nothing else: other streams keep running).
extern "C" char *sampo_shim_sync_current_stream(int index) {
    return guarded([&] { at::accelerator::getCurrentStream(static_cast<c10::DeviceIndex>(index)).synchronize(); });
}

// Torch's deterministic algorithms on or off, an op without one an error. Not warnings: in
// warn-only mode torch's cuDNN attention keeps its non-deterministic backward and merely
// warns, so two runs of one step still differ.
extern "C" char *sampo_shim_set_deterministic(int on) {
    return guarded([&] { at::globalContext().setDeterministicAlgorithms(on != 0, /*warn_only=*/false); });
}

static std::vector<at::Tensor> list(tensor *ts, int n) {
    std::vector<at::Tensor> out;
    for (int i = 0; i < n; ++i) out.push_back(*ts[i]);
    return out;
}

// One AdamW step of torch's fused multi-tensor kernel (`torch.optim.AdamW(fused=True)`'s) over
// one parameter group of `n` tensors, in place: params, exp_avgs and exp_avg_sqs are updated;
// `step` holds the step number (from 1) as a one-element f32 tensor on their device; a non-null
// `grad_scale` (the same kind of tensor) divides the gradients, which get the quotient written back.
extern "C" char *sampo_shim_fused_adamw(tensor *params, tensor *grads, tensor *exp_avgs, tensor *exp_avg_sqs, int n,
                                        tensor step, tensor grad_scale, double lr, double beta1, double beta2,
                                        double weight_decay, double eps) {
    return guarded([&] {
        std::vector<at::Tensor> steps(n, *step);
        std::optional<at::Tensor> scale;
        if (grad_scale) scale = *grad_scale;
        at::_fused_adamw_(list(params, n), list(grads, n), list(exp_avgs, n), list(exp_avg_sqs, n), {}, steps, lr,
                          beta1, beta2, weight_decay, eps, /*amsgrad=*/false, /*maximize=*/false, scale);
    });
}

// Attention under a block-causal mask by query chunks: chunk i (the next sizes[i] queries)
// attends to the keys up to its own end, under its mask allowed[i] (SDPA's boolean attn_mask,
// or undefined for none). Each chunk is torch's SDPA on its own leaves (views of q, k, v), so
// the backward writes each chunk's query gradient into its rows of one buffer and adds its key
// and value gradients into one buffer of the whole length, where narrow's backward would pad
// every chunk's to the whole length with zeros.
struct Chunks {
    std::vector<at::Tensor> outs, leaves;

    static Chunks attend(const at::Tensor &q, const at::Tensor &k, const at::Tensor &v, const std::vector<int64_t> &sizes,
                         const std::vector<at::Tensor> &allowed, bool track) {
        Chunks chunks;
        at::AutoGradMode recording(track);
        int64_t start = 0;
        for (size_t i = 0; i < sizes.size(); ++i) {
            int64_t end = start + sizes[i];
            auto leaf = [&](const at::Tensor &t, int64_t from, int64_t len) {
                auto view = t.detach().narrow(2, from, len);
                if (track) view.requires_grad_(true);
                chunks.leaves.push_back(view);
                return view;
            };
            auto qi = leaf(q, start, sizes[i]), ki = leaf(k, 0, end), vi = leaf(v, 0, end);
            std::optional<at::Tensor> mask;
            if (allowed[i].defined()) mask = allowed[i];
            chunks.outs.push_back(at::scaled_dot_product_attention(qi, ki, vi, mask));
            start = end;
        }
        return chunks;
    }

    // The outputs as [batch, len, heads, d]. Torch's fused kernels write each chunk's output
    // as [batch, chunk, heads, d] behind its [batch, heads, chunk, d] view, so joining along
    // that layout's length leaves the merge of the heads a view where a join of the views
    // would need a copy after it. One chunk's output is SDPA's own (which save() keeps).
    at::Tensor joined() const {
        if (outs.size() == 1) return outs[0].transpose(1, 2);
        std::vector<at::Tensor> parts;
        for (const auto &out : outs) parts.push_back(out.transpose(1, 2));
        return at::cat(parts, 1);
    }

    void save(torch::autograd::AutogradContext *ctx, const std::vector<int64_t> &sizes) const {
        ctx->saved_data["outs"] = outs;
        ctx->saved_data["leaves"] = leaves;
        ctx->saved_data["sizes"] = sizes;
    }

    // Refuses a second backward (saved_data is cleared by the first) and a double one.
    static void check_backward(torch::autograd::AutogradContext *ctx) {
        TORCH_CHECK(ctx->saved_data.count("outs") > 0, "chunked attention's backward runs once (retain_graph is not supported)");
        TORCH_CHECK(!at::GradMode::is_enabled(), "chunked attention has no double backward (create_graph)");
    }

    // The gradients for q, k, v ([batch, heads, len, d] each) from `grad` (the same shape) into
    // dq, dk, dv: views of buffers the caller lays out, so they land where its input lies.
    static void backward(torch::autograd::AutogradContext *ctx, const at::Tensor &grad, at::Tensor dq, at::Tensor dk,
                         at::Tensor dv) {
        check_backward(ctx);
        auto outs = ctx->saved_data["outs"].toTensorVector();
        auto leaves = ctx->saved_data["leaves"].toTensorVector();
        auto sizes = ctx->saved_data["sizes"].toIntVector();
        // The engine frees a node's saved variables after its backward but not its saved_data,
        // which holds the chunks' graphs and outputs until the node itself goes.
        ctx->saved_data.clear();
        auto grads = grad.split_with_sizes(sizes, 2);
        int64_t end = dq.size(2);
        // From the last chunk, which spans every key (the entry checked that the chunks cover
        // them all): its key and value gradients fill the buffers the others add into.
        for (size_t i = sizes.size(); i-- > 0;) {
            // Laid out as the chunk's output. torch caches cuDNN's backward graph by the
            // shapes and strides of q, k, v and the mask, but builds the incoming gradient's
            // strides into it: a gradient laid out otherwise under the same key would be read
            // wrongly, without an error. (The flash and memory-efficient kernels copy it
            // anyway.)
            auto g = grads[i].strides() == outs[i].strides() ? grads[i] : at::empty_like(outs[i]).copy_(grads[i]);
            auto d = torch::autograd::grad({outs[i]}, {leaves[3 * i], leaves[3 * i + 1], leaves[3 * i + 2]}, {g},
                                           /*retain_graph=*/false, /*create_graph=*/false, /*allow_unused=*/false);
            dq.narrow(2, end - sizes[i], sizes[i]).copy_(d[0]);
            int64_t keys = d[1].size(2);
            if (i + 1 == sizes.size()) {
                dk.copy_(d[1]);
                dv.copy_(d[2]);
            } else {
                dk.narrow(2, 0, keys).add_(d[1]);
                dv.narrow(2, 0, keys).add_(d[2]);
            }
            end -= sizes[i];
        }
    }
};

// A [batch, heads, len, d] gradient buffer laid out as [batch, len, heads, d], as the fused
// kernels lay out their own.
static at::Tensor heads_buffer(const at::Tensor &like) {
    return at::empty({like.size(0), like.size(2), like.size(1), like.size(3)}, like.options()).transpose(1, 2);
}

// Chunks over separate q, k, v ([batch, heads, len, d]) → [batch, heads, len, d].
struct ChunkedAttention : torch::autograd::Function<ChunkedAttention> {
    static at::Tensor forward(torch::autograd::AutogradContext *ctx, const at::Tensor &q, const at::Tensor &k,
                              const at::Tensor &v, std::vector<int64_t> sizes, std::vector<at::Tensor> allowed,
                              bool track) {
        auto chunks = Chunks::attend(q, k, v, sizes, allowed, track);
        chunks.save(ctx, sizes);
        return chunks.joined().transpose(1, 2);
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext *ctx,
                                                   torch::autograd::variable_list grad_outputs) {
        const auto &grad = grad_outputs[0];
        auto dq = heads_buffer(grad), dk = heads_buffer(grad), dv = heads_buffer(grad);
        Chunks::backward(ctx, grad, dq, dk, dv);
        return {dq, dk, dv, at::Tensor(), at::Tensor(), at::Tensor()};
    }
};

// Chunks straight from the fused projection: qkv [batch, len, 3·width] holds each position's
// queries, keys and values side by side, heads in order within each → [batch, len, width].
// The heads are views of qkv, and the backward writes their gradients into one buffer of
// qkv's layout, where splitting the heads in autograd would stack the three gradients and
// then copy the stack back into that layout.
struct QkvAttention : torch::autograd::Function<QkvAttention> {
    static at::Tensor forward(torch::autograd::AutogradContext *ctx, const at::Tensor &qkv, int64_t heads,
                              std::vector<int64_t> sizes, std::vector<at::Tensor> allowed, bool track) {
        auto [b, len, width] = packed_shape(qkv, heads);
        auto parts = qkv.reshape({b, len, 3, heads, width / heads}).permute({2, 0, 3, 1, 4}); // [3, b, h, len, d]
        auto chunks = Chunks::attend(parts[0], parts[1], parts[2], sizes, allowed, track);
        chunks.save(ctx, sizes);
        ctx->saved_data["heads"] = heads;
        return chunks.joined().reshape({b, len, width});
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext *ctx,
                                                   torch::autograd::variable_list grad_outputs) {
        Chunks::check_backward(ctx);
        int64_t heads = ctx->saved_data["heads"].toInt();
        const auto &grad = grad_outputs[0];
        int64_t b = grad.size(0), len = grad.size(1), width = grad.size(2), d = width / heads;
        auto dqkv = at::empty({b, len, 3, heads, d}, grad.options());
        auto part = [&](int64_t i) { return dqkv.select(2, i).transpose(1, 2); }; // [b, h, len, d]
        Chunks::backward(ctx, grad.reshape({b, len, heads, d}).transpose(1, 2), part(0), part(1), part(2));
        return {dqkv.view({b, len, 3 * width}), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    }

    static std::tuple<int64_t, int64_t, int64_t> packed_shape(const at::Tensor &qkv, int64_t heads) {
        TORCH_CHECK(qkv.dim() == 3, "qkv is [batch, len, 3·width]");
        TORCH_CHECK(heads > 0 && qkv.size(2) % (3 * heads) == 0, "qkv's ", qkv.size(2), " features are not 3 × ", heads, " heads");
        return {qkv.size(0), qkv.size(1), qkv.size(2) / 3};
    }
};

// The chunks' lengths and masks (null for none) as the autograd functions take them, checked
// to be positive and to cover `len` queries.
static std::pair<std::vector<int64_t>, std::vector<at::Tensor>> chunk_args(const int64_t *sizes, tensor *allowed, int n,
                                                                          int64_t len) {
    TORCH_CHECK(n > 0, "chunked attention needs at least one chunk");
    std::vector<int64_t> chunk_sizes(sizes, sizes + n);
    int64_t total = 0;
    for (auto s : chunk_sizes) {
        TORCH_CHECK(s > 0, "a query chunk of ", s, " tokens");
        total += s;
    }
    TORCH_CHECK(total == len, "the chunks cover ", total, " tokens of ", len);
    std::vector<at::Tensor> masks;
    for (int i = 0; i < n; ++i) masks.push_back(allowed[i] ? *allowed[i] : at::Tensor());
    return {chunk_sizes, masks};
}

// ChunkedAttention over q, k, v ([batch, heads, len, d], one kind and device) with n chunks;
// allowed[i] may be null (no mask). Records the backward when grad mode is on and an input
// requires grad; writes the output, a new handle, into `out`.
extern "C" char *sampo_shim_chunked_attention(tensor q, tensor k, tensor v, const int64_t *sizes, tensor *allowed,
                                              int n, tensor *out) {
    return guarded([&] {
        TORCH_CHECK(q->dim() == 4 && k->dim() == 4 && v->dim() == 4, "q, k, v are [batch, heads, len, d]");
        TORCH_CHECK(k->size(2) == q->size(2) && v->size(2) == q->size(2), q->size(2), " queries, ", k->size(2), " keys and ",
                    v->size(2), " values");
        auto [chunk_sizes, masks] = chunk_args(sizes, allowed, n, q->size(2));
        bool track = at::GradMode::is_enabled() && (q->requires_grad() || k->requires_grad() || v->requires_grad());
        *out = new at::Tensor(ChunkedAttention::apply(*q, *k, *v, chunk_sizes, masks, track));
    });
}

// QkvAttention over qkv ([batch, len, 3·width]) with `heads` heads and n chunks, as
// sampo_shim_chunked_attention.
extern "C" char *sampo_shim_qkv_attention(tensor qkv, int64_t heads, const int64_t *sizes, tensor *allowed, int n,
                                          tensor *out) {
    return guarded([&] {
        QkvAttention::packed_shape(*qkv, heads);
        auto [chunk_sizes, masks] = chunk_args(sizes, allowed, n, qkv->size(1));
        bool track = at::GradMode::is_enabled() && qkv->requires_grad();
        *out = new at::Tensor(QkvAttention::apply(*qkv, heads, chunk_sizes, masks, track));
    });
}

// Runs work(context) as the backward of a node of torch's own graph on GPU `gpu`, so on
// torch's autograd thread for that GPU, and returns when it has run. torch::autograd::grad
// called from any other thread queues its GPU work for that thread and sleeps until it is
// handed back, two thread switches per call; called from within a backward there, it runs
// in line (re-entrant). Work that runs many small torch backward passes in a row (burn's
// backward through torch's islands) then launches their kernels without the switches.
// work returns 0 when it ran to its end; its own failures it keeps to itself.
struct OnAutogradThread : torch::autograd::Function<OnAutogradThread> {
    static at::Tensor forward(torch::autograd::AutogradContext *ctx, const at::Tensor &seed, int64_t work, int64_t context) {
        ctx->saved_data["work"] = work;
        ctx->saved_data["context"] = context;
        return seed.clone();
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext *ctx,
                                                   torch::autograd::variable_list grad_outputs) {
        auto work = reinterpret_cast<int (*)(void *)>(ctx->saved_data["work"].toInt());
        auto context = reinterpret_cast<void *>(ctx->saved_data["context"].toInt());
        TORCH_CHECK(work(context) == 0, "the work run on the autograd thread failed");
        return {grad_outputs[0], at::Tensor(), at::Tensor()};
    }
};

// gpu -1 is the CPU, whose backward passes run on the calling thread: the same call, in line.
extern "C" char *sampo_shim_on_autograd_thread(int gpu, int (*work)(void *), void *context) {
    return guarded([&] {
        at::AutoGradMode recording(true);
        auto device = gpu < 0 ? at::Device(at::kCPU) : at::Device(at::kCUDA, static_cast<c10::DeviceIndex>(gpu));
        auto seed = at::zeros({1}, at::TensorOptions().device(device)).requires_grad_(true);
        auto out = OnAutogradThread::apply(seed, reinterpret_cast<int64_t>(work), reinterpret_cast<int64_t>(context));
        // grad, not backward: nothing accumulates into the seed.
        torch::autograd::grad({out}, {seed}, {at::ones_like(out)}, /*retain_graph=*/false, /*create_graph=*/false);
    });
}

// Starts torch's profiler (Kineto): every operator this thread runs from here on and, with
// `cuda`, every kernel and copy on the GPU, until sampo_shim_trace_save.
extern "C" char *sampo_shim_trace_start(int cuda) {
    return guarded([&] {
        using torch::profiler::impl::ActivityType;
        torch::profiler::impl::ProfilerConfig config(torch::profiler::impl::ProfilerState::KINETO, /*report_input_shapes=*/true,
                                                      /*profile_memory=*/true);
        std::set<ActivityType> activities{ActivityType::CPU};
        if (cuda) activities.insert(ActivityType::CUDA);
        torch::autograd::profiler::prepareProfiler(config, activities);
        torch::autograd::profiler::enableProfiler(config, activities);
    });
}

// Stops the profiler sampo_shim_trace_start started and writes what it recorded to `path` as a
// Chrome trace (the format torch.profiler's export_chrome_trace writes); a null `path` drops it.
extern "C" char *sampo_shim_trace_save(const char *path) {
    return guarded([&] {
        auto result = torch::autograd::profiler::disableProfiler();
        TORCH_CHECK(result, "the profiler was not running");
        if (path) result->save(std::string(path));
    });
}
