//! AdamW and gradient-norm clipping over flat f32 buffers, one kernel per backend: torch's
//! fused AdamW kernel on the LibTorch backend (feature `tch`, one pass over the buffers), a
//! loop over host memory on any other (flex). The loop is `torch.optim.AdamW`'s arithmetic in its order,
//! so flex runs reproduce to the bit.

use burn::prelude::*;

use crate::device::download;

/// The scalars of one AdamW update.
#[derive(Debug, Clone, Copy)]
pub struct AdamWStep {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the bias-corrected root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay (applied where the decay mask is 1).
    pub weight_decay: f64,
    /// The update's number, from 1 (for the bias corrections).
    pub t: u64,
    /// What the gradient is multiplied by before use: the factor of [`clip_factor`], a
    /// sum's 1 / count times the clipping factor (1: the gradient as it is). Applied inside
    /// the update's own pass, so neither costs a pass over the buffer of its own.
    pub grad_factor: f64,
}

impl AdamWStep {
    /// `1 − β₁ᵗ` and `√(1 − β₂ᵗ)`.
    pub(crate) fn bias_corrections(&self) -> (f64, f64) {
        let t = self.t as i32;
        (1.0 - self.beta1.powi(t), (1.0 - self.beta2.powi(t)).sqrt())
    }

    /// The factor weights that decay are multiplied by before the Adam step.
    pub(crate) fn shrink(&self) -> f64 {
        1.0 - self.lr * self.weight_decay
    }
}

/// Where decoupled weight decay applies in a flat buffer: a 0/1 mask for the host loop, and
/// the same as runs of equal flags, the parameter groups of torch's fused kernel.
#[derive(Debug, Clone)]
pub struct DecayMask {
    /// 1 where weight decay applies, else 0.
    pub mask: Tensor<1>,
    /// The buffer in order as runs of elements that all decay or all do not.
    #[cfg_attr(not(feature = "tch"), allow(dead_code))] // read by torch's fused kernel only
    pub(crate) runs: Vec<DecayRun>,
    /// Torch's views of the state buffers by run, kept from one update to the next.
    #[cfg(feature = "tch")]
    pub(crate) views: crate::torch::RunViews,
}

/// Elements `start..start + len` of a flat buffer, all decaying or all not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DecayRun {
    pub start: usize,
    pub len: usize,
    pub decays: bool,
}

impl DecayMask {
    /// The mask `flags` (1 = decays) on `device`.
    pub fn new(flags: &[f32], device: &Device) -> Self {
        let mut runs: Vec<DecayRun> = Vec::new();
        for (start, &f) in flags.iter().enumerate() {
            match runs.last_mut() {
                Some(run) if run.decays == (f != 0.0) => run.len += 1,
                _ => runs.push(DecayRun { start, len: 1, decays: f != 0.0 }),
            }
        }
        let mask = Tensor::from_data(TensorData::new(flags.to_vec(), [flags.len()]), device);
        DecayMask {
            mask,
            runs,
            #[cfg(feature = "tch")]
            views: Default::default(),
        }
    }
}

/// `[master, m, v]` (weights, first and second moments) after one step with gradient `grad`
/// (times `s.grad_factor`); `decay` says where weight decay applies (decoupled decay, before
/// the Adam step, as torch's AdamW). The old state and the gradient are taken by value, so
/// their buffers can be updated in place or freed as soon as their successors exist.
pub fn update(state: [Tensor<1>; 3], grad: Tensor<1>, decay: &DecayMask, s: AdamWStep) -> [Tensor<1>; 3] {
    #[cfg(feature = "tch")]
    let (state, grad) = match crate::torch::adamw(state, grad, decay, s) {
        Ok(out) => return out,
        Err(unchanged) => unchanged,
    };
    let device = grad.device();
    let [mut p, mut m, mut v] = state.map(download);
    update_host(&mut p, &mut m, &mut v, &download(grad), &download(decay.mask.clone()), s);
    [p, m, v].map(|buffer| {
        let n = buffer.len();
        Tensor::from_data(TensorData::new(buffer, [n]), &device)
    })
}

/// The flat f32 buffer the update runs over, from per-parameter parts of any float precision
/// (bf16 gradients of bf16 weights): on LibTorch one pass, torch's `cat` converting each part
/// as it copies it; elsewhere each part is cast first.
pub fn flat_f32(parts: Vec<Tensor<1>>) -> Tensor<1> {
    #[cfg(feature = "tch")]
    if let Some(flat) = crate::torch::cat_f32(&parts) {
        return flat;
    }
    Tensor::cat(parts.into_iter().map(|p| p.cast(burn::tensor::FloatDType::F32)).collect(), 0)
}

/// [`update`] on host buffers, in place.
fn update_host(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], decay: &[f32], s: AdamWStep) {
    assert!(p.len() == g.len() && m.len() == g.len() && v.len() == g.len() && decay.len() == g.len());
    let (bc1, bc2_sqrt) = s.bias_corrections();
    let step_size = (s.lr / bc1) as f32;
    let (b1, b2, eps, bc2_sqrt, shrink) = (s.beta1 as f32, s.beta2 as f32, s.eps as f32, bc2_sqrt as f32, s.shrink() as f32);
    let factor = s.grad_factor as f32;
    for i in 0..p.len() {
        if decay[i] != 0.0 {
            p[i] *= shrink;
        }
        let g = g[i] * factor;
        m[i] = b1 * m[i] + (1.0 - b1) * g;
        v[i] = b2 * v[i] + (1.0 - b2) * g * g;
        let denom = v[i].sqrt() / bc2_sqrt + eps;
        p[i] -= step_size * m[i] / denom;
    }
}

/// What [`clip_factor`] reads back: the factor for [`AdamWStep::grad_factor`], the norm of
/// `multiplier × grad`, and the riders' values in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Clipping {
    /// `multiplier` times the clipping factor: takes the buffer to `multiplier × grad`, clipped.
    pub factor: f64,
    /// The L2 norm of `multiplier × grad`, before clipping.
    pub norm: f64,
    /// The riders' values.
    pub riders: Vec<f32>,
}

/// The factor that takes `grad` to `multiplier × grad` clipped to an L2 norm of at most
/// `max_norm` (torch's `clip_grad_norm_`: `max_norm / (norm + 1e-6)`, capped at 1; `max_norm`
/// 0 turns clipping off), and the norm of `multiplier × grad`. The multiplier (a gradient
/// sum's 1 / count, for its mean) is folded into the update's pass this way, rather than a
/// pass of its own. The norm is summed in f64 on the host and in f32 on an accelerator.
/// `riders` (one-dimensional f32 tensors on `grad`'s device, such as the loss) come back in
/// the same transfer as the norm: on a GPU each read waits for all the work queued before
/// it, so one read per step keeps the device's queue full.
pub fn clip_factor(grad: &Tensor<1>, multiplier: f64, max_norm: f64, riders: Vec<Tensor<1>>) -> Clipping {
    for rider in &riders {
        assert!(
            rider.dtype() == burn::tensor::DType::F32 && rider.device() == grad.device(),
            "a rider is {:?} on {:?}; the gradient f32 on {:?}",
            rider.dtype(),
            rider.device(),
            grad.device()
        );
    }
    let (norm, riders) = norm_and_riders(grad, riders);
    let norm = norm * multiplier;
    let clip = if max_norm > 0.0 { (max_norm / (norm + 1e-6)).min(1.0) } else { 1.0 };
    Clipping { factor: multiplier * clip, norm, riders }
}

fn norm_and_riders(grad: &Tensor<1>, riders: Vec<Tensor<1>>) -> (f64, Vec<f32>) {
    #[cfg(feature = "tch")]
    if let Some(norm) = crate::torch::l2_norm(grad) {
        let mut values = download(Tensor::cat([vec![norm], riders].concat(), 0));
        let norm = values.remove(0) as f64;
        return (norm, values);
    }
    let norm = download(grad.clone()).iter().map(|&g| (g as f64) * (g as f64)).sum::<f64>().sqrt();
    (norm, if riders.is_empty() { Vec::new() } else { download(Tensor::cat(riders, 0)) })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference: torch.optim.AdamW([p, q], lr=0.01, weight_decay=0.1 on p only, eps=1e-8),
    /// three steps with the gradients below (PyTorch 2.9, float32):
    ///   p = torch.tensor([0.5, -1.0, 2.0]); q = torch.tensor([0.25, 3.0])
    ///   grads = [[0.1, -0.2, 0.3, 1.0, -0.5], [-0.4, 0.0, 0.2, 0.5, 0.5], [0.3, 0.1, -0.1, -2.0, 0.25]]
    #[test]
    fn matches_torch_adamw() {
        let device = Device::flex();
        let flat = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), &device);
        let decay = DecayMask::new(&[1.0, 1.0, 1.0, 0.0, 0.0], &device);
        assert_eq!(decay.runs, vec![DecayRun { start: 0, len: 3, decays: true }, DecayRun { start: 3, len: 2, decays: false }]);
        let mut state = [flat(&[0.5, -1.0, 2.0, 0.25, 3.0]), flat(&[0.0; 5]), flat(&[0.0; 5])];
        let grads = [[0.1, -0.2, 0.3, 1.0, -0.5], [-0.4, 0.0, 0.2, 0.5, 0.5], [0.3, 0.1, -0.1, -2.0, 0.25]];
        for (t, g) in grads.iter().enumerate() {
            let s = AdamWStep { lr: 0.01, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.1, t: t as u64 + 1, grad_factor: 1.0 };
            state = update(state, flat(g), &decay, s);
        }
        let params = download(state[0].clone());
        let torch = [0.49384776, -0.978_556_6, 1.968_813_4, 0.23274177, 3.006_959_2];
        for (a, b) in params.iter().zip(torch) {
            assert!((a - b).abs() < 2e-6, "{params:?}");
        }
    }

    /// Clipping by hand: a 3-4-5 gradient clipped to norm 1 (factor 1 / (5 + 1e-6)); below
    /// the limit, and with clipping off, the factor is 1; a multiplier of ½ halves the norm
    /// and enters the factor. Riders come back in order.
    #[test]
    fn clipping_by_hand() {
        let device = Device::flex();
        let g = Tensor::<1>::from_data([3.0f32, 4.0], &device);
        let riders = vec![Tensor::<1>::from_data([0.5f32], &device), Tensor::<1>::from_data([-1.0f32, 2.0], &device)];
        let clipping = clip_factor(&g, 1.0, 1.0, riders);
        assert_eq!((clipping.factor, clipping.norm), (1.0 / (5.0 + 1e-6), 5.0));
        assert_eq!(clipping.riders, vec![0.5, -1.0, 2.0]);
        let unclipped = Clipping { factor: 1.0, norm: 5.0, riders: Vec::new() };
        assert_eq!(clip_factor(&g, 1.0, 10.0, Vec::new()), unclipped);
        assert_eq!(clip_factor(&g, 1.0, 0.0, Vec::new()), unclipped);
        let halved = clip_factor(&g, 0.5, 1.0, Vec::new());
        assert_eq!((halved.factor, halved.norm), (0.5 / (2.5 + 1e-6), 2.5));
        assert_eq!(clip_factor(&g, 0.5, 10.0, Vec::new()).factor, 0.5);
    }

    /// A rider that would not survive the shared read (another precision) is refused by name.
    #[test]
    #[should_panic(expected = "a rider is BF16")]
    fn a_bf16_rider_is_refused() {
        let device = Device::flex();
        let rider = Tensor::<1>::from_data([1.0f32], &device).cast(burn::tensor::FloatDType::BF16);
        clip_factor(&Tensor::<1>::from_data([3.0f32, 4.0], &device), 1.0, 1.0, vec![rider]);
    }

    /// The update with a gradient factor is the update of the gradient scaled beforehand,
    /// bit for bit on the host (the same product, taken inside the loop).
    #[test]
    fn gradient_factor_scales_the_gradient() {
        let device = Device::flex();
        let flat = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), &device);
        let decay = DecayMask::new(&[1.0, 0.0, 1.0], &device);
        let state = || [flat(&[0.5, -1.0, 2.0]), flat(&[0.1, 0.2, -0.3]), flat(&[0.01, 0.02, 0.03])];
        let s = AdamWStep { lr: 0.01, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.1, t: 2, grad_factor: 1.0 };
        let factor = 0.37f32;
        let folded = update(state(), flat(&[3.0, -4.0, 0.5]), &decay, AdamWStep { grad_factor: factor as f64, ..s });
        let scaled = update(state(), flat(&[3.0 * factor, -4.0 * factor, 0.5 * factor]), &decay, s);
        for (a, b) in folded.into_iter().zip(scaled) {
            assert_eq!(download(a), download(b));
        }
    }
}
