// Torch entry points tch does not bind, called from sampo_ops::torch::shim. Each returns
// nullptr on success or an error message the caller frees with sampo_shim_free_error; no C++
// exception crosses into Rust. Tensors are tch's handles (`torch::Tensor *`, i.e. `at::Tensor *`).

#include <ATen/ops/_fused_adamw.h>
#include <ATen/ops/zeros_like.h>
#include <torch/csrc/autograd/edge.h>
#include <torch/csrc/autograd/engine.h>
#include <torch/csrc/autograd/variable.h>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <vector>

using tensor = at::Tensor *;

// What an error message is when copying the message itself fails; never freed.
static char out_of_memory[] = "out of memory (copying a torch error message)";

static char *error_of(const char *what) {
    char *copy = strdup(what);
    return copy ? copy : out_of_memory;
}

// Runs `body`, turning any C++ exception into an error message.
template <typename F> static char *guarded(F body) {
    try {
        body();
        return nullptr;
    } catch (const std::exception &e) {
        return error_of(e.what());
    } catch (...) {
        return error_of("a C++ exception that is not a std::exception");
    }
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
