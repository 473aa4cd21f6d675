//! The video-prediction protocol (iVideoGPT's, as the paper uses it): `N` sampled rollouts per
//! test video from its first `C` frames and the actions, scored on the `H` predicted frames;
//! PSNR, SSIM and LPIPS best-of-`N` per metric (each sample's score is its mean over frames),
//! FVD over every sample against the ground-truth videos.
//!
//! Beside the model, on the same videos, frames and metrics, two deterministic baselines: the
//! last observed frame repeated (what a world model must beat) and the tokenizer's
//! reconstruction of the true future (the ceiling a transformer over that tokenizer can reach).

use std::time::Instant;

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sampo_data::{Clip, ClipRef, MixtureIndex, Split};
use sampo_model::rollout::{rollout, Attention};
use sampo_model::tokenizer::AsymmetricTokenizer;
use sampo_model::transformer::SampoTransformer;
use sampo_ops::resize::bicubic_resize;
use sampo_ops::sample::SamplingConfig;
use serde::Serialize;

use crate::i3d::{self, I3d};
use crate::image::{psnr, ssim};
use crate::lpips::Lpips;

/// How to evaluate.
#[derive(Debug, Clone)]
pub struct Protocol {
    /// Samples per test video (100 in the paper).
    pub samples: usize,
    /// Observed frames.
    pub context: usize,
    /// Predicted frames.
    pub horizon: usize,
    /// Rollouts per batch.
    pub batch: usize,
    /// Code sampling.
    pub sampling: SamplingConfig,
    /// Seeds the sampling and the choice of the random sample shown.
    pub seed: u64,
    /// With or without the KV cache.
    pub attention: Attention,
}

/// The pretrained metric networks; `None` where their weights are missing.
pub struct MetricNets {
    /// LPIPS-alex.
    pub lpips: Option<Lpips>,
    /// I3D for FVD.
    pub i3d: Option<I3d>,
}

/// Scores of one test video.
#[derive(Debug, Clone, Serialize)]
pub struct VideoScores {
    /// Dataset folder.
    pub dataset: String,
    /// Test episode index.
    pub episode: usize,
    /// Best sample's PSNR (dB).
    pub psnr: f64,
    /// Best sample's SSIM.
    pub ssim: f64,
    /// Best sample's LPIPS (lowest), when the weights are there.
    pub lpips: Option<f64>,
    /// Index of the sample with the best PSNR.
    pub best_sample: usize,
}

/// A deterministic predictor's scores (one prediction per video, so no best-of-`N`): means
/// over videos of the per-video means over predicted frames, and FVD over its videos.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineScores {
    /// PSNR (dB).
    pub psnr: f64,
    /// SSIM.
    pub ssim: f64,
    /// LPIPS, when the weights are there.
    pub lpips: Option<f64>,
    /// FVD, when I3D is there.
    pub fvd: Option<f64>,
}

/// Frames kept for the picture: ground truth, the best sample, a random sample, copy-last.
pub struct Shown {
    /// `[T, 3, H, W]` in `[-1, 1]`, context included.
    pub truth: Vec<f32>,
    /// Context + the best (by PSNR) sample's frames.
    pub best: Vec<f32>,
    /// Context + a sample drawn at random.
    pub random: Vec<f32>,
    /// Context + the last observed frame repeated.
    pub copy_last: Vec<f32>,
}

/// What an evaluation found.
pub struct Outcome {
    /// Per video.
    pub videos: Vec<VideoScores>,
    /// FVD over all samples, when I3D is there.
    pub fvd: Option<f64>,
    /// The last observed frame repeated over the horizon.
    pub copy_last: BaselineScores,
    /// The tokenizer's reconstruction of the true future frames.
    pub tokenizer_ceiling: BaselineScores,
    /// Wall seconds of rollouts (tokenize, generate, decode) per video, all samples.
    pub rollout_s_per_video: f64,
    /// The first few videos' frames for the grid.
    pub shown: Vec<Shown>,
}

/// Videos whose frames go into the picture.
const SHOWN_VIDEOS: usize = 4;

/// Per-sample scores, accumulated while a video's samples come in.
struct Tally {
    psnr: Vec<f64>,
    ssim: Vec<f64>,
    lpips: Vec<f64>,
    best: Option<Vec<f32>>,
    random: Option<Vec<f32>>,
}

/// Runs the protocol on `videos` (each a clip of `context + horizon` frames).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    tok: &AsymmetricTokenizer,
    model: &SampoTransformer,
    nets: &MetricNets,
    index: &MixtureIndex,
    videos: &[ClipRef],
    image_size: usize,
    action_dim: usize,
    p: &Protocol,
    device: &Device,
) -> anyhow::Result<Outcome> {
    let t = p.context + p.horizon;
    let clips: Vec<Clip> = videos.iter().map(|r| index.load_clip(Split::Test, r, image_size, action_dim)).collect::<Result<_, _>>()?;
    let jobs: Vec<(usize, usize)> = (0..videos.len()).flat_map(|v| (0..p.samples).map(move |s| (v, s))).collect();
    let mut pick = ChaCha8Rng::seed_from_u64(p.seed ^ 0x5348_4f57);
    let shown_sample: Vec<usize> = (0..videos.len()).map(|_| pick.random_range(0..p.samples)).collect();
    let mut tallies: Vec<Tally> = (0..videos.len()).map(|_| Tally { psnr: vec![], ssim: vec![], lpips: vec![], best: None, random: None }).collect();
    let mut fake_features: Vec<f64> = Vec::new();
    let frame_len = 3 * image_size * image_size;
    let mut rollout_s = 0.0;
    let progress = indicatif::ProgressBar::new(jobs.len() as u64);
    progress.set_style(indicatif::ProgressStyle::with_template("eval {bar:30} {pos}/{len} rollouts, {eta} left").expect("template"));

    for (chunk_index, chunk) in jobs.chunks(p.batch).enumerate() {
        let b = chunk.len();
        let stack = |f: &dyn Fn(&Clip) -> Vec<f32>, shape: [usize; 5]| {
            Tensor::<5>::from_data(TensorData::new(chunk.iter().flat_map(|&(v, _)| f(&clips[v])).collect::<Vec<f32>>(), shape), device)
        };
        let context = stack(&|c| c.frames[..p.context * frame_len].to_vec(), [b, p.context, 3, image_size, image_size]);
        let actions = stack(&|c| c.leading_actions(p.context, t, action_dim).to_vec(), [b, p.horizon, action_dim, 1, 1])
            .reshape([b, p.horizon, action_dim]);
        // Motion prompts when every clip of the batch has one (the index makes them for a
        // prompted model; a single observed frame has none).
        let prompts: Option<Vec<f32>> = chunk.iter().map(|&(v, _)| clips[v].prompt.clone()).collect::<Option<Vec<_>>>().map(|p| p.concat());
        let prompt = prompts.map(|p| Tensor::<4>::from_data(TensorData::new(p, [b, 3, image_size, image_size]), device));
        let started = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed.wrapping_add(chunk_index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let out = rollout(tok, model, context, actions, prompt, &p.sampling, p.attention, &mut rng);
        let pred: Vec<f32> = out.frames.clamp(-1.0, 1.0).into_data().convert::<f32>().try_into_vec().expect("f32 frames");
        rollout_s += started.elapsed().as_secs_f64();

        let per_sample = p.horizon * frame_len;
        let rows: Vec<usize> = chunk.iter().map(|&(v, _)| v).collect();
        let scores = score_rows(nets, &rows, &clips, &pred, p, image_size, device);
        for (row, (&(v, s), score)) in chunk.iter().zip(scores).enumerate() {
            let sample = &pred[row * per_sample..(row + 1) * per_sample];
            let tally = &mut tallies[v];
            tally.psnr.push(score.psnr);
            tally.ssim.push(score.ssim);
            if let Some(l) = score.lpips {
                tally.lpips.push(l);
            }
            if v < SHOWN_VIDEOS {
                let full = with_context(&[v], &clips, sample, p, image_size);
                // Strictly better only: ties keep the earliest sample, as `best_sample` does.
                let score = tally.psnr[s];
                if tally.psnr[..s].iter().all(|&x| score > x) {
                    tally.best = Some(full.clone());
                }
                if shown_sample[v] == s {
                    tally.random = Some(full);
                }
            }
        }
        if let Some(net) = &nets.i3d {
            fake_features.extend(i3d_features(net, with_context(&rows, &clips, &pred, p, image_size), b, t, image_size, device));
        }
        progress.inc(b as u64);
    }
    progress.finish_and_clear();

    let real_features = nets.i3d.as_ref().map(|net| {
        let real: Vec<f32> = clips.iter().flat_map(|c| c.frames.iter().copied()).collect();
        i3d_features(net, real, clips.len(), t, image_size, device)
    });
    let fvd = real_features.as_ref().map(|real| crate::frechet::feature_distance(&fake_features, real, i3d::FEATURES));
    let baseline = |predict: &dyn Fn(&[usize]) -> Vec<f32>| score_baseline(nets, real_features.as_deref(), &clips, predict, p, image_size, device);
    let copy_last = baseline(&|rows| copy_last_frame(rows, &clips, p, image_size));
    let tokenizer_ceiling = baseline(&|rows| reconstruct_future(tok, rows, &clips, p, image_size, device));
    tracing::info!(
        "baselines: copy-last PSNR {:.2} SSIM {:.3}, tokenizer ceiling PSNR {:.2} SSIM {:.3}",
        copy_last.psnr,
        copy_last.ssim,
        tokenizer_ceiling.psnr,
        tokenizer_ceiling.ssim
    );
    let mut shown = Vec::new();
    let mut scores = Vec::with_capacity(videos.len());
    for (v, (tally, r)) in tallies.into_iter().zip(videos).enumerate() {
        let best_sample = (0..tally.psnr.len()).max_by(|&a, &b| tally.psnr[a].total_cmp(&tally.psnr[b]).then(b.cmp(&a))).expect("samples >= 1");
        scores.push(VideoScores {
            dataset: index.datasets[r.dataset].name.clone(),
            episode: r.episode,
            psnr: tally.psnr[best_sample],
            ssim: tally.ssim.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            lpips: (!tally.lpips.is_empty()).then(|| tally.lpips.iter().cloned().fold(f64::INFINITY, f64::min)),
            best_sample,
        });
        if let (Some(best), Some(random)) = (tally.best, tally.random) {
            let copy_last = with_context(&[v], &clips, &copy_last_frame(&[v], &clips, p, image_size), p, image_size);
            shown.push(Shown { truth: clips[v].frames[..t * frame_len].to_vec(), best, random, copy_last });
        }
    }
    let rollout_s_per_video = rollout_s / videos.len() as f64;
    Ok(Outcome { videos: scores, fvd, copy_last, tokenizer_ceiling, rollout_s_per_video, shown })
}

/// One prediction's scores: PSNR and SSIM as means over its frames, LPIPS likewise.
struct RowScore {
    psnr: f64,
    ssim: f64,
    lpips: Option<f64>,
}

/// Scores each row of `pred` (`[rows, horizon, 3, H, W]` in `[-1, 1]`) against the true
/// future frames of clip `rows[i]`.
fn score_rows(nets: &MetricNets, rows: &[usize], clips: &[Clip], pred: &[f32], p: &Protocol, size: usize, device: &Device) -> Vec<RowScore> {
    let frame_len = 3 * size * size;
    let per_row = p.horizon * frame_len;
    let lpips = score_lpips(nets, rows, clips, pred, p, size, device);
    let unit = |x: &[f32]| x.iter().map(|v| (v + 1.0) / 2.0).collect::<Vec<f32>>();
    rows.iter()
        .enumerate()
        .map(|(row, &v)| {
            let sample = unit(&pred[row * per_row..(row + 1) * per_row]);
            let truth = unit(&clips[v].frames[p.context * frame_len..(p.context + p.horizon) * frame_len]);
            let (mut sp, mut ss) = (0.0, 0.0);
            for (a, g) in sample.chunks(frame_len).zip(truth.chunks(frame_len)) {
                sp += psnr(a, g);
                ss += ssim(a, g, 3, size, size);
            }
            let h = p.horizon as f64;
            RowScore { psnr: sp / h, ssim: ss / h, lpips: lpips.as_ref().map(|l| l[row]) }
        })
        .collect()
}

/// Rows of predicted frames with each clip's observed frames in front: `[rows, T, 3, H, W]`.
fn with_context(rows: &[usize], clips: &[Clip], pred: &[f32], p: &Protocol, size: usize) -> Vec<f32> {
    let frame_len = 3 * size * size;
    let per_row = p.horizon * frame_len;
    rows.iter()
        .enumerate()
        .flat_map(|(row, &v)| [&clips[v].frames[..p.context * frame_len], &pred[row * per_row..(row + 1) * per_row]].concat())
        .collect()
}

/// Scores a deterministic predictor over every video, `p.batch` videos at a time.
fn score_baseline(
    nets: &MetricNets,
    real_features: Option<&[f64]>,
    clips: &[Clip],
    predict: &dyn Fn(&[usize]) -> Vec<f32>,
    p: &Protocol,
    size: usize,
    device: &Device,
) -> BaselineScores {
    let (mut psnr, mut ssim, mut lpips, mut features) = (0.0, 0.0, Some(0.0), Vec::new());
    let all: Vec<usize> = (0..clips.len()).collect();
    for rows in all.chunks(p.batch) {
        let pred = predict(rows);
        for score in score_rows(nets, rows, clips, &pred, p, size, device) {
            psnr += score.psnr;
            ssim += score.ssim;
            lpips = lpips.zip(score.lpips).map(|(a, b)| a + b);
        }
        if let Some(net) = &nets.i3d {
            features.extend(i3d_features(net, with_context(rows, clips, &pred, p, size), rows.len(), p.context + p.horizon, size, device));
        }
    }
    let n = clips.len() as f64;
    let fvd = real_features.map(|real| crate::frechet::feature_distance(&features, real, i3d::FEATURES));
    BaselineScores { psnr: psnr / n, ssim: ssim / n, lpips: lpips.map(|l| l / n), fvd }
}

/// The last observed frame of each clip, repeated over the horizon.
fn copy_last_frame(rows: &[usize], clips: &[Clip], p: &Protocol, size: usize) -> Vec<f32> {
    let frame_len = 3 * size * size;
    let last = |v: usize| &clips[v].frames[(p.context - 1) * frame_len..p.context * frame_len];
    rows.iter().flat_map(|&v| (0..p.horizon).flat_map(move |_| last(v).iter().copied())).collect()
}

/// The tokenizer's reconstruction of each clip's true future frames (context branch on the
/// observed frames, future branch on the true future): the best a transformer predicting
/// this tokenizer's codes can do.
fn reconstruct_future(tok: &AsymmetricTokenizer, rows: &[usize], clips: &[Clip], p: &Protocol, size: usize, device: &Device) -> Vec<f32> {
    let frame_len = 3 * size * size;
    let t = p.context + p.horizon;
    let frames: Vec<f32> = rows.iter().flat_map(|&v| clips[v].frames[..t * frame_len].iter().copied()).collect();
    let frames = Tensor::<5>::from_data(TensorData::new(frames, [rows.len(), t, 3, size, size]), device);
    let recon = tok.forward(frames, p.context).recon_future.clamp(-1.0, 1.0);
    recon.into_data().convert::<f32>().try_into_vec().expect("f32 frames")
}

/// Each row's LPIPS, averaged over its predicted frames.
fn score_lpips(nets: &MetricNets, rows: &[usize], clips: &[Clip], pred: &[f32], p: &Protocol, size: usize, device: &Device) -> Option<Vec<f64>> {
    let net = nets.lpips.as_ref()?;
    let frame_len = 3 * size * size;
    let n = rows.len() * p.horizon;
    let truth: Vec<f32> =
        rows.iter().flat_map(|&v| clips[v].frames[p.context * frame_len..(p.context + p.horizon) * frame_len].iter().copied()).collect();
    let a = Tensor::<4>::from_data(TensorData::new(pred.to_vec(), [n, 3, size, size]), device);
    let b = Tensor::<4>::from_data(TensorData::new(truth, [n, 3, size, size]), device);
    let d: Vec<f32> = net.distance(a, b).into_data().convert::<f32>().try_into_vec().expect("f32");
    Some(d.chunks(p.horizon).map(|c| c.iter().map(|&x| x as f64).sum::<f64>() / p.horizon as f64).collect())
}

/// I3D features of `n` clips of `t` frames (`[n, t, 3, size, size]` in `[-1, 1]`): frames
/// resized to 224 (bicubic), and clips shorter than I3D's minimum repeated frame by frame
/// (uniformly) to 16 frames.
pub fn i3d_features(net: &I3d, clips: Vec<f32>, n: usize, t: usize, size: usize, device: &Device) -> Vec<f64> {
    let frame_len = 3 * size * size;
    let (clips, t) = if t < i3d::MIN_FRAMES {
        let target = 16;
        let stretched = (0..n).flat_map(|c| (0..target).flat_map(|i| clips[(c * t + i * t / target) * frame_len..][..frame_len].to_vec()).collect::<Vec<_>>()).collect();
        (stretched, target)
    } else {
        (clips, t)
    };
    let mut out = Vec::with_capacity(n * i3d::FEATURES);
    // Two clips at a time keeps the 224² activations within a few GB.
    for c in (0..n).step_by(2) {
        let m = (n - c).min(2);
        let x = Tensor::<4>::from_data(TensorData::new(clips[c * t * frame_len..(c + m) * t * frame_len].to_vec(), [m * t, 3, size, size]), device);
        let x = bicubic_resize(x, i3d::SIZE).clamp(-1.0, 1.0).reshape([m, t, 3, i3d::SIZE, i3d::SIZE]);
        let f: Vec<f32> = net.features(x).into_data().convert::<f32>().try_into_vec().expect("f32");
        out.extend(f.into_iter().map(|v| v as f64));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn protocol(context: usize, horizon: usize) -> Protocol {
        Protocol {
            samples: 1,
            context,
            horizon,
            batch: 4,
            sampling: SamplingConfig { top_k: 1, top_p: 1.0, temperature: 0.0 },
            seed: 0,
            attention: Attention::Cached,
        }
    }

    /// 1×1 frames whose three channels all hold the frame index.
    fn clip(frames: usize, offset: f32) -> Clip {
        Clip { frames: (0..frames).flat_map(|t| [t as f32 + offset; 3]).collect(), actions: vec![], rewards: None, prompt: None }
    }

    #[test]
    fn copy_last_repeats_the_last_observed_frame_of_each_clip() {
        let clips = [clip(5, 0.0), clip(5, 10.0)];
        let pred = copy_last_frame(&[1, 0], &clips, &protocol(2, 3), 1);
        assert_eq!(pred, [[11.0; 9], [1.0; 9]].concat());
        let full = with_context(&[1], &clips, &pred[..9], &protocol(2, 3), 1);
        assert_eq!(full, [vec![10.0; 3], vec![11.0; 3], vec![11.0; 9]].concat());
    }
}
