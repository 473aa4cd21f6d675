//! The micro-step as a CUDA graph (`train.cuda_graphs`): forward, loss, backward and the
//! gradient's gather recorded once, on a micro-batch copied into buffers of their own, then
//! replayed for each later micro-batch once it is copied into the same buffers. A micro-step
//! of SAMPO-S is some 1 300 kernels, each issued by the host while the GPU waits on the
//! launches; a replay is one launch.
//!
//! The recording reads the weights in place: the trainer refills them after each update
//! instead of making new buffers, and drops the recording when it does make new ones.

use std::any::Any;

use burn::prelude::*;
use burn::tensor::kind::Autodiff;
use sampo_model::transformer::TransformerBatch;
use sampo_ops::graph::{self, CudaGraph};

use crate::parts::LossParts;
use crate::stage::TokenizerBatch;
use crate::tensors::ClipTensors;

/// A micro-batch a recorded micro-step can be replayed on: its device tensors copied into the
/// recording's own buffers. The default is a batch that cannot be recorded.
pub trait GraphInput: Sized {
    /// The batch in buffers of its own, for a recording to read; why not, where this batch
    /// cannot be recorded.
    fn static_copy(&self) -> Result<Self, String> {
        Err(NO_BUFFERS.into())
    }

    /// Copies `from` into these buffers; why not, with nothing copied, where it does not fit
    /// (another shape, or host-side content the recording baked in).
    fn refill(&self, from: &Self) -> Result<(), String> {
        let _ = from;
        Err(NO_BUFFERS.into())
    }
}

/// Why a batch without [`GraphInput`]'s methods cannot be recorded.
const NO_BUFFERS: &str = "this kind of micro-batch has no device buffers to record from";

// The unit tests' micro-batches: host values, never recorded.
#[cfg(test)]
impl GraphInput for () {}
#[cfg(test)]
impl GraphInput for f32 {}
#[cfg(test)]
impl<T> GraphInput for Vec<T> {}

/// What one micro-step leaves for the step: its loss (f32, one element, outside autodiff), its
/// flat f32 gradient, and its logged parts.
#[derive(Clone)]
pub(crate) struct MicroStep {
    pub loss: Tensor<1>,
    pub grad: Tensor<1>,
    pub parts: LossParts,
}

/// The recorded micro-step, or why there is none.
pub(crate) enum StepGraph {
    /// Not asked for.
    Off,
    /// To be recorded at the next micro-batch of a step after the first (the first sets up
    /// what a recording must find made: the forward's constants, the libraries' handles).
    Pending,
    /// Recorded: the graph, the batch buffers it reads (a [`GraphInput`]), the buffers each
    /// replay writes, and whether a micro-batch that does not fit has been logged.
    Ready { graph: CudaGraph, input: Box<dyn Any>, output: MicroStep, misfit_logged: bool },
    /// Refused, and why: micro-steps run as they are.
    Refused(String),
}

/// A micro-step's result and whether it lives in a recording's buffers, which the next replay
/// writes over.
pub(crate) struct Ran {
    pub micro_step: MicroStep,
    pub replayed: bool,
}

impl StepGraph {
    /// `work` on `batch`: replayed where the recording fits the batch, recorded where one is
    /// pending, run as it is otherwise. A failure to record is logged once, and every later
    /// micro-step runs as it is. The trainer calls it only where [`StepGraph::is_on`], after
    /// its first step.
    pub(crate) fn run<B: GraphInput + 'static>(&mut self, device: &Device, batch: &B, work: impl Fn(&B) -> MicroStep) -> Ran {
        let eager = |micro_step| Ran { micro_step, replayed: false };
        match self {
            StepGraph::Off | StepGraph::Refused(_) => eager(work(batch)),
            StepGraph::Pending => {
                let (recording, step) = record(device, batch, work);
                *self = recording;
                eager(step)
            }
            StepGraph::Ready { graph, input, output, misfit_logged } => {
                let fits = input.downcast_ref::<B>().ok_or_else(|| "a micro-batch of another kind".to_string()).and_then(|input| input.refill(batch));
                match fits {
                    Ok(()) => {
                        graph.replay();
                        Ran { micro_step: output.clone(), replayed: true }
                    }
                    Err(why) => {
                        if !*misfit_logged {
                            tracing::warn!("train.cuda_graphs: a micro-batch runs without the recording ({why}); so will any other that does not fit");
                            *misfit_logged = true;
                        }
                        eager(work(batch))
                    }
                }
            }
        }
    }

    /// Whether the micro-step after `steps_run` steps may be recorded or replayed: asked for,
    /// not refused, and past the first step.
    pub(crate) fn is_on(&self, steps_run: u64) -> bool {
        matches!(self, StepGraph::Pending if steps_run > 0) || matches!(self, StepGraph::Ready { .. })
    }

    /// `None` while off or not yet tried, `Ok` once recorded, why not once refused.
    pub(crate) fn status(&self) -> Option<Result<(), &str>> {
        match self {
            StepGraph::Off | StepGraph::Pending => None,
            StepGraph::Ready { .. } => Some(Ok(())),
            StepGraph::Refused(why) => Some(Err(why)),
        }
    }

    /// Drops a recording (new weight buffers); the next step records again.
    pub(crate) fn invalidate(&mut self) {
        if matches!(self, StepGraph::Ready { .. }) {
            *self = StepGraph::Pending;
        }
    }
}

/// Records `work` on a copy of `batch`: the recording, or `Refused` with the reason logged;
/// and the micro-step's result, from the capture's warm-up (the work run as it is) or from
/// running it where the capture never got that far.
fn record<B: GraphInput + 'static>(device: &Device, batch: &B, work: impl Fn(&B) -> MicroStep) -> (StepGraph, MicroStep) {
    let refused = |why: String| {
        tracing::warn!("train.cuda_graphs: micro-steps run without a CUDA graph: {why}");
        StepGraph::Refused(why)
    };
    let input = match batch.static_copy() {
        Ok(input) => input,
        Err(why) => return (refused(why), work(batch)),
    };
    match CudaGraph::capture(device, || work(&input)) {
        Ok(captured) => {
            tracing::info!("train.cuda_graphs: the micro-step is recorded; later micro-batches of its shape replay it");
            let recording = StepGraph::Ready { graph: captured.graph, input: Box::new(input), output: captured.output, misfit_logged: false };
            (recording, captured.warm_up)
        }
        Err(failed) => {
            let step = failed.warm_up.unwrap_or_else(|| work(batch));
            (refused(failed.reason.to_string()), step)
        }
    }
}

/// `t` in a buffer of its own, on the autodiff device where `t` is.
fn own<const D: usize, K: Autodiff>(t: &Tensor<D, K>) -> Tensor<D, K> {
    match t.is_autodiff() {
        true => graph::deep_copy(&t.clone().inner()).autodiff(),
        false => graph::deep_copy(t),
    }
}

/// `src` copied into `dst`'s buffer.
fn fill<const D: usize, K: Autodiff>(dst: &Tensor<D, K>, src: &Tensor<D, K>) {
    graph::copy_into(&dst.clone().inner(), &src.clone().inner());
}

/// Why `from` cannot be copied into `to`, named `what`: another shape.
fn same_shape<const D: usize, K: Autodiff>(what: &str, to: &Tensor<D, K>, from: &Tensor<D, K>) -> Result<(), String> {
    match to.dims() == from.dims() {
        true => Ok(()),
        false => Err(format!("{what} of shape {:?}, recorded at {:?}", from.dims(), to.dims())),
    }
}

/// Why a batch with motion prompts cannot be recorded.
const PROMPT_MASK: &str = "motion prompts: the attention mask that withholds a prompt is uploaded from the host for each batch";

impl GraphInput for TransformerBatch {
    fn static_copy(&self) -> Result<Self, String> {
        // Every field named, so a new one cannot be left out of the recording's buffers.
        let TransformerBatch { context_f_hat, teacher_forcing, actions, targets, rewards, prompt } = self;
        if prompt.is_some() {
            return Err(PROMPT_MASK.into());
        }
        Ok(TransformerBatch {
            context_f_hat: own(context_f_hat),
            teacher_forcing: own(teacher_forcing),
            actions: own(actions),
            targets: own(targets),
            rewards: rewards.as_ref().map(own),
            prompt: None,
        })
    }

    fn refill(&self, from: &Self) -> Result<(), String> {
        let TransformerBatch { context_f_hat, teacher_forcing, actions, targets, rewards, prompt: _ } = self;
        if from.prompt.is_some() {
            return Err(PROMPT_MASK.into());
        }
        same_shape("context codes", context_f_hat, &from.context_f_hat)?;
        same_shape("teacher-forcing codes", teacher_forcing, &from.teacher_forcing)?;
        same_shape("actions", actions, &from.actions)?;
        same_shape("targets", targets, &from.targets)?;
        match (rewards, &from.rewards) {
            (Some(to), Some(from)) => same_shape("rewards", to, from)?,
            (None, None) => {}
            _ => return Err("rewards in one micro-batch and not in the recorded one".into()),
        }
        fill(context_f_hat, &from.context_f_hat);
        fill(teacher_forcing, &from.teacher_forcing);
        fill(actions, &from.actions);
        fill(targets, &from.targets);
        if let (Some(to), Some(from)) = (rewards, &from.rewards) {
            fill(to, from);
        }
        Ok(())
    }
}

impl GraphInput for TokenizerBatch {
    /// The frames and any replaced codes (the loss reads no prompt).
    fn static_copy(&self) -> Result<Self, String> {
        let TokenizerBatch { clips: ClipTensors { frames, prompts: _ }, replaced_codes } = self;
        let replaced_codes = replaced_codes.as_ref().map(|codes| codes.iter().map(own).collect());
        Ok(TokenizerBatch { clips: ClipTensors { frames: own(frames), prompts: None }, replaced_codes })
    }

    fn refill(&self, from: &Self) -> Result<(), String> {
        same_shape("frames", &self.clips.frames, &from.clips.frames)?;
        let no_codes = Vec::new();
        let (to_codes, from_codes) = (self.replaced_codes.as_ref().unwrap_or(&no_codes), from.replaced_codes.as_ref().unwrap_or(&no_codes));
        if self.replaced_codes.is_some() != from.replaced_codes.is_some() || to_codes.len() != from_codes.len() {
            return Err("replaced codes in one micro-batch and not in the recorded one".into());
        }
        for (to, from) in to_codes.iter().zip(from_codes) {
            same_shape("replaced codes", to, from)?;
        }
        fill(&self.clips.frames, &from.clips.frames);
        to_codes.iter().zip(from_codes).for_each(|(to, from)| fill(to, from));
        Ok(())
    }
}
