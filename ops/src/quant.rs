//! VAR-style multi-scale residual quantisation (paper §3.2, VAR's `VectorQuantizer2`).
//!
//! Encoding a latent `f` walks the scales from small to large:
//!
//! ```text
//! f_rest = f, f_hat = 0
//! for (si, pn) in scales:                  // from small to large
//!     z      = area(f_rest → pn×pn)        // identity at the latent size
//!     idx    = nearest code of z
//!     h      = Phi_k(bicubic(e[idx] → H×W))  // k by nearest tick of si/(SN−1)
//!     f_hat += h;  f_rest −= h
//! ```
//!
//! with `Phi(h) = (1 − r)·h + r·conv3x3(h)` and four shared `Phi` (ticks
//! `linspace(1/12, 11/12, 4)` as numpy computes them, see [`phi_index`]). VQ loss = mean over scales of
//! `β·mse(sg(f_hat), f) + mse(f_hat, sg(f))`; the output is straight-through, `f + sg(f_hat − f)`.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, Initializer, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::FloatDType;

use crate::resize::{area_resize, bicubic_resize};

/// Configuration of a [`MultiScaleQuantizer`].
#[derive(Config, Debug)]
pub struct QuantizerConfig {
    /// Code vector width `C`.
    pub embed_dim: usize,
    /// Codebook entries `V`.
    pub codebook_size: usize,
    /// Side lengths of the scales, small to large, each ≤ the latent size.
    pub scales: Vec<usize>,
    /// Commitment weight β.
    #[config(default = 0.25)]
    pub beta: f64,
    /// Number of shared Phi refiners.
    #[config(default = 4)]
    pub phi_count: usize,
    /// Phi residual ratio `r`.
    #[config(default = 0.5)]
    pub phi_ratio: f64,
}

impl QuantizerConfig {
    /// Builds the quantiser with a uniform codebook in `±1/V` (VAR's init) and default convs.
    pub fn init(&self, device: &Device) -> MultiScaleQuantizer {
        let v = self.codebook_size as f64;
        let embedding =
            EmbeddingConfig::new(self.codebook_size, self.embed_dim).with_initializer(Initializer::Uniform { min: -1.0 / v, max: 1.0 / v }).init(device);
        let quant_resi = (0..self.phi_count)
            .map(|_| Conv2dConfig::new([self.embed_dim, self.embed_dim], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(device))
            .collect();
        MultiScaleQuantizer { embedding, quant_resi, scales: self.scales.clone(), beta: self.beta, phi_ratio: self.phi_ratio }
    }
}

/// A codebook plus shared Phi refiners, quantising a latent over several scales.
#[derive(Module, Debug)]
pub struct MultiScaleQuantizer {
    /// The codebook, `weight: [V, C]`.
    pub embedding: Embedding,
    /// The shared Phi convolutions.
    pub quant_resi: Vec<Conv2d>,
    #[module(skip)]
    scales: Vec<usize>,
    #[module(skip)]
    beta: f64,
    #[module(skip)]
    phi_ratio: f64,
}

/// What [`MultiScaleQuantizer::forward`] returns.
#[derive(Debug)]
pub struct Quantized {
    /// Straight-through output `f + sg(f_hat − f)`: the value of `f_hat`, the gradient of `f`.
    pub f_st: Tensor<4>,
    /// The reconstruction `f_hat` (differentiable w.r.t. the codebook and Phi).
    pub f_hat: Tensor<4>,
    /// Mean over scales of `β·mse(sg(f_hat), f) + mse(f_hat, sg(f))`.
    pub vq_loss: Tensor<1>,
    /// Code indices per scale, each `[batch, pn·pn]` in row-major order.
    pub indices: Vec<Tensor<2, Int>>,
}

impl MultiScaleQuantizer {
    /// The scales, small to large.
    pub fn scales(&self) -> &[usize] {
        &self.scales
    }

    /// Codebook entries `V`.
    pub fn codebook_size(&self) -> usize {
        self.embedding.weight.dims()[0]
    }

    /// `Phi` for scale `si` of `sn`: `Phi_k` with `k = phi_index(si, sn, K)`.
    fn phi(&self, h: Tensor<4>, si: usize, sn: usize) -> Tensor<4> {
        let nearest = phi_index(si, sn, self.quant_resi.len());
        let r = self.phi_ratio;
        let conv = &self.quant_resi[nearest];
        let refined = crate::conv::conv2d(conv, h.clone().cast(conv.weight.val().dtype())).cast(FloatDType::F32);
        h.mul_scalar(1.0 - r) + refined.mul_scalar(r)
    }

    /// `h` of one scale: codes looked up, bicubic-upsampled to the latent, refined by Phi.
    ///
    /// # Shapes
    /// `idx: [batch, pn·pn]` → `[batch, C, latent, latent]`
    fn scale_residual(&self, idx: Tensor<2, Int>, si: usize, latent: usize) -> Tensor<4> {
        let pn = self.scales[si];
        let [b, _] = idx.dims();
        let c = self.embedding.weight.dims()[1];
        let h = self.embedding.forward(idx).cast(FloatDType::F32); // [b, pn·pn, C]
        let h = h.swap_dims(1, 2).reshape([b, c, pn, pn]);
        self.phi(bicubic_resize(h, latent), si, self.scales.len())
    }

    /// Quantises `f` over all scales.
    ///
    /// In f32 whatever the weights' precision (bf16 in mixed-precision training): the code
    /// a latent is given, the residuals and the VQ losses are all f32, and so are the
    /// outputs.
    ///
    /// # Shapes
    /// `f: [batch, C, H, H]` with `H` ≥ every scale.
    pub fn forward(&self, f: Tensor<4>) -> Quantized {
        let f = f.cast(FloatDType::F32);
        let [b, c, h, w] = f.dims();
        assert_eq!(h, w, "quantiser needs a square latent, got {h}×{w}");
        let sn = self.scales.len();
        let f_no_grad = f.clone().detach();
        let mut f_rest = f_no_grad.clone();
        let mut f_hat = Tensor::<4>::zeros([b, c, h, w], &f.device());
        let mut vq_loss = Tensor::<1>::zeros([1], &f.device());
        let mut indices = Vec::with_capacity(sn);
        for (si, &pn) in self.scales.iter().enumerate() {
            // from small to large
            let z = area_resize(f_rest.clone(), pn); // [b, C, pn, pn]
            let z_nc = z.permute([0, 2, 3, 1]).reshape([b * pn * pn, c]);
            let idx = nearest_code(z_nc, self.embedding.weight.val().detach().cast(FloatDType::F32)).reshape([b, pn * pn]);
            let h_bchw = self.scale_residual(idx.clone(), si, h);
            f_hat = f_hat + h_bchw.clone();
            f_rest = f_rest - h_bchw.detach();
            let commit = (f_hat.clone().detach() - f.clone()).square().mean().mul_scalar(self.beta);
            let codebook = (f_hat.clone() - f_no_grad.clone()).square().mean();
            vq_loss = vq_loss + commit + codebook;
            indices.push(idx);
        }
        let vq_loss = vq_loss.div_scalar(sn as f64);
        let f_st = f_hat.clone().detach() - f_no_grad + f;
        Quantized { f_st, f_hat, vq_loss, indices }
    }

    /// Rebuilds `f_hat` from the codes of the first `upto` scales (all of them for decoding).
    ///
    /// # Shapes
    /// each `indices[si]: [batch, pn·pn]` → `[batch, C, latent, latent]`
    pub fn f_hat_from_indices(&self, indices: &[Tensor<2, Int>], latent: usize) -> Tensor<4> {
        let mut f_hat: Option<Tensor<4>> = None;
        for (si, idx) in indices.iter().enumerate() {
            let h = self.scale_residual(idx.clone(), si, latent);
            f_hat = Some(match f_hat {
                Some(acc) => acc + h,
                None => h,
            });
        }
        f_hat.expect("at least one scale")
    }

    /// Teacher-forcing inputs of scales 2..K (VAR's `idxBl_to_var_input`): after adding the
    /// residuals of scales `< si`, the running `f_hat` area-resized to scale `si`.
    ///
    /// # Shapes
    /// each `indices[si]: [batch, pn·pn]` → `K − 1` tensors `[batch, pn_{si}², C]`, si = 1..K
    pub fn teacher_forcing_inputs(&self, indices: &[Tensor<2, Int>], latent: usize) -> Vec<Tensor<3>> {
        let sn = self.scales.len();
        let mut inputs = Vec::with_capacity(sn.saturating_sub(1));
        let mut f_hat: Option<Tensor<4>> = None;
        for (si, codes) in indices.iter().enumerate().take(sn - 1) {
            let h = self.scale_residual(codes.clone(), si, latent);
            let acc = match f_hat {
                Some(acc) => acc + h,
                None => h,
            };
            inputs.push(self.scale_input(acc.clone(), si + 1));
            f_hat = Some(acc);
        }
        inputs
    }

    /// The input of scale `si` given the running `f_hat` of the scales before it: `f_hat`
    /// area-resized to scale `si`, one row per position.
    ///
    /// # Shapes
    /// `f_hat: [batch, C, latent, latent]` → `[batch, pn_si², C]`
    pub fn scale_input(&self, f_hat: Tensor<4>, si: usize) -> Tensor<3> {
        let pn = self.scales[si];
        let [b, c, _, _] = f_hat.dims();
        area_resize(f_hat, pn).reshape([b, c, pn * pn]).swap_dims(1, 2)
    }

    /// Continues teacher forcing at inference: given the running `f_hat` after scale `si`'s codes,
    /// adds them and returns the new `f_hat` (used by rollouts, one scale at a time).
    pub fn add_scale(&self, f_hat: Tensor<4>, idx: Tensor<2, Int>, si: usize) -> Tensor<4> {
        let latent = f_hat.dims()[2];
        f_hat + self.scale_residual(idx, si, latent)
    }
}

/// Which of `k` shared Phi refines scale `si` of `sn`: the first tick nearest to `si/(sn − 1)`,
/// exactly as VAR's `PhiPartiallyShared` picks it (`argmin |ticks − at|` in float64), so a
/// checkpoint written by the PyTorch code reconstructs identically. The ticks decide exact ties
/// (10 scales: `[0,0,1,1,1,2,2,3,3,3]`), so their last bit matters: see [`phi_ticks`].
pub(crate) fn phi_index(si: usize, sn: usize, k: usize) -> usize {
    let at = if sn > 1 { si as f64 / (sn - 1) as f64 } else { 0.0 };
    let ticks = phi_ticks(k);
    // `min_by` keeps the first of equal minima, as numpy's argmin does.
    (0..k).min_by(|&a, &b| (ticks[a] - at).abs().total_cmp(&(ticks[b] - at).abs())).expect("at least one Phi")
}

/// VAR's Phi ticks: `np.linspace(1/3/K, 1 − 1/3/K, K)` for `K = 4`, else
/// `np.linspace(1/2/K, 1 − 1/2/K, K)`.
pub(crate) fn phi_ticks(k: usize) -> Vec<f64> {
    let kf = k as f64;
    let start = if k == 4 { 1.0 / 3.0 / kf } else { 1.0 / 2.0 / kf };
    linspace(start, 1.0 - start, k)
}

/// numpy's `linspace(start, stop, num)` to the bit: `start + i·step` with
/// `step = (stop − start)/(num − 1)`, and the last value set to `stop`.
pub(crate) fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    if num == 1 {
        return vec![start];
    }
    let step = (stop - start) / (num - 1) as f64;
    let mut ticks: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    if let Some(last) = ticks.last_mut() {
        *last = stop;
    }
    ticks
}

/// Index of the nearest codebook row for each row of `z` (squared Euclidean distance,
/// `‖z‖² + ‖e‖² − 2·z·eᵀ`, ties to the lowest index).
///
/// # Shapes
/// `z: [n, C]`, `codebook: [V, C]` → `[n]`
pub(crate) fn nearest_code(z: Tensor<2>, codebook: Tensor<2>) -> Tensor<1, Int> {
    let z_sq = z.clone().square().sum_dim(1); // [n, 1]
    let e_sq = codebook.clone().square().sum_dim(1).reshape([1, -1]); // [1, V]
    let dist = z_sq + e_sq - z.matmul(codebook.transpose()).mul_scalar(2.0); // [n, V]
    dist.argmin(1).reshape([-1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, Fixtures};
    use burn::module::Param;

    fn quantizer(fx: &Fixtures, scales: &[usize], device: &Device) -> MultiScaleQuantizer {
        let mut q = QuantizerConfig::new(8, 32, scales.to_vec()).init(device);
        q.embedding.weight = Param::from_tensor(fx.float::<2>("quant.codebook").autodiff());
        let w = fx.float::<5>("quant.phi_w").autodiff();
        let b = fx.float::<2>("quant.phi_b").autodiff();
        for (k, conv) in q.quant_resi.iter_mut().enumerate() {
            conv.weight = Param::from_tensor(w.clone().slice(k..k + 1).squeeze_dim::<4>(0));
            conv.bias = Some(Param::from_tensor(b.clone().slice(k..k + 1).squeeze_dim::<1>(0)));
        }
        q
    }

    fn check_case(case: &str, scales: &[usize]) {
        let fx = Fixtures::load();
        let device = Device::flex().autodiff();
        let q = quantizer(&fx, scales, &device);
        let f = fx.float::<4>("quant.f").autodiff().require_grad();
        let out = q.forward(f.clone());
        for (si, idx) in out.indices.iter().enumerate() {
            let want = fx.int::<2>(&format!("quant.{case}.idx_{si}"));
            assert_eq!(crate::testing::ints(idx), crate::testing::ints(&want), "{case} scale {si}");
        }
        assert_close(&format!("{case} f_hat"), out.f_hat.clone(), fx.float::<4>(&format!("quant.{case}.f_hat")), 1e-5);
        assert_close(&format!("{case} f_st"), out.f_st.clone(), fx.float::<4>(&format!("quant.{case}.f_hat")), 1e-5);
        assert_close(&format!("{case} vq"), out.vq_loss.clone(), fx.float::<1>(&format!("quant.{case}.vq_loss")), 1e-5);

        let grad_out = fx.float::<4>("quant.grad_out").autodiff();
        let objective = out.vq_loss + (out.f_st * grad_out).sum();
        let grads = objective.backward();
        assert_close(&format!("{case} grad f"), f.grad(&grads).unwrap(), fx.float::<4>(&format!("quant.{case}.grad_f")), 1e-5);
        let g_cb = q.embedding.weight.val().grad(&grads).unwrap();
        assert_close(&format!("{case} grad codebook"), g_cb, fx.float::<2>(&format!("quant.{case}.grad_codebook")), 1e-5);
        let want_w = fx.float::<5>(&format!("quant.{case}.grad_phi_w"));
        for (k, conv) in q.quant_resi.iter().enumerate() {
            let want = want_w.clone().slice(k..k + 1).squeeze_dim::<4>(0);
            match conv.weight.val().grad(&grads) {
                Some(g) => assert_close(&format!("{case} grad phi {k}"), g, want, 1e-5),
                None => assert_eq!(want.abs().max().into_scalar::<f32>(), 0.0, "{case}: phi {k} unused but has a reference gradient"),
            }
        }

        let tf = q.teacher_forcing_inputs(&out.indices, 16);
        assert_eq!(tf.len(), scales.len() - 1);
        for (i, t) in tf.into_iter().enumerate() {
            assert_close(&format!("{case} tf {}", i + 1), t, fx.float::<3>(&format!("quant.{case}.tf_{}", i + 1)), 1e-5);
        }
        let rebuilt = q.f_hat_from_indices(&out.indices, 16);
        assert_close(&format!("{case} rebuilt"), rebuilt, fx.float::<4>(&format!("quant.{case}.f_hat")), 1e-5);
    }

    #[test]
    fn context_scales_match_pytorch() {
        check_case("ctx", &[1, 2, 3, 5, 8, 16]);
    }

    #[test]
    fn future_scales_below_latent_match_pytorch() {
        check_case("fut", &[1, 2, 3, 4]);
    }

    #[test]
    fn paper_context_scales_match_pytorch() {
        check_case("paper", &[1, 2, 3, 4, 5, 6, 8, 10, 13, 16]);
    }

    #[test]
    fn tiny_context_scales_match_pytorch() {
        check_case("tiny", &[1, 2, 4, 8, 16]);
    }

    /// At 10 scales `si/9` for si = 2, 4, 7 lies exactly halfway between two ticks in exact
    /// arithmetic; only the float64 bits of numpy's ticks break the tie, and VAR's checkpoints
    /// were trained with the result.
    #[test]
    fn phi_ties_at_ten_scales_break_as_numpy_does() {
        let picks: Vec<usize> = (0..10).map(|si| phi_index(si, 10, 4)).collect();
        assert_eq!(picks, vec![0, 0, 1, 1, 1, 2, 2, 3, 3, 3]);
        let picks: Vec<usize> = (0..5).map(|si| phi_index(si, 5, 4)).collect();
        assert_eq!(picks, vec![0, 1, 2, 2, 3]);
    }

    #[test]
    fn phi_index_matches_numpy_for_every_scale_count() {
        let fx = Fixtures::load();
        for sn in 2..=16 {
            let want = crate::testing::ints(&fx.int::<1>(&format!("quant.phi_index_{sn}")));
            let got: Vec<i64> = (0..sn).map(|si| phi_index(si, sn, 4) as i64).collect();
            assert_eq!(got, want, "{sn} scales");
        }
    }

    #[test]
    fn linspace_sets_the_last_value_to_stop() {
        assert_eq!(linspace(0.0, 1.0, 1), vec![0.0]);
        let t = linspace(1.0 / 12.0, 11.0 / 12.0, 4);
        assert_eq!(t[3], 11.0 / 12.0);
        // numpy's 0x1.71c71c71c71c6p-2; `start + (1 − 2·start)·i/(num − 1)` rounds one ulp higher.
        assert_eq!(t[1].to_bits(), 0x3FD71C71C71C71C6);
    }

    #[test]
    fn nearest_code_picks_hand_computed_rows() {
        let device = Device::flex();
        let codebook = Tensor::<2>::from_data([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]], &device);
        let z = Tensor::<2>::from_data([[0.9, 0.2], [0.1, 1.2], [-0.1, -0.1]], &device);
        let idx = crate::testing::ints(&nearest_code(z, codebook));
        assert_eq!(idx, vec![1, 2, 0]);
    }
}
