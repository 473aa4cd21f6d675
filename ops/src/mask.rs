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
pub(crate) fn block_causal_mask(levels: &[i64], device: &Device) -> Tensor<2, Bool> {
    let n = levels.len();
    // As floats (levels are small integers, exact in f32): the upload then queues behind the
    // GPU's work instead of waiting for it (`device::upload`).
    let levels: Vec<f32> = levels.iter().map(|&l| l as f32).collect();
    let lv = crate::device::upload(&levels, [n], device);
    let q = lv.clone().reshape([n, 1]).expand([n, n]);
    let k = lv.reshape([1, n]).expand([n, n]);
    q.lower(k)
}

/// The attention mask of a training sequence and the query chunks attention is cut into.
///
/// The block-causal mask is block-lower-triangular over levels, so queries cut at a level
/// boundary `end` see no key at or after it: a chunk of queries `start..end` needs only the
/// keys `..end`, and the tiles right of its corner are never computed. Where the corner blocks
/// nothing (a chunk of one level, such as the context) the chunk needs no mask at all. For the
/// example above (`[-1, 0, 1, 1, 1, 1]`) cut at 1 and 2:
///
/// ```text
///        k: ctx s0 s1 s1 s1 s1
/// q ctx     .                      chunk 0..1: keys ..1, one level, no mask
/// q s0      .   .                  chunk 1..2: keys ..2, one level, no mask
/// q s1      .   .  .  .  .  .      chunk 2..6: keys ..6, one level, no mask (×4 rows)
/// ```
#[derive(Debug, Clone)]
pub struct SequenceMask {
    /// `[1 or batch, L, L]`, `true` where a query may not attend to a key.
    pub blocked: Tensor<3, Bool>,
    /// The query chunks, in order, covering the sequence.
    pub chunks: Vec<QueryChunk>,
}

/// Queries `start..end` of a sequence, none of which attends to a key at or after `end`.
#[derive(Debug, Clone)]
pub struct QueryChunk {
    /// First query.
    pub start: usize,
    /// One past the last query, and the number of keys the chunk attends over.
    pub end: usize,
    /// `blocked[.., start..end, ..end]`, or `None` where that corner blocks nothing.
    pub blocked: Option<Tensor<3, Bool>>,
    /// `blocked` negated (`true` = may attend), the convention of torch's fused attention:
    /// made once with the mask, where each attention layer would negate it again.
    pub allowed: Option<Tensor<3, Bool>>,
}

impl QueryChunk {
    fn new(start: usize, end: usize, blocked: Option<Tensor<3, Bool>>) -> Self {
        let allowed = blocked.clone().map(Tensor::bool_not);
        QueryChunk { start, end, blocked, allowed }
    }
}

impl SequenceMask {
    /// The block-causal mask of `levels` (non-decreasing), its queries cut at `cuts`, each a
    /// level boundary (`levels[cut − 1] < levels[cut]`).
    pub fn block_causal(levels: &[i64], cuts: &[usize], device: &Device) -> Self {
        assert!(levels.windows(2).all(|w| w[0] <= w[1]), "levels of a training sequence do not decrease");
        assert!(cuts.windows(2).all(|w| w[0] < w[1]), "query chunk cuts must increase: {cuts:?}");
        let n = levels.len();
        let blocked = block_causal_mask(levels, device).reshape([1, n, n]);
        let bounds: Vec<usize> = std::iter::once(0).chain(cuts.iter().copied().filter(|&c| c > 0 && c < n)).chain([n]).collect();
        let chunks = bounds
            .windows(2)
            .map(|w| {
                let (start, end) = (w[0], w[1]);
                assert!(end == n || levels[end - 1] < levels[end], "query chunk cut at {end} inside a level");
                let one_level = levels[start] == levels[end - 1];
                QueryChunk::new(start, end, (!one_level).then(|| corner(&blocked, start, end)))
            })
            .collect();
        SequenceMask { blocked, chunks }
    }

    /// The mask with the keys `hidden` also blocked for every query of the samples where
    /// `keep` is false (a withheld motion prompt's slot).
    pub fn hide_keys(self, hidden: std::ops::Range<usize>, keep: &[bool]) -> Self {
        if hidden.is_empty() || keep.iter().all(|&k| k) {
            return self;
        }
        let [_, l, _] = self.blocked.dims();
        let b = keep.len();
        let device = self.blocked.device();
        let slot = &hidden;
        // 1 where hidden, uploaded as floats and compared on the device (see `block_causal_mask`).
        let hide: Vec<f32> = keep.iter().flat_map(|&k| (0..l).map(move |j| if !k && slot.contains(&j) { 1.0 } else { 0.0 })).collect();
        let hide = crate::device::upload(&hide, [b * l], &device).greater_elem(0.5).reshape([b, 1, l]).expand([b, l, l]);
        let blocked = self.blocked.expand([b, l, l]).bool_or(hide);
        let chunks = self
            .chunks
            .into_iter()
            .map(|c| {
                let untouched = c.blocked.is_none() && hidden.start >= c.end;
                QueryChunk::new(c.start, c.end, if untouched { None } else { Some(corner(&blocked, c.start, c.end)) })
            })
            .collect();
        SequenceMask { blocked, chunks }
    }
}

fn corner(blocked: &Tensor<3, Bool>, start: usize, end: usize) -> Tensor<3, Bool> {
    let b = blocked.dims()[0];
    blocked.clone().slice([0..b, start..end, 0..end])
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

    #[test]
    fn chunks_skip_only_blocked_keys() {
        // Context of 2, then two frames of scales [1, 2]: levels -1 -1 0 1 1 1 1 2 3 3 3 3.
        let levels = token_levels(2, &[1, 2], 2);
        let device = Device::flex();
        let mask = SequenceMask::block_causal(&levels, &[2, 7], &device);
        let spans: Vec<(usize, usize, bool)> = mask.chunks.iter().map(|c| (c.start, c.end, c.blocked.is_some())).collect();
        assert_eq!(spans, vec![(0, 2, false), (2, 7, true), (7, 12, true)], "the context is one level: no mask");
        let full: Vec<bool> = mask.blocked.to_data().try_to_vec().unwrap();
        let n = levels.len();
        for c in &mask.chunks {
            // Every key at or after the chunk's end is blocked for its queries ...
            for i in c.start..c.end {
                assert!((c.end..n).all(|j| full[i * n + j]), "query {i}");
            }
            // ... and its corner is the full mask's.
            if let Some(corner) = &c.blocked {
                let got: Vec<bool> = corner.to_data().try_to_vec().unwrap();
                let full = &full;
                let want: Vec<bool> = (c.start..c.end).flat_map(|i| (0..c.end).map(move |j| full[i * n + j])).collect();
                assert_eq!(got, want);
            }
        }
    }

    #[test]
    #[should_panic(expected = "inside a level")]
    fn a_cut_inside_a_level_is_refused() {
        SequenceMask::block_causal(&token_levels(1, &[1, 2], 1), &[3], &Device::flex());
    }

    #[test]
    fn hidden_keys_mask_the_chunks_that_see_them() {
        let levels = token_levels(3, &[1, 2], 1);
        let mask = SequenceMask::block_causal(&levels, &[3], &Device::flex()).hide_keys(1..2, &[true, false]);
        assert_eq!(mask.blocked.dims(), [2, 8, 8]);
        let context = mask.chunks[0].blocked.as_ref().expect("key 1 is hidden from sample 1");
        let got: Vec<bool> = context.to_data().try_to_vec().unwrap();
        // Sample 0 sees the whole context, sample 1 all of it but key 1.
        let want: Vec<bool> = (0..2).flat_map(|s| (0..3).flat_map(move |_| (0..3).map(move |j| s == 1 && j == 1))).collect();
        assert_eq!(got, want);
    }
}
