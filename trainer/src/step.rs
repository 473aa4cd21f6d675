//! One optimiser step of data-parallel training, callable on its own: forward, loss and
//! backward per micro-batch, the gradient sum all-reduced over ranks, averaged, clipped,
//! checked, and one AdamW update of the flat master weights. `sampo-train`, the tests and
//! `bench-gpu` all run this step.

use std::time::Instant;

use anyhow::bail;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::FloatDType;
use sampo_checkpoint::metrics::Metrics;
use sampo_checkpoint::TrainState;
use sampo_config::OptimConfig;
use sampo_ops::adamw::{clip_factor, Clipping};

use crate::collective::Collective;
use crate::flat::{self, ParamLayout};
use crate::graphed::{GraphInput, MicroStep, Ran, StepGraph};
use crate::optim::FlatAdamW;
use crate::parts::{readable, LossParts};

/// How the step treats its gradients and randomness.
#[derive(Debug, Clone, Copy)]
pub struct StepSettings {
    /// Global-norm clipping threshold (0: off).
    pub grad_clip: f64,
    /// Precision of the weights the forward pass sees (the master weights stay f32).
    pub dtype: FloatDType,
    /// Run seed; each micro-step's dropout masks come from (seed, step, global micro-batch).
    pub seed: u64,
}

/// Seconds spent in each phase of a step, summed over its micro-batches. Unless profiling,
/// the host waits for a GPU only at the step's first read-back (the gradient norm, or the
/// all-reduce where it goes through host memory): the forward and backward phases are then
/// the time to queue them, and the device's time lands in the phase that waits. A replayed
/// micro-step (`train.cuda_graphs`) is one launch for both, and counts as backward.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Phases {
    /// Forward and loss.
    pub forward_s: f64,
    /// Backward, to the flat gradient summed over micro-batches.
    pub backward_s: f64,
    /// The all-reduce over ranks.
    pub reduce_s: f64,
    /// Clipping, AdamW and the weights written back into the model.
    pub update_s: f64,
}

impl std::ops::AddAssign for Phases {
    fn add_assign(&mut self, o: Phases) {
        self.forward_s += o.forward_s;
        self.backward_s += o.backward_s;
        self.reduce_s += o.reduce_s;
        self.update_s += o.update_s;
    }
}

/// What one step reports.
#[derive(Debug, Clone)]
pub struct StepStats {
    /// Mean loss over the global batch.
    pub loss: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// The named loss parts of this rank's last micro-batch.
    pub parts: Metrics,
    /// Where the time went.
    pub phases: Phases,
}

/// The model under training, its flat optimiser state and the ranks it is trained with.
pub struct Trainer<'c, M> {
    /// `None` only while the update rewrites its parameters.
    model: Option<M>,
    /// The master weights in the forward's precision, the buffer the model's parameters are
    /// views of.
    weights: Tensor<1>,
    layout: ParamLayout,
    optimizer: FlatAdamW,
    collective: &'c dyn Collective,
    settings: StepSettings,
    /// The autodiff device the model trains on.
    device: Device,
    /// End each phase on a one-element read-back, so [`Phases`] are the device's times
    /// rather than the launch queue's (benchmarks only: it adds syncs).
    pub profile: bool,
    /// Run the backward on this thread even on a GPU, where `sampo_ops::device::backward`
    /// moves it to torch's autograd thread (benchmarks only: the comparison).
    pub backward_in_caller: bool,
    /// The micro-step as a CUDA graph, where asked for ([`Trainer::use_cuda_graphs`]); taken
    /// out while a step records or replays it, which reads the rest of the trainer.
    graph: StepGraph,
    /// Steps this trainer has taken.
    steps_run: u64,
}

impl<'c, M: Module + Clone> Trainer<'c, M> {
    /// Takes `model` (on the autodiff version of `device`) with rank 0's initial weights on
    /// every rank; master weights and moments live on `device` from here on.
    pub fn new(model: M, optim: &OptimConfig, settings: StepSettings, collective: &'c dyn Collective, device: &Device) -> Self {
        let layout = flat::layout(&model);
        let mut master = flat::gather_values(&model);
        collective.broadcast(&mut master);
        let optimizer = FlatAdamW::new(optim, &layout, &master, device);
        let weights = optimizer.master.clone().cast(settings.dtype);
        let model = flat::scatter_views(model, &weights);
        Trainer {
            model: Some(model),
            weights,
            layout,
            optimizer,
            collective,
            settings,
            device: device.clone().autodiff(),
            profile: false,
            backward_in_caller: false,
            graph: StepGraph::Off,
            steps_run: 0,
        }
    }

    /// Records each micro-step as a CUDA graph from the second step on and replays it for
    /// every micro-batch that fits (`train.cuda_graphs`); where it cannot be recorded, the
    /// log says why once and the steps run as they are.
    pub fn use_cuda_graphs(&mut self, on: bool) {
        self.graph = if on { StepGraph::Pending } else { StepGraph::Off };
    }

    /// Continues from a checkpoint's master weights and moments.
    pub fn restore(&mut self, state: &TrainState) {
        self.optimizer.restore(&state.master, &state.adam_m, &state.adam_v, state.meta.adam_t);
        self.rescatter();
    }

    /// Where [`Trainer::use_cuda_graphs`] stands: `None` while off or not yet tried (the
    /// first step runs as it is), `Ok` once the micro-step is recorded, why not once refused.
    pub fn cuda_graph(&self) -> Option<Result<(), &str>> {
        self.graph.status()
    }

    /// The model with the current weights.
    pub fn model(&self) -> &M {
        self.model.as_ref().expect("a model between steps")
    }

    /// Where each parameter lives in the flat buffers.
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }

    /// The optimiser's flat state on the training device.
    pub fn optimizer(&self) -> &FlatAdamW {
        &self.optimizer
    }

    /// The updated master weights into the model: refilled in place where the backend can
    /// (one cast-copy, and no parameter for the host to rebuild while the GPU waits for the
    /// next step's work), scattered anew elsewhere.
    fn write_back(&mut self) {
        if !sampo_ops::device::refill(&self.weights, &self.optimizer.master) {
            self.rescatter();
        }
    }

    /// The model's parameters as views of a new cast of the master weights.
    fn rescatter(&mut self) {
        self.graph.invalidate();
        let model = self.model.take().expect("a model between steps");
        self.weights = self.optimizer.master.clone().cast(self.settings.dtype);
        self.model = Some(flat::scatter_views(model, &self.weights));
    }

    /// One optimiser step of global step `step` at learning rate `lr`: `loss` of each of this
    /// rank's `micro_batches`, gradients summed in order, then summed over ranks (every rank
    /// holds as many micro-batches) and averaged, clipped, checked for non-finite values, and
    /// applied. The loss is averaged the same way.
    ///
    /// The step waits for the device once (twice where the all-reduce goes through host
    /// memory): the loss and its parts come back with the gradient norm, after the
    /// all-reduce, and both are checked before the update. Everything that reads the
    /// micro-batches has run by then, so the caller may drop them once the step returns.
    pub fn step<B: GraphInput + 'static>(
        &mut self,
        step: u64,
        lr: f64,
        micro_batches: &[B],
        loss: impl Fn(&M, &B) -> (Tensor<1>, LossParts),
    ) -> anyhow::Result<StepStats> {
        // Spans for a profile's trace (`train.profile`): with it, each phase ends on the
        // device's end of its work, so the spans show the device's time.
        let _step = tracing::debug_span!("step", step).entered();
        let mut phases = Phases::default();
        let mut clock = Clock::new(self.profile);
        let n_local = micro_batches.len();
        let (mut grad_sum, mut loss_sum, mut parts) = (None::<Tensor<1>>, None::<Tensor<1>>, LossParts::default());
        for (i, batch) in micro_batches.iter().enumerate() {
            let _micro_step = tracing::debug_span!("micro_step", micro_batch = i).entered();
            // Dropout masks depend on (seed, step, global micro-batch), never on the world size.
            crate::device::seed(&self.device, step_seed(self.settings.seed, step, (self.collective.rank() * n_local + i) as u64));
            let Ran { micro_step: micro, replayed } = if !self.graph.is_on(self.steps_run) {
                self.profiled_micro_step(&loss, batch, &mut phases, &mut clock)
            } else {
                let mut graph = std::mem::replace(&mut self.graph, StepGraph::Off);
                let this = &*self;
                let micro_step = |b: &B| {
                    let (value, parts, loss) = this.forward(&loss, b);
                    MicroStep { loss, grad: this.backward(value), parts }
                };
                let ran = graph.run(&this.device, batch, micro_step);
                self.graph = graph;
                phases.backward_s += clock.lap(Some(&ran.micro_step.grad));
                ran
            };
            // The next replay writes over a replayed micro-step's buffers.
            let keep = |t: Tensor<1>| if replayed && i + 1 < n_local { sampo_ops::graph::deep_copy(&t) } else { t };
            loss_sum = Some(add(loss_sum, keep(micro.loss)));
            grad_sum = Some(add(grad_sum, keep(micro.grad)));
            parts = micro.parts;
        }
        let (Some(grad), Some(loss_sum)) = (grad_sum, loss_sum) else { bail!("step {step}: no micro-batch on rank {}", self.collective.rank()) };
        let reduce = tracing::debug_span!("all_reduce").entered();
        let (grad, loss_sum) = all_reduce(grad, loss_sum, self.collective);
        phases.reduce_s = clock.lap(Some(&grad));
        drop(reduce);
        let _update = tracing::debug_span!("update").entered();
        // The mean over micro-batches is the gradient of the global batch's mean loss; the
        // update's pass takes the sum to it, clipped.
        let micro_steps = n_local * self.collective.world_size();
        let riders = [vec![loss_sum], parts.tensors()].concat();
        // note: a host sync point, the step's only one unless the all-reduce went through
        // host memory.
        let Clipping { factor, norm: grad_norm, riders } = clip_factor(&grad, 1.0 / micro_steps as f64, self.settings.grad_clip, riders);
        let loss_value = riders[0] as f64 / micro_steps as f64;
        let parts = parts.fields(&riders[1..]);
        if !loss_value.is_finite() || !grad_norm.is_finite() {
            bail!("step {step}: non-finite loss {loss_value} or gradient norm {grad_norm}; stopping before the update");
        }
        self.optimizer.step(grad, factor, lr);
        self.write_back();
        phases.update_s = clock.lap(Some(&self.optimizer.master));
        self.steps_run += 1;
        Ok(StepStats { loss: loss_value, grad_norm, parts, phases })
    }

    /// The loss of `batch` with its parts, and the loss as the step's read-back takes it.
    fn forward<B>(&self, loss: &impl Fn(&M, &B) -> (Tensor<1>, LossParts), batch: &B) -> (Tensor<1>, LossParts, Tensor<1>) {
        let _forward = tracing::debug_span!("forward").entered();
        let (value, parts) = loss(self.model(), batch);
        let readable_loss = readable(value.clone());
        (value, parts, readable_loss)
    }

    /// The flat f32 gradient of `value`.
    fn backward(&self, value: Tensor<1>) -> Tensor<1> {
        let _backward = tracing::debug_span!("backward").entered();
        let grads = if self.backward_in_caller { value.backward() } else { sampo_ops::device::backward(&value) };
        let model = self.model();
        flat::gather_grads(model, &GradientsParams::from_grads(grads, model), &self.optimizer.master.device())
    }

    /// A micro-step run as it is, with each half's time on the clock.
    fn profiled_micro_step<B>(&self, loss: &impl Fn(&M, &B) -> (Tensor<1>, LossParts), batch: &B, phases: &mut Phases, clock: &mut Clock) -> Ran {
        let (value, parts, loss) = self.forward(loss, batch);
        phases.forward_s += clock.lap(Some(&loss));
        let grad = self.backward(value);
        phases.backward_s += clock.lap(Some(&grad));
        Ran { micro_step: MicroStep { loss, grad, parts }, replayed: false }
    }
}

/// Wall time between marks; when profiling, a mark first waits for the tensor it is given.
struct Clock {
    last: Instant,
    sync: bool,
}

impl Clock {
    fn new(sync: bool) -> Self {
        Clock { last: Instant::now(), sync }
    }

    fn lap(&mut self, ready: Option<&Tensor<1>>) -> f64 {
        if let (true, Some(t)) = (self.sync, ready) {
            let _: f32 = t.clone().slice(0..1).into_scalar();
        }
        let now = Instant::now();
        let lap = (now - self.last).as_secs_f64();
        self.last = now;
        lap
    }
}

/// `sum + t`, or `t` to start the sum.
fn add(sum: Option<Tensor<1>>, t: Tensor<1>) -> Tensor<1> {
    match sum {
        Some(sum) => sum + t,
        None => t,
    }
}

/// Sums the gradient over ranks, the (one-element) loss sum packed behind it so one
/// reduction carries both. One rank skips the collective entirely.
fn all_reduce(grad: Tensor<1>, loss_sum: Tensor<1>, collective: &dyn Collective) -> (Tensor<1>, Tensor<1>) {
    if collective.world_size() == 1 {
        return (grad, loss_sum);
    }
    let n = grad.dims()[0];
    let summed = collective.all_reduce_sum_device(Tensor::cat(vec![grad, loss_sum], 0));
    (summed.clone().slice(0..n), summed.slice(n..n + 1))
}

/// Seed of one micro-step's randomness (dropout).
fn step_seed(seed: u64, step: u64, micro_index: u64) -> u64 {
    sampo_data::seed::derive(seed, [sampo_data::seed::tag(b"dropout"), step, micro_index])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    /// Two ranks holding the same buffer: the sum doubles it.
    struct TwoAlike;

    impl Collective for TwoAlike {
        fn rank(&self) -> usize {
            0
        }
        fn world_size(&self) -> usize {
            2
        }
        fn all_reduce_sum(&self, buf: &mut [f32]) {
            buf.iter_mut().for_each(|x| *x *= 2.0);
        }
        fn broadcast(&self, _: &mut [f32]) {}
    }

    /// With several ranks the gradient goes through the collective with the loss sum packed
    /// behind it; alone, it never enters the collective.
    #[test]
    fn gradients_reduce_with_the_loss_packed_behind() {
        let device = Device::flex();
        let quarter = || Tensor::<1>::from_data([0.25f32], &device);
        let (reduced, loss) = all_reduce(Tensor::from_data([1.0f32, -2.0, 3.5], &device), quarter(), &TwoAlike);
        assert_eq!(reduced.into_data().try_into_vec::<f32>().unwrap(), vec![2.0, -4.0, 7.0]);
        assert_eq!(loss.into_scalar::<f32>(), 0.5);
        let (alone, loss) = all_reduce(Tensor::from_data([1.0f32], &device), quarter(), &crate::SingleProcess);
        assert!(alone.dims() == [1] && loss.into_scalar::<f32>() == 0.25);
    }

    /// Two micro-batches of one sample each take the step one batch of both takes: the mean
    /// of the micro-gradients is the batch gradient (within rounding), so is the loss.
    #[test]
    fn micro_batches_average_to_the_whole_batch() {
        let _rng = crate::lock_backend_rng();
        let device = Device::flex();
        let optim: OptimConfig = toml::from_str("lr = 1e-2\nweight_decay = 0.1\n").unwrap();
        let settings = StepSettings { grad_clip: 1.0, dtype: FloatDType::F32, seed: 0 };
        let rows = [[1.0f32, -2.0, 0.5], [0.3, 0.1, -1.0]];
        let loss = |m: &Linear, x: &Vec<[f32; 3]>| {
            let x = Tensor::<2>::from_data(TensorData::new(x.concat(), [x.len(), 3]), &device.clone().autodiff());
            (m.forward(x).square().mean(), LossParts::default())
        };
        let model: Linear = LinearConfig::new(3, 2).init(&device.clone().autodiff());
        let mut whole = Trainer::new(model.clone(), &optim, settings, &crate::SingleProcess, &device);
        let mut split = Trainer::new(model, &optim, settings, &crate::SingleProcess, &device);
        for step in 0..3 {
            let a = whole.step(step, 1e-2, &[rows.to_vec()], loss).unwrap();
            let b = split.step(step, 1e-2, &[vec![rows[0]], vec![rows[1]]], loss).unwrap();
            assert!((a.loss - b.loss).abs() < 1e-6 && (a.grad_norm - b.grad_norm).abs() < 1e-6, "{a:?} vs {b:?}");
        }
        let (w, s) = (whole.optimizer().download().0, split.optimizer().download().0);
        assert!(w.iter().zip(&s).all(|(a, b)| (a - b).abs() < 1e-6), "{w:?} vs {s:?}");
        assert_eq!(whole.optimizer().t, 3);
    }

    /// A 3 → 2 linear layer on flex, clipped at 1, lr 1e-2, alone.
    fn linear_trainer() -> Trainer<'static, Linear> {
        let device = Device::flex();
        let optim: OptimConfig = toml::from_str("lr = 1e-2\n").unwrap();
        let settings = StepSettings { grad_clip: 1.0, dtype: FloatDType::F32, seed: 0 };
        let model: Linear = LinearConfig::new(3, 2).init(&device.clone().autodiff());
        Trainer::new(model, &optim, settings, &crate::SingleProcess, &device)
    }

    /// The step reports the mean loss over its micro-batches and the parts of the last one.
    #[test]
    fn the_last_micro_batch_s_parts_are_logged() {
        let _rng = crate::lock_backend_rng();
        let mut trainer = linear_trainer();
        let loss = |m: &Linear, x: &f32| {
            let value = m.weight.val().sum().mul_scalar(0.0).add_scalar(*x);
            (value.clone(), LossParts::default().one("x", value.clone()).each("twice", vec![value.mul_scalar(2.0)]))
        };
        let stats = trainer.step(0, 1e-2, &[1.0, 3.0], loss).unwrap();
        assert_eq!(stats.loss, 2.0);
        assert_eq!(serde_json::to_value(stats.parts).unwrap(), serde_json::json!({ "x": 3.0, "twice": [6.0] }));
    }

    /// A non-finite loss stops the step before the update: the weights are unchanged.
    #[test]
    fn a_non_finite_loss_is_refused_before_the_update() {
        let _rng = crate::lock_backend_rng();
        let mut trainer = linear_trainer();
        let before = trainer.optimizer().download().0;
        let nan = |m: &Linear, _: &()| (m.weight.val().sum().mul_scalar(f32::NAN), LossParts::default());
        let err = trainer.step(4, 1e-2, &[()], nan).unwrap_err().to_string();
        assert!(err.starts_with("step 4: non-finite loss NaN"), "{err}");
        assert_eq!(trainer.optimizer().download().0, before);
    }
}
