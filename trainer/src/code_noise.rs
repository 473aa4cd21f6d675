//! The future codes a tokenizer's decoder is given in place of its own while it trains
//! (`train.future_code_noise`): a transformer's rollout hands the decoder wrong codes, so the
//! decoder learns from wrong codes too.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use sampo_data::loader::ClipBatch;

/// The share of codes to replace and the code layout they are drawn over.
#[derive(Debug, Clone)]
pub struct CodeNoise {
    /// Share of the future codes replaced, each independently.
    pub share: f64,
    /// The future branch's scales (side lengths, small to large).
    pub scales: Vec<usize>,
    /// Codes to draw from, uniformly.
    pub codebook_size: usize,
}

impl CodeNoise {
    /// Per scale, `[batch·Tf, pn²]`: the code a future position's decoder input takes, or
    /// `-1` for its own. Each clip's draws come from a stream seeded by a hash of its frames,
    /// so they depend on the clip alone: not on the rank that reads it, the micro-batch it
    /// lands in, or whether the run was resumed.
    pub fn draw(&self, batch: &ClipBatch, context: usize, device: &Device) -> Vec<Tensor<2, Int>> {
        let tf = batch.frames_per_clip - context;
        let clip_len = batch.frames.len() / batch.batch.max(1);
        let mut per_scale: Vec<Vec<f32>> = self.scales.iter().map(|pn| Vec::with_capacity(batch.batch * tf * pn * pn)).collect();
        for clip in batch.frames.chunks(clip_len.max(1)) {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(frames_hash(clip));
            for _ in 0..tf {
                for (codes, &pn) in per_scale.iter_mut().zip(&self.scales) {
                    codes.extend((0..pn * pn).map(|_| self.draw_one(&mut rng)));
                }
            }
        }
        // Uploaded as floats (exact below 2^24) and cast on the device, as `sampo_ops::device::upload` wants.
        per_scale.iter().zip(&self.scales).map(|(codes, &pn)| sampo_ops::device::upload(codes, [batch.batch * tf, pn * pn], device).int()).collect()
    }

    fn draw_one(&self, rng: &mut impl Rng) -> f32 {
        // Both draws every time, so a clip's stream does not depend on which codes were replaced.
        let (replace, code) = (rng.random::<f64>() < self.share, rng.random_range(0..self.codebook_size));
        if replace {
            code as f32
        } else {
            -1.0
        }
    }
}

/// FNV-1a over the bits of a clip's pixels.
fn frames_hash(frames: &[f32]) -> u64 {
    frames.iter().fold(0xcbf2_9ce4_8422_2325, |h, v| (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(clips: &[[f32; 2]]) -> ClipBatch {
        // Two 1-pixel frames per clip (context 1, one future frame): 2 × 3 values each.
        let frames = clips.iter().flat_map(|c| [c[0]; 3].into_iter().chain([c[1]; 3])).collect();
        ClipBatch { batch: clips.len(), frames_per_clip: 2, size: 1, action_dim: 1, frames, actions: vec![0.0; clips.len() * 2], rewards: None, prompts: None }
    }

    fn codes(noise: &CodeNoise, b: &ClipBatch) -> Vec<Vec<i64>> {
        noise.draw(b, 1, &Device::default()).into_iter().map(|t| t.into_data().convert::<i64>().try_into_vec::<i64>().unwrap()).collect()
    }

    #[test]
    fn a_clip_draws_the_same_codes_in_any_batch() {
        let noise = CodeNoise { share: 0.5, scales: vec![1, 2, 3], codebook_size: 7 };
        let (a, b) = ([0.25, -0.5], [0.75, 0.1]);
        let together = codes(&noise, &batch(&[a, b]));
        let (alone_b, swapped) = (codes(&noise, &batch(&[b])), codes(&noise, &batch(&[b, a])));
        for (si, pn) in [1, 2, 3].into_iter().enumerate() {
            let n = pn * pn;
            assert_eq!(together[si][n..], alone_b[si][..], "scale {si}");
            assert_eq!(together[si][..n], swapped[si][n..], "scale {si}");
        }
    }

    #[test]
    fn the_replaced_share_is_the_share_asked_for() {
        let noise = CodeNoise { share: 0.3, scales: vec![16], codebook_size: 5 };
        let clips: Vec<[f32; 2]> = (0..200).map(|i| [i as f32, 0.0]).collect();
        let drawn = codes(&noise, &batch(&clips)).concat();
        let replaced = drawn.iter().filter(|&&c| c >= 0).count() as f64 / drawn.len() as f64;
        // 51 200 draws: the standard error of the share is 0.002.
        assert!((replaced - 0.3).abs() < 0.01, "{replaced}");
        assert!(drawn.iter().all(|&c| (-1..5).contains(&c)));
        let off = CodeNoise { share: 0.0, ..noise };
        assert!(codes(&off, &batch(&clips)).concat().iter().all(|&c| c == -1));
    }
}
