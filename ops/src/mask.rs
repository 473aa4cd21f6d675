//! The block-wise causal attention mask of SAMPO's training sequence (paper §3.2).
//!
//! Every token has a level: context and motion-prompt tokens −1, the tokens of future frame
//! `t` (from 0) at scale `s` (from 0) `t·K + s`. A query may attend to a key iff
//! `level(q) ≥ level(k)`: bidirectional inside a scale, causal across scales and frames.
//! For one context token and one future frame of scales `[1, 2]` the levels are
//! `[-1, 0, 1, 1, 1, 1]` and the mask (`true` = blocked, burn's `attention` convention) is
//!
//! ```text
//!        k: ctx s0 s1 s1 s1 s1
//! q ctx     .   X  X  X  X  X
//! q s0      .   .  X  X  X  X
//! q s1      .   .  .  .  .  .   (×4 rows)
//! ```

use burn::prelude::*;

/// Levels of a training sequence: `prefix` context/prompt tokens, then `future_frames`
/// frames whose scale `s` holds `scales[s]²` tokens.
pub fn token_levels(prefix: usize, scales: &[usize], future_frames: usize) -> Vec<i64> {
    let k = scales.len() as i64;
    let mut levels = vec![-1; prefix];
    for t in 0..future_frames as i64 {
        for (s, &pn) in scales.iter().enumerate() {
            levels.extend(std::iter::repeat_n(t * k + s as i64, pn * pn));
        }
    }
    levels
}

/// `[L, L]` mask, `true` where query `i` must not attend to key `j` (`level[i] < level[j]`).
pub fn block_causal_mask(levels: &[i64], device: &Device) -> Tensor<2, Bool> {
    let n = levels.len();
    let lv = Tensor::<1, Int>::from_data(TensorData::new(levels.to_vec(), [n]), device);
    let q = lv.clone().reshape([n, 1]).expand([n, n]);
    let k = lv.reshape([1, n]).expand([n, n]);
    q.lower(k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_and_mask_match_the_printed_example() {
        let levels = token_levels(1, &[1, 2], 1);
        assert_eq!(levels, vec![-1, 0, 1, 1, 1, 1]);
        let mask = block_causal_mask(&levels, &Device::flex());
        let got: Vec<bool> = mask.to_data().try_to_vec().unwrap();
        let x = true;
        let o = false;
        #[rustfmt::skip]
        let want = vec![
            o, x, x, x, x, x,
            o, o, x, x, x, x,
            o, o, o, o, o, o,
            o, o, o, o, o, o,
            o, o, o, o, o, o,
            o, o, o, o, o, o,
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn second_frame_sees_first_but_not_back() {
        // Two frames of scales [1, 2] (K = 2): frame 1's levels are 2 and 3.
        let levels = token_levels(2, &[1, 2], 2);
        assert_eq!(levels, vec![-1, -1, 0, 1, 1, 1, 1, 2, 3, 3, 3, 3]);
        let mask: Vec<bool> = block_causal_mask(&levels, &Device::flex()).to_data().try_to_vec().unwrap();
        let n = levels.len();
        for i in 0..n {
            for j in 0..n {
                assert_eq!(mask[i * n + j], levels[i] < levels[j], "q {i} k {j}");
            }
        }
        assert!(!mask[7 * n + 6], "frame 1's start token sees frame 0's last scale");
        assert!(mask[6 * n + 7], "frame 0 never sees frame 1");
    }
}
