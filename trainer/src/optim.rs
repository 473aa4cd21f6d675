//! AdamW over the flat parameter buffer, kept on the training device (paper table C's
//! optimiser), and the warm-up + cosine schedule. The arithmetic is `sampo_ops::adamw`'s:
//! torch's fused AdamW kernel on LibTorch (GPU or CPU), `torch.optim.AdamW`'s loop on flex.

use burn::prelude::*;
use sampo_config::OptimConfig;
use sampo_ops::adamw::{self, AdamWStep, DecayMask};

use crate::flat::ParamLayout;

/// Master weights and AdamW moments as flat f32 tensors on the training device. They leave
/// it only for a checkpoint.
#[derive(Debug, Clone)]
pub struct FlatAdamW {
    cfg: OptimConfig,
    /// f32 master weights, `[total]`.
    pub master: Tensor<1>,
    /// First moments.
    pub m: Tensor<1>,
    /// Second moments.
    pub v: Tensor<1>,
    /// Where weight decay applies.
    decay: DecayMask,
    /// Updates applied so far.
    pub t: u64,
}

/// A flat host buffer on the device, through the upload that does not drain a GPU's queue.
fn upload(values: &[f32], device: &Device) -> Tensor<1> {
    sampo_ops::device::upload(values, [values.len()], device)
}

impl FlatAdamW {
    /// Fresh state (zero moments, `t = 0`) over the weights `master`.
    pub fn new(cfg: &OptimConfig, layout: &ParamLayout, master: &[f32], device: &Device) -> Self {
        let zeros = Tensor::zeros([layout.total], device);
        FlatAdamW { cfg: cfg.clone(), master: upload(master, device), m: zeros.clone(), v: zeros, decay: DecayMask::new(&layout.decay_mask(), device), t: 0 }
    }

    /// Replaces the state with a checkpoint's.
    pub fn restore(&mut self, master: &[f32], m: &[f32], v: &[f32], t: u64) {
        let device = self.master.device();
        (self.master, self.m, self.v, self.t) = (upload(master, &device), upload(m, &device), upload(v, &device), t);
    }

    /// Master weights and moments on the host (for a checkpoint).
    pub fn download(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        [&self.master, &self.m, &self.v].map(|t| sampo_ops::device::download(t.clone())).into()
    }

    /// One update with the gradient `grad` times `grad_factor` (its mean's 1 / count and the
    /// clipping factor, 1 for none: applied inside the update's pass).
    pub fn step(&mut self, grad: Tensor<1>, grad_factor: f64, lr: f64) {
        self.t += 1;
        let c = &self.cfg;
        let s = AdamWStep { lr, beta1: c.beta1, beta2: c.beta2, eps: c.eps, weight_decay: c.weight_decay, t: self.t, grad_factor };
        // Moved out (0-element stand-ins meanwhile), so the update can write into the buffers
        // in place where no other tensor shares them.
        let device = self.master.device();
        let state = [&mut self.master, &mut self.m, &mut self.v].map(|t| std::mem::replace(t, Tensor::empty([0], &device)));
        [self.master, self.m, self.v] = adamw::update(state, grad, &self.decay, s);
    }
}

/// Learning rate at `step` (0-based) of `total`: linear warm-up to `lr`, then cosine decay
/// that would reach `lr · min_lr_ratio` at step `total`, one past the last; the last step
/// runs one step's decay above the floor.
pub fn lr_at(cfg: &OptimConfig, step: u64, total: u64) -> f64 {
    let warmup = cfg.warmup_steps;
    if step < warmup {
        return cfg.lr * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    let floor = cfg.lr * cfg.min_lr_ratio;
    floor + (cfg.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flat::ParamSpec;

    fn cfg() -> OptimConfig {
        toml::from_str("lr = 0.01\nweight_decay = 0.1\nwarmup_steps = 2\n").unwrap()
    }

    #[test]
    fn schedule_by_hand() {
        let c = cfg();
        assert!((lr_at(&c, 0, 10) - 0.005).abs() < 1e-12, "warm-up step 1 of 2");
        assert!((lr_at(&c, 2, 10) - 0.01).abs() < 1e-12, "peak after warm-up");
        assert!((lr_at(&c, 6, 10) - 0.005).abs() < 1e-12, "cosine midpoint");
        // The last step, 7 of the 8 decay steps in: 0.005 (1 + cos 7π/8).
        assert!((lr_at(&c, 9, 10) - 3.806023374436e-04).abs() < 1e-15, "last step");
        assert!(lr_at(&c, 10, 10).abs() < 1e-12, "decays to 0 one past the last step");
    }

    /// The decay mask follows the layout: torch.optim.AdamW([p, q], weight_decay=0.1 on p
    /// only) for three steps, as in `sampo_ops::adamw`'s reference test.
    #[test]
    fn weight_decay_applies_where_the_layout_says() {
        let layout = ParamLayout {
            params: vec![
                ParamSpec { path: "p.weight".into(), shape: vec![3], offset: 0, decay: true, module: "Linear".into() },
                ParamSpec { path: "q.bias".into(), shape: vec![2], offset: 3, decay: false, module: "Linear".into() },
            ],
            total: 5,
        };
        let device = Device::flex();
        let mut opt = FlatAdamW::new(&cfg(), &layout, &[0.5, -1.0, 2.0, 0.25, 3.0], &device);
        for g in [[0.1, -0.2, 0.3, 1.0, -0.5], [-0.4, 0.0, 0.2, 0.5, 0.5], [0.3, 0.1, -0.1, -2.0, 0.25]] {
            opt.step(upload(&g, &device), 1.0, 0.01);
        }
        let torch = [0.49384776, -0.978_556_6, 1.968_813_4, 0.23274177, 3.006_959_2];
        let (params, _, _) = opt.download();
        for (a, b) in params.iter().zip(torch) {
            assert!((a - b).abs() < 2e-6, "{params:?}");
        }
        assert_eq!(opt.t, 3);
    }
}
