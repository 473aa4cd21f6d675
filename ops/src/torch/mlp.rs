//! The feed-forward layer `fc2(gelu(fc1(x)))` as one node of burn's graph that keeps `x` and
//! the pre-activation `h = fc1(x)`, and computes `gelu(h)` again in its backward.
//!
//! Composed, the graph keeps `h` for GELU's gradient and `gelu(h)` for `fc2`'s weight
//! gradient: two tensors four times the width per token, in every block. The second is one
//! elementwise pass of the first, so keeping it costs more memory than recomputing it costs
//! time (SAMPO-B at batch 16 × 1786 tokens: 234 MB a block, 3.7 GB a step).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::libtorch::TchTensor;
use burn::backend::LibTorch;
use burn::tensor::Tensor;

use super::{all, from_tracked, tracked_float};

/// GELU as the model defines it: the exact, erf form (`"none"` is torch's name for it).
const EXACT: &str = "none";

/// `fc2(gelu(fc1(x)))` over the last axis of `x` (weights `[d_in, d_out]`, burn's layout),
/// as one node that keeps `x` and `fc1(x)`; `None` unless all five are tracked LibTorch float
/// tensors of one kind (the caller then composes the layer).
///
/// # Shapes
/// `x: [..., d]`, `w1: [d, d_hidden]`, `b1: [d_hidden]`, `w2: [d_hidden, d]`, `b2: [d]` → `[..., d]`
pub(crate) fn mlp<const D: usize>(x: &Tensor<D>, [w1, w2]: [&Tensor<2>; 2], [b1, b2]: [&Tensor<1>; 2]) -> Option<Tensor<D>> {
    let inputs = [x.clone().into_dispatch(), w1.clone().into_dispatch(), b1.clone().into_dispatch(), w2.clone().into_dispatch(), b2.clone().into_dispatch()];
    let inputs = all(&inputs, tracked_float)?;
    let guards = inputs.each_ref().map(|t| t.node());
    let [x, w1, b1, w2, b2] = inputs.map(|t| t.into_primitive());
    if [&w1, &b1, &w2, &b2].iter().any(|t| t.tensor.kind() != x.tensor.kind()) {
        return None;
    }
    let hidden = |x: &tch::Tensor| x.linear(&w1.tensor.tr(), Some(&b1.tensor));
    let out = |h: &tch::Tensor| h.gelu(EXACT).linear(&w2.tensor.tr(), Some(&b2.tensor));
    let out = match MlpBackward.prepare::<NoCheckpointing>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let h = tch::no_grad(|| hidden(&x.tensor));
            let y = tch::no_grad(|| out(&h));
            prep.finish(MlpState { x, h: TchTensor::new(h), w1, w2 }, TchTensor::new(y))
        }
        OpsKind::UnTracked(prep) => prep.finish(TchTensor::new(tch::no_grad(|| out(&hidden(&x.tensor))))),
    };
    Some(from_tracked(out))
}

/// What [`mlp`]'s backward needs: the input, the pre-activation, and the two weights.
#[derive(Clone, Debug)]
struct MlpState {
    x: TchTensor,
    h: TchTensor,
    w1: TchTensor,
    w2: TchTensor,
}

#[derive(Debug)]
struct MlpBackward;

impl Backward<LibTorch, 5> for MlpBackward {
    type State = MlpState;

    /// With `a = gelu(h)` recomputed: `∂w2 = aᵀg`, `∂b2 = Σg`, `∂h = gelu′(h)·(g·w2ᵀ)`,
    /// `∂w1 = xᵀ∂h`, `∂b1 = Σ∂h`, `∂x = ∂h·w1ᵀ` (sums over the tokens). On a GPU build one
    /// fused kernel makes `a`, `∂h` (over `g·w2ᵀ`'s buffer) and `Σ∂h` in one pass; otherwise
    /// torch's GELU, GELU gradient and sum do. Either way `a` is freed before `∂w1`, so the
    /// backward's peak holds no more than the composed layer's.
    fn backward(self, ops: Ops<MlpState, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<LibTorch>(&ops.node);
        let [dx, dw1, db1, dw2, db2] = ops.parents.map(|p| p.map(|p| p.id));
        let MlpState { x, h, w1, w2 } = ops.state;
        let kind = h.tensor.kind();
        let rows = |t: &tch::Tensor| t.reshape([-1, *t.size().last().expect("at least one axis")]);
        // As rows: g [tokens, d_out], h [tokens, d_hidden], x [tokens, d_in].
        let (g, h, x_rows) = (rows(&g.tensor.to_kind(kind)), rows(&h.tensor), rows(&x.tensor));
        let mut register = |id: Option<NodeId>, grad: &dyn Fn() -> tch::Tensor| {
            if let Some(id) = id {
                grads.register::<LibTorch>(id, TchTensor::new(grad()));
            }
        };
        tch::no_grad(|| {
            register(db2, &|| g.sum_dim_intlist(0, false, kind));
            let (dh, dh_sum) = match fused_gelu_backward(&h, g.mm(&w2.tensor.tr())) {
                Ok([dh, a, dh_sum]) => {
                    register(dw2, &|| a.tr().mm(&g));
                    (dh, Some(dh_sum))
                }
                Err(da) => {
                    register(dw2, &|| h.gelu(EXACT).tr().mm(&g));
                    (h.gelu_backward(&da, EXACT), None)
                }
            };
            register(db1, &|| dh_sum.as_ref().map_or_else(|| dh.sum_dim_intlist(0, false, kind), |s| s.shallow_clone()));
            register(dw1, &|| x_rows.tr().mm(&dh));
            register(dx, &|| dh.mm(&w1.tensor.tr()).reshape(x.tensor.size()));
        });
    }
}

/// `[∂h, gelu(h), Σ∂h]` for the pre-activation `h` and `da = ∂L/∂gelu(h)` by the fused kernel
/// (see [`super::kernels::gelu_backward`]), where the build has it and the GPU runs it;
/// otherwise `da` back.
fn fused_gelu_backward(h: &tch::Tensor, da: tch::Tensor) -> Result<[tch::Tensor; 3], tch::Tensor> {
    #[cfg(feature = "cuda")]
    return super::kernels::gelu_backward(h, da);
    #[cfg(not(feature = "cuda"))]
    {
        let _ = h;
        Err(da)
    }
}
