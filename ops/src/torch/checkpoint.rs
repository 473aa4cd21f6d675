//! Activation checkpointing on the LibTorch backend: a function of a module and one tensor as a
//! single node of burn's graph that keeps only its input.
//!
//! The forward runs the function without a graph, so none of its intermediates outlive it.
//! The node's backward runs it again from the saved input, this time on fresh leaves (the
//! input and every weight, detached: a graph of their own, apart from the one being
//! differentiated), takes that graph's gradients by an inner backward, and registers them for
//! the input and for each of the module's weights. The generator's state is saved before the
//! forward and restored for the recomputation, so dropout draws the same masks twice.

use std::fmt;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::libtorch::TchTensor;
use burn::backend::{BackendTensor, DispatchKindConversion, DispatchTensor, LibTorch};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

use super::{cuda_index, from_tracked, plain_float, shim, tracked};
use crate::checkpoint::Recompute;

/// `f(module, x)` as one node that keeps only `x`; `None` unless `x` is a tracked LibTorch
/// tensor (the caller then runs `f` as it is).
pub(crate) fn checkpointed<M, const D: usize>(module: &M, x: &Tensor<D>, f: &Recompute<M, D>) -> Option<Tensor<D>>
where
    M: Module + Clone + Send + Sync + fmt::Debug + 'static,
{
    let BackendTensor::Float(input) = tracked(x.clone().into_dispatch())? else { return None };
    let gpu = cuda_index(&x.device().inner());
    let guards = [input.node()];
    match CheckpointBackward::<M, D>::default().prepare::<NoCheckpointing>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            // Read first: a weight not yet initialised is initialised here, in `module` itself,
            // so the clones below hold the tensors the caller will ask the gradients of.
            let weights = WeightIds::of(module);
            let rng = TchTensor::new(shim::rng_state(gpu));
            // The weights and the input untracked (the input rebuilt from its buffer: a
            // detached leaf would still require a gradient), so the function's ops record
            // nothing.
            let input = input.into_primitive();
            let out = f(&module.clone().no_grad(), untracked::<D>(input.clone()));
            let state = CheckpointState { input, module: module.clone(), weights, f: f.clone().into(), rng, gpu };
            Some(from_tracked(prep.finish(state, primitive(out)?)))
        }
        // An untracked input: the caller runs `f` as it is, so trainable weights still get
        // their graph.
        OpsKind::UnTracked(_) => None,
    }
}

/// The torch tensor behind a LibTorch autodiff tensor, tracked or not.
fn primitive<const D: usize>(t: Tensor<D>) -> Option<TchTensor> {
    match tracked(t.into_dispatch())? {
        BackendTensor::Float(t) => Some(t.into_primitive()),
        _ => None,
    }
}

/// A plain LibTorch tensor as an untracked autodiff one. The `TchTensor` itself, not a new
/// one around its torch tensor: burn writes in place into a buffer it thinks only one tensor
/// holds, and the state's copy of the input is what keeps the forward's input from that.
fn untracked<const D: usize>(t: TchTensor) -> Tensor<D> {
    Tensor::<D>::from_dispatch(<DispatchTensor as DispatchKindConversion<LibTorch>>::from_backend(BackendTensor::Float(t))).autodiff()
}

/// What the backward needs: the input, the module and its weights' node ids, the function,
/// and the generator's state before the forward.
#[derive(Clone, Debug)]
struct CheckpointState<M, const D: usize> {
    input: TchTensor,
    module: M,
    weights: WeightIds,
    f: DebugFn<M, D>,
    rng: TchTensor,
    gpu: Option<usize>,
}

/// [`Recompute`], printable.
struct DebugFn<M, const D: usize>(Recompute<M, D>);

impl<M, const D: usize> Clone for DebugFn<M, D> {
    fn clone(&self) -> Self {
        DebugFn(self.0.clone())
    }
}

impl<M, const D: usize> From<Recompute<M, D>> for DebugFn<M, D> {
    fn from(f: Recompute<M, D>) -> Self {
        DebugFn(f)
    }
}

impl<M, const D: usize> fmt::Debug for DebugFn<M, D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("checkpointed function")
    }
}

struct CheckpointBackward<M, const D: usize>(std::marker::PhantomData<fn() -> M>);

impl<M, const D: usize> Default for CheckpointBackward<M, D> {
    fn default() -> Self {
        CheckpointBackward(std::marker::PhantomData)
    }
}

impl<M, const D: usize> fmt::Debug for CheckpointBackward<M, D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("CheckpointBackward")
    }
}

impl<M, const D: usize> Backward<LibTorch, 1> for CheckpointBackward<M, D>
where
    M: Module + Clone + Send + Sync + fmt::Debug + 'static,
{
    type State = CheckpointState<M, D>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<LibTorch>(&ops.node);
        let CheckpointState { input, module, weights, f, rng, gpu } = ops.state;
        let mut fresh = FreshLeaves::default();
        let leaves = module.map(&mut fresh);
        let x = untracked::<D>(input).require_grad();
        // Between the save and the restore no other thread may draw from this generator (the
        // batch thread draws nothing from torch's): the recomputation would take other masks.
        let after_forward = shim::rng_state(gpu);
        shim::set_rng_state(gpu, &rng.tensor);
        let out = (f.0)(&leaves, x.clone());
        shim::set_rng_state(gpu, &after_forward);
        let inner = (out * untracked::<D>(grad)).sum().backward();
        if let [Some(parent)] = ops.parents {
            if let Some(g) = x.grad(&inner).and_then(|g| plain_float(g.into_dispatch())) {
                grads.register::<LibTorch>(parent.id, g);
            }
        }
        for (id, grad_of) in weights.0.into_iter().zip(fresh.0) {
            if let (Some(id), Some(g)) = (id, grad_of(&inner)) {
                grads.register::<LibTorch>(id, g);
            }
        }
    }
}

/// The node id of each of a module's weights in visiting order (`None` for one that is not
/// tracked: a frozen weight gets no gradient).
#[derive(Clone, Debug)]
struct WeightIds(Vec<Option<NodeId>>);

impl WeightIds {
    fn of<M: Module>(module: &M) -> Self {
        let mut ids = WeightIds(Vec::new());
        module.visit(&mut ids);
        ids
    }
}

impl ModuleVisitor for WeightIds {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let id = match tracked(t.clone().into_dispatch()) {
            Some(BackendTensor::Float(node)) if t.is_require_grad() => Some(node.id()),
            _ => None,
        };
        self.0.push(id);
    }
}

/// Every weight as a fresh leaf (its buffer, detached, requiring a gradient if the weight
/// does), and for each,
/// in visiting order, how to read its gradient from the inner backward.
#[derive(Default)]
struct FreshLeaves(Vec<GradOf>);

/// A fresh leaf's gradient, read from the inner backward's gradients.
type GradOf = Box<dyn Fn(&burn::tensor::Gradients) -> Option<TchTensor>>;

impl ModuleMapper for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            // A frozen weight stays without a gradient, and the inner backward computes none.
            let leaf = if t.is_require_grad() { t.detach().require_grad() } else { t.detach() };
            let handle = leaf.clone();
            self.0.push(Box::new(move |grads| handle.grad(grads).and_then(|g| plain_float(g.into_dispatch()))));
            leaf
        })
    }
}
