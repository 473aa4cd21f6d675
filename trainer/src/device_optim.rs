//! AdamW and gradient clipping on a flat buffer that stays on the accelerator: the same
//! update, in the same order, as [`crate::optim::AdamW`] on the host, so a GPU step pays for
//! no parameter or gradient transfer. The moments leave the device only for a checkpoint.

use burn::prelude::*;
use sampo_config::OptimConfig;
use sampo_ops::adamw::{self, AdamWStep};

use crate::flat::ParamLayout;

/// Master weights and AdamW moments as flat device tensors.
#[derive(Debug, Clone)]
pub struct DeviceAdamW {
    cfg: OptimConfig,
    /// f32 master weights, `[total]`.
    pub master: Tensor<1>,
    /// First moments.
    pub m: Tensor<1>,
    /// Second moments.
    pub v: Tensor<1>,
    /// 1 where weight decay applies, else 0.
    decay: Tensor<1>,
    /// Updates applied so far.
    pub t: u64,
}

fn upload(values: &[f32], device: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(values.to_vec(), [values.len()]), device)
}

fn download(t: &Tensor<1>) -> Vec<f32> {
    t.clone().into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 data")
}

impl DeviceAdamW {
    /// Uploads host state (fresh: zero moments, `t = 0`; resumed: the checkpoint's).
    pub fn upload(cfg: &OptimConfig, layout: &ParamLayout, master: &[f32], m: &[f32], v: &[f32], t: u64, device: &Device) -> Self {
        let mut mask = vec![0f32; layout.total];
        for p in layout.params.iter().filter(|p| p.decay) {
            mask[p.offset..p.offset + p.len()].fill(1.0);
        }
        DeviceAdamW { cfg: cfg.clone(), master: upload(master, device), m: upload(m, device), v: upload(v, device), decay: upload(&mask, device), t }
    }

    /// Master weights and moments on the host (for a checkpoint).
    pub fn download(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        (download(&self.master), download(&self.m), download(&self.v))
    }

    /// One update with the (already averaged and clipped) gradient `grad`.
    pub fn step(&mut self, grad: Tensor<1>, lr: f64) {
        self.t += 1;
        // Decoupled weight decay: p·(1 − lr·wd) where decay applies.
        let shrink = self.decay.clone().mul_scalar(-(lr * self.cfg.weight_decay)).add_scalar(1.0);
        let s = AdamWStep { lr, beta1: self.cfg.beta1, beta2: self.cfg.beta2, eps: self.cfg.eps, t: self.t };
        // Moved out (0-element stand-ins meanwhile), so the update can free each old buffer
        // as soon as its successor exists.
        let device = self.master.device();
        let state = [&mut self.master, &mut self.m, &mut self.v].map(|t| std::mem::replace(t, Tensor::empty([0], &device)));
        [self.master, self.m, self.v] = adamw::update(state, &grad, &shrink, s);
    }
}

/// Global-norm clipping on the device ([`crate::optim::clip_grad_norm`]'s rule); returns the
/// clipped gradient and the norm before clipping (one scalar crosses to the host).
pub fn clip_grad_norm_device(grad: Tensor<1>, max_norm: f64) -> (Tensor<1>, f64) {
    let norm = (grad.clone().square().sum().into_scalar::<f32>() as f64).sqrt();
    let factor = if max_norm > 0.0 { (max_norm / (norm + 1e-6)).min(1.0) } else { 1.0 };
    (if factor < 1.0 { grad.mul_scalar(factor) } else { grad }, norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flat::ParamSpec;
    use crate::optim::{clip_grad_norm, AdamW};

    /// Three steps on the device path equal the host AdamW (itself tested against torch).
    #[test]
    fn device_adamw_matches_the_host_update() {
        let device = Device::flex();
        let cfg: OptimConfig = toml::from_str("lr = 1e-2\nweight_decay = 0.1\n").unwrap();
        let spec = |path: &str, offset, n, decay| ParamSpec { path: path.into(), shape: vec![n], offset, decay, module: "Linear".into() };
        let layout = ParamLayout { params: vec![spec("w", 0, 5, true), spec("b", 5, 3, false)], total: 8 };
        let mut master: Vec<f32> = (0..8).map(|i| 0.3 * i as f32 - 1.0).collect();
        let mut host = AdamW::new(&cfg, 8);
        let mut dev = DeviceAdamW::upload(&cfg, &layout, &master, &[0.0; 8], &[0.0; 8], 0, &device);
        for step in 0..3 {
            let mut g: Vec<f32> = (0..8).map(|i| ((i * 7 + step * 3) % 5) as f32 - 2.0).collect();
            let (clipped, norm) = clip_grad_norm_device(upload(&g, &device), 1.0);
            let host_norm = clip_grad_norm(&mut g, 1.0);
            assert!((norm - host_norm).abs() < 1e-5 * host_norm);
            host.step(&mut master, &g, &layout, 1e-2);
            dev.step(clipped, 1e-2);
        }
        let (got, m, v) = dev.download();
        for (a, b) in got.iter().zip(&master).chain(m.iter().zip(&host.m)).chain(v.iter().zip(&host.v)) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{got:?} vs {master:?}");
        }
        assert_eq!(dev.t, 3);
    }
}
