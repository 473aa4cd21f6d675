//! The scale-weighted cross-entropy over future frames (paper eq. 6 and App. A.2).

use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use sampo_config::Scales;

/// `λ_l = K · L_l² / Σ_k L_k²` (App. A.2); the weights sum to `K`.
pub fn scale_weights(scales: &Scales) -> Vec<f64> {
    let (k, total) = (scales.len() as f64, scales.tokens() as f64);
    scales.iter().map(|&p| k * (p * p) as f64 / total).collect()
}

/// `−log softmax(logits)[target]` per token, `[batch, len, vocab]` → `[batch, len]`, the
/// softmax in f32 whatever the logits' precision: a node of its own on the LibTorch backend
/// (feature `tch`, see `torch::loss`), burn's log-softmax elsewhere.
pub fn token_nll(logits: Tensor<3>, targets: Tensor<2, Int>) -> Tensor<2> {
    #[cfg(feature = "tch")]
    if let Some(nll) = crate::torch::token_nll(&logits, &targets) {
        return nll;
    }
    token_nll_reference(logits.cast(burn::tensor::FloatDType::F32), targets)
}

/// burn's composed `token_nll` (log-softmax, then gather), the reference the LibTorch node is
/// tested against.
pub fn token_nll_reference(logits: Tensor<3>, targets: Tensor<2, Int>) -> Tensor<2> {
    let [b, len, _] = logits.dims();
    log_softmax(logits, 2).gather(2, targets.reshape([b, len, 1])).neg().reshape([b, len])
}

/// Total loss and the mean cross-entropy of each scale.
#[derive(Debug, Clone)]
pub struct ScaleLoss {
    /// `Σ_l λ_l · CE_l`.
    pub total: Tensor<1>,
    /// `CE_l`: mean over batch, frames and the scale's tokens.
    pub per_scale: Vec<Tensor<1>>,
}

/// `Σ_l λ_l · mean CE over the tokens of scale l`, over every future frame.
///
/// # Shapes
/// `logits: [batch, frames·N, V]`, `targets: [batch, frames·N]` with `N = Σ pn²`, each frame's
/// tokens ordered scale by scale.
pub fn scale_weighted_cross_entropy(logits: Tensor<3>, targets: Tensor<2, Int>, scales: &Scales, weights: &[f64]) -> ScaleLoss {
    let [b, len, _] = logits.dims();
    let n = scales.tokens();
    assert_eq!(len % n, 0, "sequence of {len} tokens is not a whole number of frames of {n}");
    assert_eq!(weights.len(), scales.len(), "one weight per scale");
    let frames = len / n;
    let nll = token_nll(logits, targets).reshape([b, frames, n]);
    let mut start = 0;
    let mut per_scale = Vec::with_capacity(scales.len());
    let mut total: Option<Tensor<1>> = None;
    for (&pn, &lambda) in scales.iter().zip(weights) {
        let ce = nll.clone().slice([0..b, 0..frames, start..start + pn * pn]).mean();
        start += pn * pn;
        let term = ce.clone().mul_scalar(lambda);
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
        per_scale.push(ce);
    }
    ScaleLoss { total: total.expect("at least one scale"), per_scale }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, Fixtures};

    #[test]
    fn weights_by_hand() {
        // Scales [1, 2, 3]: token counts 1, 4, 9 of 14; K = 3.
        let w = scale_weights(&Scales(vec![1, 2, 3]));
        let want = [3.0 / 14.0, 12.0 / 14.0, 27.0 / 14.0];
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{w:?}");
        }
        assert!((w.iter().sum::<f64>() - 3.0).abs() < 1e-12);
    }

    #[test]
    fn weighted_ce_matches_pytorch() {
        let fx = Fixtures::load();
        let scales = Scales(vec![1, 2, 3]);
        let out = scale_weighted_cross_entropy(fx.float::<3>("ce.logits"), fx.int::<2>("ce.targets"), &scales, &scale_weights(&scales));
        assert_close("total", out.total, fx.float::<1>("ce.total"), 1e-5);
        let per = Tensor::cat(out.per_scale, 0);
        assert_close("per scale", per, fx.float::<1>("ce.per_scale"), 1e-5);
    }
}
