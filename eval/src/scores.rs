//! One predictor's scores on the test videos, and their summary as a reviewer reads it.
//!
//! Every predictor — the model with its `N` samples per video, copy-last and the tokenizer's
//! reconstruction with one each — is kept in the same [`PredictorScores`] and summarised by the
//! same [`PredictorScores::summarise`] against the same resampled test sets, so no row is
//! measured differently from another:
//! - PSNR, SSIM, LPIPS (and reward MSE) three ways: the **first sample** of each video, the
//!   **mean over samples**, and the **best of `N`** per metric (the paper's protocol); each a
//!   mean over videos with a bootstrap 90 % interval. With one sample the three agree.
//! - FVD of **one sample per test video** (the first) against the real videos, for every
//!   predictor: equal counts of fake and real videos; and, for `N > 1`, the paper's FVD over
//!   **all samples**.

use serde::Serialize;

use crate::bootstrap::{Estimate, Resamples, RESAMPLES};
use crate::frechet::feature_distance;
use crate::i3d;

/// Scores of every sample of every test video: `[video][sample]`.
pub type PerSample = Vec<Vec<f64>>;

/// Which way a metric improves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Better {
    /// PSNR, SSIM.
    Higher,
    /// LPIPS, reward MSE.
    Lower,
}

/// One predictor's per-sample scores (each sample's score is its mean over predicted frames).
#[derive(Debug, Clone, Default)]
pub struct PredictorScores {
    /// PSNR (dB).
    pub psnr: PerSample,
    /// PSNR (dB) of each video's first sample at each predicted frame: `[video][offset − 1]`.
    pub first_sample_psnr_by_offset: PerSample,
    /// SSIM.
    pub ssim: PerSample,
    /// SSIM of each video's first sample at each predicted frame: `[video][offset − 1]`.
    pub first_sample_ssim_by_offset: PerSample,
    /// LPIPS, when its network is loaded.
    pub lpips: Option<PerSample>,
    /// MSE of the predicted rewards against the episode's, when the predictor has a reward
    /// head and the test data has rewards.
    pub reward_mse: Option<PerSample>,
    /// I3D features of each sample's video (context + prediction), `[video][sample · 400]`,
    /// when I3D is loaded.
    pub features: Option<PerSample>,
}

/// A per-sample metric reduced to one score per video three ways, each a mean over videos.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reductions {
    /// Each video's first sample.
    pub first_sample: Estimate,
    /// Each video's mean over its samples.
    pub mean_over_samples: Estimate,
    /// Each video's best sample for this metric (the paper's best-of-`N`).
    pub best_of_n: Estimate,
}

/// FVD of a predictor's videos against the real ones.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FvdScores {
    /// The first sample of each test video: as many fake videos as real ones.
    pub single_sample: Estimate,
    /// Every sample of every test video (the paper's count), when there are several.
    pub all_samples: Option<Estimate>,
}

/// What a report says of one predictor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Samples per video.
    pub samples_per_video: usize,
    /// PSNR (dB).
    pub psnr: Reductions,
    /// The first sample's PSNR (dB) at each offset 1…horizon after the last observed frame,
    /// a mean over videos: where a rollout falls behind copy-last, frame by frame.
    pub first_sample_psnr_by_offset: Vec<f64>,
    /// SSIM.
    pub ssim: Reductions,
    /// The first sample's SSIM at each offset, as `first_sample_psnr_by_offset`.
    pub first_sample_ssim_by_offset: Vec<f64>,
    /// LPIPS.
    pub lpips: Option<Reductions>,
    /// Reward MSE.
    pub reward_mse: Option<Reductions>,
    /// FVD.
    pub fvd: Option<FvdScores>,
}

/// `per_video` reduced three ways.
pub fn reduce(scores: &PerSample, better: Better, r: &Resamples) -> Reductions {
    let best = |s: &Vec<f64>| match better {
        Better::Higher => s.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        Better::Lower => s.iter().copied().fold(f64::INFINITY, f64::min),
    };
    let per_video = |f: &dyn Fn(&Vec<f64>) -> f64| scores.iter().map(f).collect::<Vec<f64>>();
    Reductions {
        first_sample: r.mean(&per_video(&|s| s[0])),
        mean_over_samples: r.mean(&per_video(&|s| s.iter().sum::<f64>() / s.len() as f64)),
        best_of_n: r.mean(&per_video(&best)),
    }
}

/// `[video][offset]` → the mean over videos at each offset.
fn mean_by_offset(per_video: &PerSample) -> Vec<f64> {
    let offsets = per_video.first().map_or(0, Vec::len);
    (0..offsets).map(|t| per_video.iter().map(|v| v[t]).sum::<f64>() / per_video.len() as f64).collect()
}

/// FVD of the fake videos `fake[v]` (each `k · dim` features, of which the first `take` rows
/// are used) against the real videos `real[v]` (`dim` each), with its interval over the
/// resampled test sets (a resampled video brings its fake and real rows together).
pub fn fvd(fake: &PerSample, real: &PerSample, take: usize, dim: usize, r: &Resamples) -> Estimate {
    let gather = |rows: &PerSample, per: usize, set: &[usize]| -> Vec<f64> { set.iter().flat_map(|&v| rows[v][..per * dim].iter().copied()).collect() };
    r.estimate(real.len(), |set| feature_distance(&gather(fake, take, set), &gather(real, 1, set), dim))
}

impl PredictorScores {
    /// Samples per video.
    pub fn samples(&self) -> usize {
        self.psnr.first().map_or(0, Vec::len)
    }

    /// The summary of these scores, against `real_features` (`[video][400]`) for FVD.
    pub fn summarise(&self, real_features: Option<&PerSample>, r: &Resamples) -> Summary {
        let n = self.samples();
        // Past 400 fake rows (the paper's 256 videos × 100 samples) a resampled FVD takes the
        // covariance route, two 400² eigendecompositions and a rows × 400² product each: its
        // interval comes from a tenth of the resampled sets.
        let all_samples_r = if n * real_features.map_or(0, Vec::len) >= i3d::FEATURES { r.first(RESAMPLES / 10) } else { r.clone() };
        let fvd = self.features.as_ref().zip(real_features).map(|(fake, real)| FvdScores {
            single_sample: fvd(fake, real, 1, i3d::FEATURES, r),
            all_samples: (n > 1).then(|| fvd(fake, real, n, i3d::FEATURES, &all_samples_r)),
        });
        Summary {
            samples_per_video: n,
            psnr: reduce(&self.psnr, Better::Higher, r),
            first_sample_psnr_by_offset: mean_by_offset(&self.first_sample_psnr_by_offset),
            ssim: reduce(&self.ssim, Better::Higher, r),
            first_sample_ssim_by_offset: mean_by_offset(&self.first_sample_ssim_by_offset),
            lpips: self.lpips.as_ref().map(|s| reduce(s, Better::Lower, r)),
            reward_mse: self.reward_mse.as_ref().map(|s| reduce(s, Better::Lower, r)),
            fvd,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// By hand: two videos, three samples each.
    #[test]
    fn three_reductions_of_psnr_and_lpips() {
        let scores = vec![vec![20.0, 26.0, 23.0], vec![18.0, 17.0, 22.0]];
        let r = Resamples::draw(2, 50, 0);
        let psnr = reduce(&scores, Better::Higher, &r);
        assert_eq!(psnr.first_sample.value, 19.0);
        assert_eq!(psnr.mean_over_samples.value, (23.0 + 19.0) / 2.0);
        assert_eq!(psnr.best_of_n.value, 24.0);
        assert_eq!(reduce(&scores, Better::Lower, &r).best_of_n.value, 18.5);
        // One sample: the three reductions are the same score.
        let single = reduce(&vec![vec![20.0], vec![18.0]], Better::Higher, &r);
        assert_eq!((single.first_sample, single.mean_over_samples), (single.best_of_n, single.best_of_n));
    }

    /// By hand: two videos, three offsets.
    #[test]
    fn psnr_by_offset_is_the_mean_over_videos_at_each_offset() {
        assert_eq!(mean_by_offset(&vec![vec![30.0, 24.0, 20.0], vec![26.0, 22.0, 15.0]]), vec![28.0, 23.0, 17.5]);
        assert!(mean_by_offset(&vec![]).is_empty());
    }

    /// Fake videos equal to the real ones: FVD 0 on the test set and on every resampled one.
    #[test]
    fn fvd_of_the_truth_itself_is_zero() {
        let dim = i3d::FEATURES;
        let real: PerSample = (0..24).map(|v| (0..dim).map(|j| ((v * 31 + j * 7) % 13) as f64 / 13.0).collect()).collect();
        let r = Resamples::draw(24, RESAMPLES / 10, 1);
        let single = fvd(&real, &real, 1, dim, &r);
        assert!(single.value.abs() < 1e-9 && single.ci90.iter().all(|x| x.abs() < 1e-9), "{single:?}");
    }

    /// Fake videos offset from the real ones by a constant: FVD = ‖offset‖² exactly (same
    /// covariance); the interval is a point around it, and contains it.
    #[test]
    fn fvd_of_a_shifted_set_is_the_squared_shift() {
        let dim = i3d::FEATURES;
        let real: PerSample = (0..24).map(|v| (0..dim).map(|j| ((v * 17 + j * 5) % 11) as f64 / 11.0).collect()).collect();
        let fake: PerSample = real.iter().map(|f| f.iter().map(|x| x + 0.1).collect()).collect();
        let e = fvd(&fake, &real, 1, dim, &Resamples::draw(24, RESAMPLES / 10, 2));
        let want = 0.01 * dim as f64;
        assert!((e.value - want).abs() < 1e-6, "{e:?} vs {want}");
        assert!(e.ci90[0] <= e.value + 1e-6 && e.value - 1e-6 <= e.ci90[1], "{e:?}");
    }

    /// Noisy fake videos: the interval over resampled test sets contains the point estimate
    /// (a resampled set repeats videos, which alone raises FVD: the raw percentiles of the
    /// resampled FVDs lie wholly above the estimate here).
    #[test]
    fn fvd_interval_contains_the_estimate() {
        use rand::{Rng, SeedableRng};
        let dim = 16;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut row = |shift: f64| (0..dim).map(|_| rng.random::<f64>() + shift).collect::<Vec<f64>>();
        let real: PerSample = (0..60).map(|_| row(0.0)).collect();
        let fake: PerSample = (0..60).map(|_| row(0.3)).collect();
        let e = fvd(&fake, &real, 1, dim, &Resamples::draw(60, RESAMPLES, 3));
        assert!(e.ci90[0] < e.value && e.value < e.ci90[1], "{e:?}");
        assert!(e.ci90[0] > 0.0, "a 0.3 shift in 16 features is told from noise: {e:?}");
    }
}
