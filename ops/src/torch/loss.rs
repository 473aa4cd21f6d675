//! The cross-entropy `−log softmax(logits)[target]` as one node of burn's graph that keeps the
//! logits in their own precision and each row's log-sum-exp, not the f32 log-probabilities.
//!
//! Those are `[tokens, vocab]` in f32, the step's largest buffer: 668 MB for SAMPO-S at
//! 16 × 1786 tokens, twice the bf16 logits they come from. The forward takes the log-sum-exp
//! from torch's log-softmax an eighth of the rows at a time, so no more than an eighth of them
//! is ever held. The backward writes `g · (softmax − onehot)` in the logits' kind: on a GPU
//! build one fused pass over the logits (`kernels::cross_entropy_backward`), elsewhere torch's
//! ops over one f32 buffer.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::libtorch::TchTensor;
use burn::backend::{BackendTensor, LibTorch};
use burn::tensor::{Int, Tensor};

use super::{from_plain, from_tracked, plain_float, torch_untracked, tracked};

/// The pieces [`log_sum_exp`] takes the rows in.
const PIECES: i64 = 8;

/// `−log softmax(logits)[target]` per token: `logits: [batch, len, vocab]`, `targets:
/// [batch, len]` → `[batch, len]`, in f32 whatever the logits' precision.
pub(crate) fn token_nll(logits: &Tensor<3>, targets: &Tensor<2, Int>) -> Option<Tensor<2>> {
    let [b, len, vocab] = logits.dims().map(|d| d as i64);
    let targets = torch_untracked(targets.clone().into_dispatch())?.reshape([b * len, 1]).to_kind(tch::Kind::Int64);
    // The nll and each row's log-sum-exp, from the logits as rows.
    let nll = |x: &tch::Tensor| {
        tch::no_grad(|| {
            let lse = log_sum_exp(x);
            (&lse - x.gather(1, &targets, false), lse)
        })
    };
    let as_rows = |logits: &tch::Tensor| logits.reshape([b * len, vocab]);
    let logits = logits.clone().into_dispatch();
    let Some(BackendTensor::Float(node_input)) = tracked(logits.clone()) else {
        let (out, _) = nll(&as_rows(&plain_float(logits)?.tensor));
        return Some(Tensor::from_dispatch(from_plain(out.reshape([b, len]))));
    };
    let guards = [node_input.node()];
    let logits = node_input.into_primitive();
    let out = match TokenNllBackward.prepare::<NoCheckpointing>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (out, lse) = nll(&as_rows(&logits.tensor));
            // The primitive itself, not a view of its buffer in a tensor of its own: burn
            // writes in place into a buffer it thinks one tensor holds.
            let state = TokenNllState { logits, lse: TchTensor::new(lse), targets: TchTensor::new(targets), shape: [b, len, vocab] };
            prep.finish(state, TchTensor::new(out.reshape([b, len])))
        }
        OpsKind::UnTracked(prep) => prep.finish(TchTensor::new(nll(&as_rows(&logits.tensor)).0.reshape([b, len]))),
    };
    Some(from_tracked(out))
}

/// Each row's log-sum-exp of `x: [rows, vocab]`, `[rows, 1]` in f32: any logit of a row less
/// its log-probability, from torch's log-softmax of [`PIECES`] runs of rows in turn. (torch's
/// `logsumexp` answers in the input's kind, bf16 for bf16 logits: too coarse for the softmax
/// taken from it. The logits are finite, so the first column serves.)
fn log_sum_exp(x: &tch::Tensor) -> tch::Tensor {
    let rows = x.size()[0];
    let piece = ((rows + PIECES - 1) / PIECES).max(1);
    let parts: Vec<tch::Tensor> = x.split(piece, 0).iter().map(|x| x.narrow(1, 0, 1) - x.log_softmax(-1, tch::Kind::Float).narrow(1, 0, 1)).collect();
    tch::Tensor::cat(&parts, 0)
}

/// What [`token_nll`]'s backward needs: the logits (their own kind), each row's log-sum-exp
/// `[tokens, 1]` (f32), the targets `[tokens, 1]`, and the logits' shape.
#[derive(Clone, Debug)]
struct TokenNllState {
    logits: TchTensor,
    lse: TchTensor,
    targets: TchTensor,
    shape: [i64; 3],
}

#[derive(Debug)]
struct TokenNllBackward;

impl Backward<LibTorch, 1> for TokenNllBackward {
    type State = TokenNllState;

    /// `∂/∂logits = g · (softmax − onehot(target))`, in the logits' kind.
    fn backward(self, ops: Ops<TokenNllState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<LibTorch>(&ops.node);
        let [Some(parent)] = ops.parents else { return };
        let TokenNllState { logits, lse, targets, shape } = ops.state;
        let g = g.tensor.to_kind(tch::Kind::Float).reshape([-1, 1]).contiguous();
        let x = logits.tensor.reshape([-1, shape[2]]);
        let grad = tch::no_grad(|| softmax_less_onehot(&x, &lse.tensor, &g, &targets.tensor));
        grads.register::<LibTorch>(parent.id, TchTensor::new(grad.reshape(shape)));
    }
}

/// `g · (exp(x − lse) − onehot(target))` in `x`'s kind: the fused kernel where the GPU has it;
/// otherwise the softmax in one f32 buffer, less the one-hot, scaled by `g` into `x`'s kind as
/// torch stores it. f32 logits (a CPU's) take torch's softmax again, one pass where
/// `exp(x − lse)` takes two; others `exp(x − lse)`, whose subtraction widens as it goes, where
/// torch's softmax would first widen a copy.
fn softmax_less_onehot(x: &tch::Tensor, lse: &tch::Tensor, g: &tch::Tensor, target: &tch::Tensor) -> tch::Tensor {
    #[cfg(feature = "cuda")]
    if let Some(grad) = super::kernels::cross_entropy_backward(x, lse, g, target) {
        return grad;
    }
    let mut probs = match x.kind() {
        tch::Kind::Float => x.softmax(-1, tch::Kind::Float),
        _ => (x - lse).exp_(),
    };
    let minus_one = tch::Tensor::full(target.size(), -1.0, (tch::Kind::Float, x.device()));
    let _ = probs.scatter_add_(1, target, &minus_one);
    match x.kind() {
        tch::Kind::Float => probs.g_mul_(g),
        kind => probs.mul_out(&tch::Tensor::empty(probs.size(), (kind, x.device())), g),
    }
}
