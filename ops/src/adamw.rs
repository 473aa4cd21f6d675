//! The elementwise AdamW update of flat f32 buffers: torch's kernels on the LibTorch backend
//! (feature `tch`: nine passes over the buffers), burn's composed ops on any other (sixteen;
//! burn's LibTorch backend fuses nothing).

use burn::prelude::*;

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
    /// The update's number, from 1 (for the bias corrections).
    pub t: u64,
}

impl AdamWStep {
    /// `1 − β₁ᵗ` and `√(1 − β₂ᵗ)`.
    pub(crate) fn bias_corrections(&self) -> (f64, f64) {
        let t = self.t as i32;
        (1.0 - self.beta1.powi(t), (1.0 - self.beta2.powi(t)).sqrt())
    }
}

/// `[master, m, v]` (weights, first and second moments) after one step with gradient `grad`;
/// `shrink` is `1 − lr·wd` where weight decay applies and 1 elsewhere (decoupled decay, before
/// the Adam step, as torch's AdamW). The old state is taken by value, so each buffer can be
/// freed as soon as its successor exists.
pub fn update(state: [Tensor<1>; 3], grad: &Tensor<1>, shrink: &Tensor<1>, s: AdamWStep) -> [Tensor<1>; 3] {
    #[cfg(feature = "tch")]
    let state = match crate::torch::adamw(state, grad, shrink, s) {
        Ok(out) => return out,
        Err(state) => state,
    };
    reference(state, grad, shrink, s)
}

/// [`update`] composed of burn's ops.
pub fn reference([master, m, v]: [Tensor<1>; 3], grad: &Tensor<1>, shrink: &Tensor<1>, s: AdamWStep) -> [Tensor<1>; 3] {
    let (bc1, bc2_sqrt) = s.bias_corrections();
    let p = master * shrink.clone();
    let m = m.mul_scalar(s.beta1) + grad.clone().mul_scalar(1.0 - s.beta1);
    let v = v.mul_scalar(s.beta2) + (grad.clone() * grad.clone()).mul_scalar(1.0 - s.beta2);
    let denom = v.clone().sqrt().div_scalar(bc2_sqrt).add_scalar(s.eps);
    [p - (m.clone() / denom).mul_scalar(s.lr / bc1), m, v]
}
