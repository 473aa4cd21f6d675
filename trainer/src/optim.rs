//! AdamW over the flat parameter buffer, with global-norm gradient clipping and the
//! warm-up + cosine schedule (paper table C).

use sampo_config::OptimConfig;

use crate::flat::ParamLayout;

/// AdamW moments and step count; PyTorch's update order, so results match `torch.optim.AdamW`.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    cfg: OptimConfig,
    /// First moments, flat.
    pub m: Vec<f32>,
    /// Second moments, flat.
    pub v: Vec<f32>,
    /// Updates applied so far.
    pub t: u64,
}

impl AdamW {
    /// Zero moments for `n` parameters.
    pub fn new(cfg: &OptimConfig, n: usize) -> Self {
        AdamW { cfg: cfg.clone(), m: vec![0.0; n], v: vec![0.0; n], t: 0 }
    }

    /// One update of `params` with `grads` at learning rate `lr`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], layout: &ParamLayout, lr: f64) {
        assert_eq!(params.len(), grads.len());
        self.t += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(self.t as i32);
        let bc2_sqrt = (1.0 - b2.powi(self.t as i32)).sqrt();
        let step_size = (lr / bc1) as f32;
        let (b1, b2, eps) = (b1 as f32, b2 as f32, self.cfg.eps as f32);
        for spec in &layout.params {
            let shrink = if spec.decay { (1.0 - lr * self.cfg.weight_decay) as f32 } else { 1.0 };
            let range = spec.offset..spec.offset + spec.len();
            let (p, g) = (&mut params[range.clone()], &grads[range.clone()]);
            let (m, v) = (&mut self.m[range.clone()], &mut self.v[range]);
            for i in 0..p.len() {
                p[i] *= shrink; // decoupled weight decay
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let denom = v[i].sqrt() / bc2_sqrt as f32 + eps;
                p[i] -= step_size * m[i] / denom;
            }
        }
    }
}

/// L2 norm of the whole gradient (accumulated in f64).
pub fn global_norm(grads: &[f32]) -> f64 {
    grads.iter().map(|&g| (g as f64) * (g as f64)).sum::<f64>().sqrt()
}

/// Scales `grads` so their global norm is at most `max_norm` (PyTorch's `clip_grad_norm_`:
/// factor `max_norm / (norm + 1e-6)`, capped at 1); returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f64) -> f64 {
    let norm = global_norm(grads);
    if max_norm > 0.0 {
        let factor = (max_norm / (norm + 1e-6)).min(1.0) as f32;
        if factor < 1.0 {
            grads.iter_mut().for_each(|g| *g *= factor);
        }
    }
    norm
}

/// Learning rate at `step` (0-based) of `total`: linear warm-up to `lr`, then cosine decay to
/// `lr · min_lr_ratio` at the last step.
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
    fn matches_torch_adamw() {
        // Reference: torch.optim.AdamW([p, q], lr=0.01, weight_decay=0.1 on p only, eps=1e-8),
        // three steps with the gradients below (PyTorch 2.9, float32):
        //   p = torch.tensor([0.5, -1.0, 2.0]); q = torch.tensor([0.25, 3.0])
        //   grads = [[0.1, -0.2, 0.3, 1.0, -0.5], [-0.4, 0.0, 0.2, 0.5, 0.5], [0.3, 0.1, -0.1, -2.0, 0.25]]
        let layout = ParamLayout {
            params: vec![
                ParamSpec { path: "p.weight".into(), shape: vec![3], offset: 0, decay: true, module: "Linear".into() },
                ParamSpec { path: "q.bias".into(), shape: vec![2], offset: 3, decay: false, module: "Linear".into() },
            ],
            total: 5,
        };
        let mut params = vec![0.5, -1.0, 2.0, 0.25, 3.0];
        let grads = [[0.1, -0.2, 0.3, 1.0, -0.5], [-0.4, 0.0, 0.2, 0.5, 0.5], [0.3, 0.1, -0.1, -2.0, 0.25]];
        let mut opt = AdamW::new(&cfg(), 5);
        for g in grads {
            opt.step(&mut params, &g, &layout, 0.01);
        }
        let torch = [0.49384776, -0.97855657, 1.96881342, 0.23274177, 3.00695920];
        for (a, b) in params.iter().zip(torch) {
            assert!((a - b).abs() < 2e-6, "{params:?}");
        }
    }

    #[test]
    fn clipping_and_schedule_by_hand() {
        let mut g = vec![3.0, 4.0];
        assert_eq!(clip_grad_norm(&mut g, 1.0), 5.0);
        assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
        let c = cfg();
        assert!((lr_at(&c, 0, 10) - 0.005).abs() < 1e-12, "warm-up step 1 of 2");
        assert!((lr_at(&c, 2, 10) - 0.01).abs() < 1e-12, "peak after warm-up");
        assert!((lr_at(&c, 6, 10) - 0.005).abs() < 1e-12, "cosine midpoint");
        assert!(lr_at(&c, 10, 10).abs() < 1e-12, "decays to 0");
    }
}
