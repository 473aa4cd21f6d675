//! Multi-head scaled dot-product attention: the single entry point the model calls, so a
//! fused kernel (torch SDPA on LibTorch) can replace the unfused path in one place.

use burn::prelude::*;
use burn::tensor::module::{attention, attention_fallback};
use burn::tensor::ops::AttentionModuleOptions;

/// `softmax(q·kᵀ/√d + mask)·v` per head: torch's fused attention on the LibTorch backend
/// (feature `tch`), burn's attention on any other.
///
/// # Shapes
/// `q: [batch, heads, len_q, d]`, `k, v: [batch, heads, len_k, d]`,
/// `blocked: [1 or batch, len_q, len_k]` (`true` = may not attend; one mask for the whole
/// batch or one per sample) → `[batch, heads, len_q, d]`
pub fn scaled_dot_product(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, blocked: Option<Tensor<3, Bool>>) -> Tensor<4> {
    #[cfg(feature = "tch")]
    if let Some(out) = crate::torch::attention(&q, &k, &v, blocked.as_ref()) {
        return out;
    }
    let mask = blocked.map(|m| head_mask(m, &q, &k));
    attention(q, k, v, mask, None, AttentionModuleOptions::default())
}

/// burn's composed attention (matmul → mask → softmax → matmul), the reference the fused
/// kernels are tested against.
pub fn reference(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, blocked: Option<Tensor<3, Bool>>) -> Tensor<4> {
    let mask = blocked.map(|m| head_mask(m, &q, &k));
    attention_fallback(q, k, v, mask, None, AttentionModuleOptions::default())
}

/// `[1 or batch, len_q, len_k]` → `[batch, heads, len_q, len_k]`.
fn head_mask(blocked: Tensor<3, Bool>, q: &Tensor<4>, k: &Tensor<4>) -> Tensor<4, Bool> {
    let [b, h, lq, _] = q.dims();
    let lk = k.dims()[2];
    let mb = blocked.dims()[0];
    blocked.reshape([mb, 1, lq, lk]).expand([b, h, lq, lk])
}

/// Splits `[batch, len, heads·d]` into `[batch, heads, len, d]`.
pub fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [b, l, w] = x.dims();
    x.reshape([b, l, heads, w / heads]).swap_dims(1, 2)
}

/// Merges `[batch, heads, len, d]` into `[batch, len, heads·d]`.
pub fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, l, d] = x.dims();
    x.swap_dims(1, 2).reshape([b, l, h * d])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_keys_get_no_weight() {
        let device = Device::flex();
        // One head, two keys with values 1 and 5; query 0 may see key 0 only.
        let q = Tensor::<4>::from_data([[[[1.0f32], [1.0]]]], &device);
        let k = Tensor::<4>::from_data([[[[0.0f32], [0.0]]]], &device);
        let v = Tensor::<4>::from_data([[[[1.0f32], [5.0]]]], &device);
        let blocked = Tensor::<3, Bool>::from_data([[[false, true], [false, false]]], &device);
        let out: Vec<f32> = scaled_dot_product(q, k, v, Some(blocked)).to_data().try_to_vec().unwrap();
        // Equal scores: query 0 → 1, query 1 → mean(1, 5) = 3.
        assert!((out[0] - 1.0).abs() < 1e-6 && (out[1] - 3.0).abs() < 1e-6, "{out:?}");
    }
}
