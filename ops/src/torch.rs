//! Torch islands in burn's autodiff graph (LibTorch backend, feature `tch`).
//!
//! burn's autodiff records an operator as the primitives it is built from: attention becomes
//! matmul → mask → softmax → matmul, and the `[batch, heads, len, len]` scores stay alive until
//! backward. On the LibTorch backend an island runs one torch function instead (torch's fused
//! scaled-dot-product attention, layer norm, `linear`, and on a GPU group norm, SiLU and
//! `conv2d`), lets torch's autograd record it, and
//! burn's backward step for the island hands the incoming gradient to torch's engine (through
//! `shim`, which tch lacks). The cross-entropy is a node with a backward of its own instead
//! (see `loss`). Tensors of any other
//! backend (the flex CPU backend) give `None`, and the caller takes its burn path. Outside the
//! graph, the flat AdamW update runs torch's fused kernel, the gradient gather one `cat`, and
//! host data goes to the GPU through pinned memory without draining its queue. `checkpoint`
//! makes a whole block one node that recomputes it in the backward.

// burn marks its LibTorch backend deprecated in favour of CubeCL, whose CUDA build cannot be
// made offline (it downloads an LLVM bundle); LibTorch is our GPU backend.
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::libtorch::TchTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, BackendTensor, DispatchDevice, DispatchKindConversion, DispatchTensor, LibTorch, LibTorchDevice};
use burn::tensor::kind::Basic;
use burn::tensor::{Bool, Device, Tensor};

use crate::adamw::{AdamWStep, DecayMask, DecayRun};
use crate::mask::QueryChunk;
use shim::GradEdge;

mod checkpoint;
#[cfg(feature = "cuda")]
pub(crate) mod cuda_graph;
#[cfg(feature = "nvrtc")]
pub(crate) mod kernels;
mod loss;
mod mlp;
mod shim;
pub(crate) use checkpoint::checkpointed;
pub(crate) use loss::token_nll;
pub(crate) use mlp::mlp;
pub(crate) use shim::{on_autograd_thread, set_deterministic, take_memory_peak};

/// The trainer's autodiff backend on LibTorch (burn's default: no gradient checkpointing).
type Tracked = Autodiff<LibTorch, NoCheckpointing>;
type TrackedTensor = FloatTensor<Tracked>;

/// Torch's fused attention over `q, k, v: [batch, heads, len, d]`, where `blocked`
/// (`[1 or batch, len_q, len_k]`, `true` = may not attend) is torch's `attn_mask` inverted.
pub(crate) fn attention(q: &Tensor<4>, k: &Tensor<4>, v: &Tensor<4>, blocked: Option<&Tensor<3, Bool>>) -> Option<Tensor<4>> {
    let allowed = match blocked {
        Some(m) => Some(allowed_mask(m)?),
        None => None,
    };
    let inputs = [q, k, v].map(|t| t.clone().into_dispatch());
    let out = island(inputs, Output::SavedByTorch, |[q, k, v]| tch::Tensor::scaled_dot_product_attention(q, k, v, allowed.as_ref(), 0.0, false, None, false))?;
    Some(Tensor::from_dispatch(out))
}

/// [`crate::attention::masked`] as one island: torch splits the queries into `chunks`, runs
/// its fused attention on each over the keys before the chunk's end (no mask where the
/// chunk's corner blocks nothing, which lets torch pick its flash kernel), and joins the
/// outputs (see [`shim::chunked_attention`]: its backward adds each chunk's key and value
/// gradients into one buffer of the whole length).
pub(crate) fn chunked_attention(q: &Tensor<4>, k: &Tensor<4>, v: &Tensor<4>, chunks: &[QueryChunk]) -> Option<Tensor<4>> {
    let (sizes, allowed) = chunk_masks(chunks)?;
    let inputs = [q, k, v].map(|t| t.clone().into_dispatch());
    // Under one chunk the output is SDPA's own, which the node saved.
    let out = island(inputs, Output::SavedByTorch, |[q, k, v]| shim::chunked_attention(q, k, v, &sizes, &allowed))?;
    Some(Tensor::from_dispatch(out))
}

/// [`crate::attention::from_qkv`] as one island (see [`shim::qkv_attention`]): the heads of
/// `qkv: [batch, len, 3·width]` are views torch's attention reads in place, the output comes
/// out with its heads merged, and the backward writes straight into one buffer laid out as
/// `qkv`, where burn's backward of each of three slices would write a zero tensor the size of
/// `qkv` and then add the three up.
pub(crate) fn qkv_attention(qkv: &Tensor<3>, heads: usize, chunks: &[QueryChunk]) -> Option<Tensor<3>> {
    let (sizes, allowed) = chunk_masks(chunks)?;
    // Under one chunk the output is SDPA's own, which the node saved.
    let out = island([qkv.clone().into_dispatch()], Output::SavedByTorch, |[qkv]| shim::qkv_attention(qkv, heads as i64, &sizes, &allowed))?;
    Some(Tensor::from_dispatch(out))
}

/// Each chunk's length, and its SDPA mask where it has one (its `allowed`, with a head axis
/// of 1: a view); `None` unless the masks are LibTorch tensors.
fn chunk_masks(chunks: &[QueryChunk]) -> Option<(Vec<i64>, Vec<Option<tch::Tensor>>)> {
    let allowed = chunks
        .iter()
        .map(|c| match &c.allowed {
            Some(m) => torch_untracked(m.clone().into_dispatch()).map(|t| Some(t.unsqueeze(1))),
            None => Some(None),
        })
        .collect::<Option<_>>()?;
    Some((chunks.iter().map(|c| (c.end - c.start) as i64).collect(), allowed))
}

/// SDPA's `attn_mask` (`true` = may attend, a head axis of 1) for burn's `blocked`
/// (`[1 or batch, len_q, len_k]`, `true` = may not); `None` unless it is a LibTorch tensor.
fn allowed_mask(blocked: &Tensor<3, Bool>) -> Option<tch::Tensor> {
    Some(torch_untracked(blocked.clone().into_dispatch())?.logical_not().unsqueeze(1))
}

/// Torch's fused layer norm over the last axis of `x` (on CUDA it accumulates in f32 whatever
/// the input's precision, as burn's widening does).
pub(crate) fn layer_norm<const D: usize>(x: &Tensor<D>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f64) -> Option<Tensor<D>> {
    let [width] = gamma.dims();
    let inputs = [x.clone().into_dispatch(), gamma.into_dispatch(), beta.into_dispatch()];
    let out = island(inputs, Output::NotSaved, |[x, gamma, beta]| x.layer_norm([width as i64], Some(*gamma), Some(*beta), epsilon, true))?;
    Some(Tensor::from_dispatch(out))
}

/// Torch's fused group norm of `x: [batch, channels, …]` over `groups` channel groups: one
/// kernel each way, with the statistics in f32 whatever the input's precision, where burn
/// composes eight ops and keeps their intermediates until backward.
pub(crate) fn group_norm<const D: usize>(x: &Tensor<D>, groups: usize, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f64) -> Option<Tensor<D>> {
    let inputs = [x.clone().into_dispatch(), gamma.into_dispatch(), beta.into_dispatch()];
    let out = island(inputs, Output::NotSaved, |[x, gamma, beta]| x.group_norm(groups as i64, Some(*gamma), Some(*beta), epsilon, true))?;
    Some(Tensor::from_dispatch(out))
}

/// Torch's `conv2d` of `x` (`weight: [c_out, c_in / groups, kh, kw]`, torch's layout and
/// burn's), padded by `padding` on both sides of each axis; its backward is cuDNN's data and
/// weight gradients.
pub(crate) fn conv2d(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: Option<&Tensor<1>>,
    stride: [usize; 2],
    padding: [usize; 2],
    dilation: [usize; 2],
    groups: usize,
) -> Option<Tensor<4>> {
    let ints = |a: [usize; 2]| a.map(|v| v as i64);
    let (stride, padding, dilation, groups) = (ints(stride), ints(padding), ints(dilation), groups as i64);
    let (x, weight) = (x.clone().into_dispatch(), weight.clone().into_dispatch());
    let out = match bias {
        Some(bias) => {
            island([x, weight, bias.clone().into_dispatch()], Output::NotSaved, |[x, w, b]| x.conv2d(w, Some(*b), stride, padding, dilation, groups))?
        }
        None => island([x, weight], Output::NotSaved, |[x, w]| x.conv2d::<&tch::Tensor>(w, None, stride, padding, dilation, groups))?,
    };
    Some(Tensor::from_dispatch(out))
}

/// Torch's SiLU, `x·σ(x)`, in one kernel each way (burn's is a sigmoid and a product).
pub(crate) fn silu<const D: usize>(x: &Tensor<D>) -> Option<Tensor<D>> {
    let out = island([x.clone().into_dispatch()], Output::NotSaved, |[x]| x.silu())?;
    Some(Tensor::from_dispatch(out))
}

/// Whether `t` lives on a LibTorch GPU (tracked or not).
pub(crate) fn on_gpu<const D: usize>(t: &Tensor<D>) -> bool {
    gpu_of(&t.device()).is_some()
}

/// `x·weight + bias` over the last axis of `x` by torch's `linear`, which adds the bias in the
/// matmul's epilogue (burn's `Linear` adds it in a pass of its own); `weight: [d_in, d_out]`,
/// burn's layout, the transpose of torch's.
pub(crate) fn linear<const D: usize>(x: &Tensor<D>, weight: &Tensor<2>, bias: Option<&Tensor<1>>) -> Option<Tensor<D>> {
    let (x, weight) = (x.clone().into_dispatch(), weight.clone().into_dispatch());
    let out = match bias {
        Some(bias) => island([x, weight, bias.clone().into_dispatch()], Output::NotSaved, |[x, w, b]| x.linear(&w.tr(), Some(*b)))?,
        None => island([x, weight], Output::NotSaved, |[x, w]| x.linear::<tch::Tensor>(&w.tr(), None))?,
    };
    Some(Tensor::from_dispatch(out))
}

/// Torch's dropout of `x` at probability `prob` (the training kind: kept values scaled by
/// `1 / (1 − prob)`), drawn from torch's generator as burn's Bernoulli mask is.
///
/// Tracked, it is a node of its own, as the cross-entropy is: its backward needs only the
/// mask (one byte an element), and an island would also hold its input until then.
pub(crate) fn dropout<const D: usize>(x: &Tensor<D>, prob: f64) -> Option<Tensor<D>> {
    let x = x.clone().into_dispatch();
    let Some(BackendTensor::Float(node_input)) = tracked(x.clone()) else {
        let out = tch::no_grad(|| plain_float(x).map(|x| x.tensor.dropout(prob, true)))?;
        return Some(Tensor::from_dispatch(from_plain(out)));
    };
    let guards = [node_input.node()];
    let input = node_input.into_primitive();
    let out = match DropoutBackward.prepare::<NoCheckpointing>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (out, mask) = tch::no_grad(|| input.tensor.native_dropout(prob, true));
            let state = DropoutState { mask: TchTensor::new(mask), scale: 1.0 / (1.0 - prob), kind: input.tensor.kind() };
            prep.finish(state, TchTensor::new(out))
        }
        // The tracked kind's kernel, so the same generator state draws the same mask either way
        // (a checkpointed block's forward runs untracked, its recomputation tracked).
        OpsKind::UnTracked(prep) => prep.finish(TchTensor::new(tch::no_grad(|| input.tensor.native_dropout(prob, true).0))),
    };
    Some(from_tracked(out))
}

/// What [`dropout`]'s backward needs: the kept elements' mask (bool), the scale of the kept
/// ones, and the input's kind.
#[derive(Clone, Debug)]
struct DropoutState {
    mask: TchTensor,
    scale: f64,
    kind: tch::Kind,
}

#[derive(Debug)]
struct DropoutBackward;

impl Backward<LibTorch, 1> for DropoutBackward {
    type State = DropoutState;

    /// `∂/∂x = g · mask / (1 − p)`, in one pass.
    fn backward(self, ops: Ops<DropoutState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<LibTorch>(&ops.node);
        let [Some(parent)] = ops.parents else { return };
        let DropoutState { mask, scale, kind } = ops.state;
        let grad = tch::no_grad(|| tch::Tensor::native_dropout_backward(&g.tensor.to_kind(kind), &mask.tensor, scale));
        grads.register::<LibTorch>(parent.id, TchTensor::new(grad));
    }
}

/// One AdamW update ([`crate::adamw::update`]) of plain LibTorch tensors by torch's fused
/// kernel (`torch.optim.AdamW(fused=True)`'s): one pass over the buffers, two parameter groups
/// (the decaying runs of the buffer and the rest) as views. It updates in place only buffers
/// no other tensor shares (the state is taken by value); a shared one is copied first. Other
/// tensors come back unchanged.
// The error hands the caller's buffers back unchanged (for the composed path), by design.
#[allow(clippy::result_large_err)]
pub(crate) fn adamw(state: [Tensor<1>; 3], grad: Tensor<1>, decay: &DecayMask, s: AdamWStep) -> Result<[Tensor<1>; 3], ([Tensor<1>; 3], Tensor<1>)> {
    let Some(g) = plain_float(grad.clone().into_dispatch()) else { return Err((state, grad)) };
    let Some(tensors) = all(&state.each_ref().map(|t| t.clone().into_dispatch()), plain_float) else { return Err((state, grad)) };
    drop((state, grad));
    let [p, m, v] = tensors.map(|t| if t.can_mut() { t.tensor } else { copied(&t.tensor) });
    // Made on the device by a fill (an upload from host memory would wait for the GPU's queue).
    let scalar = |x: f64| tch::Tensor::full([1], x, (tch::Kind::Float, p.device()));
    let step = scalar(s.t as f64);
    // torch's kernel divides the gradient by `grad_scale` and writes the quotient back, so it
    // gets one only where the gradient's buffer is ours alone; a shared one is scaled into a
    // new buffer instead.
    let (g, grad_scale) = match s.grad_factor as f32 != 1.0 {
        false => (g.tensor, None),
        true if g.can_mut() => (g.tensor, Some(scalar(1.0 / s.grad_factor))),
        true => (tch::no_grad(|| &g.tensor * s.grad_factor), None),
    };
    tch::no_grad(|| {
        let mut kept = decay.views.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let state = [&p, &m, &v];
        let buffers = state.map(|t| t.data_ptr() as usize);
        if kept.as_ref().is_none_or(|k| k.buffers != buffers) {
            *kept = Some(KeptViews { buffers, groups: [true, false].map(|decays| state.map(|t| run_views(t, &decay.runs, decays))) });
        }
        let kept = kept.as_ref().expect("just kept");
        for (decays, [pv, mv, vv]) in [true, false].into_iter().zip(&kept.groups) {
            if pv.is_empty() {
                continue;
            }
            let weight_decay = if decays { s.weight_decay } else { 0.0 };
            let group = shim::FusedAdamW { lr: s.lr, beta1: s.beta1, beta2: s.beta2, weight_decay, eps: s.eps };
            shim::fused_adamw(pv, &run_views(&g, &decay.runs, decays), mv, vv, &step, grad_scale.as_ref(), group);
        }
    });
    Ok([p, m, v].map(|t| Tensor::from_dispatch(from_plain(t))))
}

/// `t`'s views, one per run of `runs` that decays (or does not, as `decays` says).
fn run_views(t: &tch::Tensor, runs: &[DecayRun], decays: bool) -> Vec<tch::Tensor> {
    runs.iter().filter(|r| r.decays == decays).map(|r| t.narrow(0, r.start as i64, r.len as i64)).collect()
}

/// The views of the master weights and moments by decay run that [`adamw`] hands torch's
/// kernel, kept between updates. Updated in place (bf16 weights over f32 masters), the buffers
/// stay where they are, and making four views per run again every step (about 400 for
/// SAMPO-S) was host work the GPU waited for. A buffer that moved (a restored checkpoint; a
/// master copied because the weights share it) gets new views; the kept ones hold the old
/// buffers alive, so an address seen again is the same buffer.
#[derive(Default)]
pub(crate) struct RunViews(std::sync::Mutex<Option<KeptViews>>);

struct KeptViews {
    /// The data pointers of the master weights and the two moments the views are of.
    buffers: [usize; 3],
    /// For the decaying runs, then the others: the views of each buffer.
    groups: [[Vec<tch::Tensor>; 3]; 2],
}

impl Clone for RunViews {
    /// None kept: a clone's buffers are not known to be these.
    fn clone(&self) -> Self {
        RunViews::default()
    }
}

impl std::fmt::Debug for RunViews {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunViews")
    }
}

/// The L2 norm of a plain LibTorch float tensor as a one-element tensor on its device:
/// torch's norm, one read of the buffer; `None` for other tensors.
pub(crate) fn l2_norm(t: &Tensor<1>) -> Option<Tensor<1>> {
    let t = plain_float(t.clone().into_dispatch())?;
    Some(Tensor::from_dispatch(from_plain(tch::no_grad(|| t.tensor.norm().reshape([1])))))
}

/// `parts` concatenated into a new f32 buffer; `None` unless all are plain LibTorch float
/// tensors. Each run of parts of one kind is one batched `cat` in that kind and, unless it is
/// f32, one conversion into its place: torch's `cat` of mixed kinds copies part by part, one
/// kernel each (a model's bf16 gradients would be one launch per parameter).
pub(crate) fn cat_f32(parts: &[Tensor<1>]) -> Option<Tensor<1>> {
    let parts: Vec<tch::Tensor> = parts.iter().map(|p| plain_float(p.clone().into_dispatch()).map(|t| t.tensor)).collect::<Option<_>>()?;
    let first = parts.first()?;
    let total: i64 = parts.iter().map(|p| p.numel() as i64).sum();
    let out = tch::Tensor::empty([total], (tch::Kind::Float, first.device()));
    tch::no_grad(|| {
        let mut offset = 0;
        for run in parts.chunk_by(|a, b| a.kind() == b.kind()) {
            let len: i64 = run.iter().map(|p| p.numel() as i64).sum();
            let mut place = out.narrow(0, offset, len);
            if run[0].kind() == tch::Kind::Float {
                let _ = tch::Tensor::cat_out(&place, run, 0);
            } else {
                place.copy_(&tch::Tensor::cat(run, 0));
            }
            offset += len;
        }
    });
    Some(Tensor::from_dispatch(from_plain(out)))
}

/// `values` as an f32 tensor of `shape` on `device` when it is a LibTorch GPU without
/// autodiff, staged in pinned memory and copied without waiting for the GPU's queue; `None`
/// for any other device.
pub(crate) fn upload<const D: usize>(values: &[f32], shape: [usize; D], device: &Device) -> Option<Tensor<D>> {
    let index = cuda_index(device)?;
    let sizes = shape.map(|d| d as i64);
    Some(Tensor::from_dispatch(from_plain(shim::upload_pinned(values, &sizes, index))))
}

/// The index of `device` when it is a LibTorch GPU without autodiff, `None` for any other.
fn cuda_index(device: &Device) -> Option<usize> {
    match device.as_dispatch() {
        DispatchDevice::LibTorch(LibTorchDevice::Cuda(index)) => Some(*index),
        _ => None,
    }
}

/// [`crate::trace::Trace::start`]: `false` off LibTorch (`device` without autodiff).
pub(crate) fn trace_start(device: &Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::LibTorch(d) => {
            shim::trace_start(matches!(d, LibTorchDevice::Cuda(_)));
            true
        }
        _ => false,
    }
}

pub(crate) use shim::trace_save;

/// The GPU index of `device` (a LibTorch GPU, tracked or not).
pub(crate) fn gpu_of(device: &Device) -> Option<usize> {
    cuda_index(&device.clone().inner())
}

/// Copies `src` into `dst`'s buffer in place, converting to `dst`'s precision (a graph's input
/// refilled before a replay, the weights after an update); `false` unless both are plain
/// LibTorch tensors of one shape.
pub(crate) fn copy_into<const D: usize, K: Basic>(dst: &Tensor<D, K>, src: &Tensor<D, K>) -> bool {
    let (Some(dst), Some(src)) = (plain_torch(dst.clone().into_dispatch()), plain_torch(src.clone().into_dispatch())) else {
        return false;
    };
    if dst.size() != src.size() {
        return false;
    }
    tch::no_grad(|| dst.shallow_clone().copy_(&src));
    true
}

/// A copy of `t` in a buffer of its own (a graph's output, before the next replay writes over
/// it); `None` unless `t` is a plain LibTorch tensor.
pub(crate) fn deep_copy<const D: usize, K: Basic>(t: &Tensor<D, K>) -> Option<Tensor<D, K>> {
    let copy = |t: TchTensor| TchTensor::new(copied(&t.tensor));
    let copy = match plain(t.clone().into_dispatch())? {
        BackendTensor::Float(t) => BackendTensor::Float(copy(t)),
        BackendTensor::Int(t) => BackendTensor::Int(copy(t)),
        BackendTensor::Bool(t) => BackendTensor::Bool(copy(t)),
        _ => return None,
    };
    Some(Tensor::from_dispatch(<DispatchTensor as DispatchKindConversion<LibTorch>>::from_backend(copy)))
}

/// `t` in a new buffer, in one pass: `empty_like` and a copy (tch's `copy` fills zeros first).
fn copied(t: &tch::Tensor) -> tch::Tensor {
    tch::no_grad(|| {
        let mut copy = t.empty_like();
        copy.copy_(t);
        copy
    })
}

/// [`crate::device::use_side_stream`] on a LibTorch GPU without autodiff; nothing elsewhere.
pub(crate) fn use_side_stream(device: &Device) {
    if let Some(index) = cuda_index(device) {
        shim::use_side_stream(index);
    }
}

/// [`crate::device::seed`]'s own part on a LibTorch GPU: every CUDA generator seeded.
pub(crate) fn seed_gpu(device: &Device, seed: u64) {
    if cuda_index(device).is_some() {
        tch::Cuda::manual_seed_all(seed);
    }
}

/// [`crate::device::sync_queued`] on a LibTorch GPU without autodiff; nothing elsewhere.
pub(crate) fn sync_queued(device: &Device) {
    if let Some(index) = cuda_index(device) {
        shim::sync_current_stream(index);
    }
}

/// The torch tensor behind a LibTorch bool or int tensor (tracked graphs leave these
/// untracked, so they are the same in both kinds of graph).
fn torch_untracked(t: DispatchTensor) -> Option<tch::Tensor> {
    match (tracked(t.clone()), plain(t)) {
        (Some(BackendTensor::Bool(t) | BackendTensor::Int(t)), _) | (_, Some(BackendTensor::Bool(t) | BackendTensor::Int(t))) => Some(t.tensor),
        _ => None,
    }
}

fn tracked(t: DispatchTensor) -> Option<BackendTensor<Tracked>> {
    <DispatchTensor as DispatchKindConversion<Tracked>>::try_into_backend(t).ok()
}

fn plain(t: DispatchTensor) -> Option<BackendTensor<LibTorch>> {
    <DispatchTensor as DispatchKindConversion<LibTorch>>::try_into_backend(t).ok()
}

/// The torch tensor behind a plain LibTorch tensor of any kind.
fn plain_torch(t: DispatchTensor) -> Option<tch::Tensor> {
    match plain(t)? {
        BackendTensor::Float(t) | BackendTensor::Int(t) | BackendTensor::Bool(t) => Some(t.tensor),
        _ => None,
    }
}

/// The tracked float tensor behind `t`, `None` for any other.
fn tracked_float(t: DispatchTensor) -> Option<TrackedTensor> {
    match tracked(t)? {
        BackendTensor::Float(t) => Some(t),
        _ => None,
    }
}

fn plain_float(t: DispatchTensor) -> Option<TchTensor> {
    match plain(t)? {
        BackendTensor::Float(t) => Some(t),
        _ => None,
    }
}

fn from_plain(t: tch::Tensor) -> DispatchTensor {
    <DispatchTensor as DispatchKindConversion<LibTorch>>::from_backend(BackendTensor::Float(TchTensor::new(t)))
}

/// A node's output (or any tracked float primitive) as a burn tensor again.
fn from_tracked<const D: usize>(t: TrackedTensor) -> Tensor<D> {
    Tensor::from_dispatch(<DispatchTensor as DispatchKindConversion<Tracked>>::from_backend(BackendTensor::Float(t)))
}

/// Whether torch's backward of an island reads the island's output: burn must then not write
/// into that buffer in place before the backward has run.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Output {
    /// torch saved the output for its backward (attention's does).
    SavedByTorch,
    /// torch's backward needs only the inputs (and what it keeps of its own).
    NotSaved,
}

/// `f` over the torch tensors behind `inputs`, as one node of burn's graph when they are
/// tracked; `None` unless all are LibTorch float tensors of one kind (tracked or plain).
fn island<const N: usize>(inputs: [DispatchTensor; N], output: Output, f: impl Fn(&[&tch::Tensor; N]) -> tch::Tensor) -> Option<DispatchTensor> {
    if let Some(inputs) = all(&inputs, tracked_float) {
        let out = BackendTensor::Float(tracked_island(inputs, output, f));
        return Some(<DispatchTensor as DispatchKindConversion<Tracked>>::from_backend(out));
    }
    let inputs = all(&inputs, plain_float)?;
    Some(from_plain(tch::no_grad(|| f(&inputs.each_ref().map(|t| &t.tensor)))))
}

/// `convert` applied to each input, or `None` if any fails.
fn all<T, const N: usize>(inputs: &[DispatchTensor; N], convert: impl Fn(DispatchTensor) -> Option<T>) -> Option<[T; N]> {
    let converted: Vec<T> = inputs.iter().map(|t| convert(t.clone())).collect::<Option<_>>()?;
    converted.try_into().ok()
}

/// `f` recorded by torch's autograd on detached leaves that share the inputs' buffers, and
/// registered in burn's graph as one step whose backward runs torch's.
fn tracked_island<const N: usize>(inputs: [TrackedTensor; N], output: Output, f: impl Fn(&[&tch::Tensor; N]) -> tch::Tensor) -> TrackedTensor {
    let guards = inputs.each_ref().map(|t| t.node());
    let inputs = inputs.map(|t| t.into_primitive());
    match TorchBackward::<N>.prepare::<NoCheckpointing>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let leaves = inputs.each_ref().map(|t| t.tensor.detach().set_requires_grad(true));
            let graph = tch::with_grad(|| f(&leaves.each_ref()));
            let value = TchTensor::new(graph.detach());
            let pinned_output = (output == Output::SavedByTorch).then(|| value.clone());
            let state = IslandState {
                root: Arc::new(GradEdge::of(&graph)),
                kind: graph.kind(),
                leaves: leaves.map(TchTensor::new).into(),
                pinned: inputs.into_iter().chain(pinned_output).collect(),
            };
            prep.finish(state, value)
        }
        OpsKind::UnTracked(prep) => {
            let out = tch::no_grad(|| f(&inputs.each_ref().map(|t| &t.tensor)));
            prep.finish(TchTensor::new(out))
        }
    }
}

/// What an island's backward needs: where torch's graph of the island's output begins (not
/// the output itself, whose buffer is freed when burn is done with it unless torch saved it),
/// the output's kind, and the graph's leaves.
#[derive(Clone, Debug)]
struct IslandState {
    root: Arc<GradEdge>,
    kind: tch::Kind,
    leaves: Vec<TchTensor>,
    /// burn's handles on the inputs (and the output, if torch saved it), held until backward:
    /// torch saved these buffers for its backward, and burn writes in place into a buffer only
    /// it holds.
    pinned: Vec<TchTensor>,
}

#[derive(Debug)]
struct TorchBackward<const N: usize>;

impl<const N: usize> Backward<LibTorch, N> for TorchBackward<N> {
    type State = IslandState;

    fn backward(self, ops: Ops<IslandState, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<LibTorch>(&ops.node);
        let IslandState { root, kind, leaves, pinned } = ops.state;
        let wanted: Vec<_> = ops.parents.into_iter().zip(&leaves).filter_map(|(p, leaf)| Some((p?, leaf))).collect();
        if wanted.is_empty() {
            return;
        }
        // burn's incoming gradient is the output's gradient as torch's engine takes it (in the
        // output's precision: a cast is free when they agree).
        let grad = grad.tensor.to_kind(kind);
        let inputs: Vec<&tch::Tensor> = wanted.iter().map(|(_, leaf)| &leaf.tensor).collect();
        let got = shim::backward(&[&root], &[&grad], &inputs);
        drop(pinned);
        for ((node, _), g) in wanted.iter().zip(got) {
            grads.register::<LibTorch>(node.id, TchTensor::new(g));
        }
    }
}

#[cfg(test)]
mod tests;
