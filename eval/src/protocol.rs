//! The video-prediction protocol (iVideoGPT's, as the paper uses it): `N` sampled rollouts per
//! test video from its first `C` frames and the actions, scored on the `H` predicted frames.
//! Every sample's PSNR, SSIM and LPIPS (each a mean over its frames), predicted rewards and
//! I3D features are kept; [`crate::scores`] reduces them (first sample, mean over samples,
//! best of `N`; FVD of one sample per video and of all samples).
//!
//! Beside the model, on the same videos, frames and metrics, two deterministic baselines: the
//! last observed frame repeated (what a world model must beat) and the tokenizer's
//! reconstruction of the true future (the ceiling a transformer over that tokenizer can reach).

use std::time::Instant;

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sampo_data::{seed, Clip, ClipRef, MixtureIndex, Split};
use sampo_model::rollout::{rollout, Attention};
use sampo_model::tokenizer::AsymmetricTokenizer;
use sampo_model::transformer::SampoTransformer;
use sampo_ops::device::download;
use sampo_ops::resize::bicubic_resize;
use sampo_ops::sample::SamplingConfig;

use crate::bootstrap::{Resamples, RESAMPLES};
use crate::i3d::{self, I3d};
use crate::image::{psnr, ssim};
use crate::lpips::Lpips;
use crate::scores::{PerSample, PredictorScores, Summary};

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
    /// Seeds the sampling and the bootstrap's resampled test sets.
    pub seed: u64,
    /// With or without the KV cache.
    pub attention: Attention,
}

/// The pretrained metric networks; `None` where their weights are missing.
pub struct MetricNets {
    /// LPIPS (VGG16 as the paper measures it, or AlexNet).
    pub lpips: Option<Lpips>,
    /// I3D for FVD.
    pub i3d: Option<I3d>,
}

/// Frames kept for the picture: ground truth, the first sample, the best sample, copy-last.
pub struct Shown {
    /// `[T, 3, H, W]` in `[-1, 1]`, context included.
    pub truth: Vec<f32>,
    /// Context + the first sample's frames (an unselected draw).
    pub first: Vec<f32>,
    /// Context + the best (by PSNR) sample's frames.
    pub best: Vec<f32>,
    /// Context + the last observed frame repeated.
    pub copy_last: Vec<f32>,
}

/// What an evaluation found.
pub struct Outcome {
    /// The scored videos, in order: dataset, split (the test split, or the training split
    /// where `--allow-train-split` let a dataset without test episodes in) and episode.
    pub videos: Vec<(String, Split, usize)>,
    /// The model's scores, `N` samples per video.
    pub model: PredictorScores,
    /// The last observed frame repeated over the horizon.
    pub copy_last: PredictorScores,
    /// The tokenizer's reconstruction of the true future frames.
    pub tokenizer_ceiling: PredictorScores,
    /// I3D features of the real videos, `[video][400]`, when I3D is there.
    pub real_features: Option<PerSample>,
    /// Wall seconds of rollouts (tokenize, generate, decode) per video, all samples.
    pub rollout_s_per_video: f64,
    /// The first few videos' frames for the grid.
    pub shown: Vec<Shown>,
}

/// Each predictor's summary, against one set of resampled test sets.
pub struct Summaries {
    /// The model.
    pub model: Summary,
    /// Copy-last.
    pub copy_last: Summary,
    /// The tokenizer's reconstruction.
    pub tokenizer_ceiling: Summary,
}

impl Outcome {
    /// Every predictor summarised over the same resampled test sets (seeded by `seed`).
    pub fn summarise(&self, seed: u64) -> Summaries {
        let r = Resamples::draw(self.videos.len(), RESAMPLES, seed);
        let real = self.real_features.as_ref();
        Summaries {
            model: self.model.summarise(real, &r),
            copy_last: self.copy_last.summarise(real, &r),
            tokenizer_ceiling: self.tokenizer_ceiling.summarise(real, &r),
        }
    }

    /// The sample with the best PSNR of each video (the earliest on a tie).
    pub fn best_samples(&self) -> Vec<usize> {
        self.model.psnr.iter().map(|s| best_index(s)).collect()
    }

    /// The splits the videos came from (`test`; `val` with `--split val`), each once.
    pub fn splits(&self) -> Vec<&'static str> {
        let mut names: Vec<&str> = self.videos.iter().map(|(_, split, _)| split.prefix()).collect();
        names.sort_unstable();
        names.dedup();
        names
    }

    /// Datasets scored on their training episodes (`--allow-train-split`), each once.
    pub fn scored_on_train(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.videos.iter().filter(|(_, split, _)| *split == Split::Train).map(|(d, _, _)| d.as_str()).collect();
        names.dedup();
        names
    }
}

/// Index of the largest value, the earliest on a tie.
fn best_index(s: &[f64]) -> usize {
    (0..s.len()).max_by(|&a, &b| s[a].total_cmp(&s[b]).then(b.cmp(&a))).expect("samples >= 1")
}

/// Videos whose frames go into the picture.
const SHOWN_VIDEOS: usize = 4;

/// A batch of rows to score: which clip each row predicts, and its predicted frames
/// `[rows, horizon, 3, H, W]` in `[-1, 1]`, with its predicted rewards `[rows, horizon]`.
struct Predicted<'a> {
    rows: &'a [usize],
    frames: Vec<f32>,
    rewards: Option<Vec<f32>>,
}

/// What evaluation reads: the clips and the protocol, with the metric networks.
struct Scorer<'a> {
    nets: &'a MetricNets,
    clips: &'a [Clip],
    p: &'a Protocol,
    size: usize,
    device: &'a Device,
}

/// Runs the protocol on `videos` (each a clip of `context + horizon` frames of an episode of
/// its split).
pub fn evaluate(
    tok: &AsymmetricTokenizer,
    model: &SampoTransformer,
    nets: &MetricNets,
    index: &MixtureIndex,
    videos: &[(Split, ClipRef)],
    image_size: usize,
    action_dim: usize,
    p: &Protocol,
    device: &Device,
) -> anyhow::Result<Outcome> {
    let t = p.context + p.horizon;
    let clips: Vec<Clip> = videos.iter().map(|(split, r)| index.load_clip(*split, r, image_size, action_dim)).collect::<Result<_, _>>()?;
    let scorer = Scorer { nets, clips: &clips, p, size: image_size, device };
    let jobs: Vec<(usize, usize)> = (0..videos.len()).flat_map(|v| (0..p.samples).map(move |s| (v, s))).collect();
    let mut scores = PredictorScores::default();
    let mut kept: Vec<Kept> = (0..videos.len().min(SHOWN_VIDEOS)).map(|_| Kept::default()).collect();
    let frame_len = 3 * image_size * image_size;
    let mut rollout_s = 0.0;
    let progress = indicatif::ProgressBar::new(jobs.len() as u64);
    progress.set_style(indicatif::ProgressStyle::with_template("eval {bar:30} {pos}/{len} rollouts, {eta} left").expect("template"));

    for (chunk_index, chunk) in jobs.chunks(p.batch).enumerate() {
        let b = chunk.len();
        let rows: Vec<usize> = chunk.iter().map(|&(v, _)| v).collect();
        let stack = |f: &dyn Fn(&Clip) -> Vec<f32>, shape: [usize; 5]| {
            Tensor::<5>::from_data(TensorData::new(rows.iter().flat_map(|&v| f(&clips[v])).collect::<Vec<f32>>(), shape), device)
        };
        let context = stack(&|c| c.frames[..p.context * frame_len].to_vec(), [b, p.context, 3, image_size, image_size]);
        let actions = stack(&|c| c.leading_actions(p.context, t, action_dim).to_vec(), [b, p.horizon, action_dim, 1, 1]).reshape([b, p.horizon, action_dim]);
        // Motion prompts when every clip of the batch has one (the index makes them for a
        // prompted model; a single observed frame has none).
        let prompts: Option<Vec<f32>> = rows.iter().map(|&v| clips[v].prompt.clone()).collect::<Option<Vec<_>>>().map(|p| p.concat());
        let prompt = prompts.map(|p| Tensor::<4>::from_data(TensorData::new(p, [b, 3, image_size, image_size]), device));
        let started = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(seed::derive(p.seed, [seed::tag(b"rollout"), chunk_index as u64]));
        let out = rollout(tok, model, context, actions, prompt, &p.sampling, p.attention, &mut rng);
        let frames = download(out.frames.clamp(-1.0, 1.0));
        let rewards = out.rewards.map(download);
        rollout_s += started.elapsed().as_secs_f64();

        let predicted = Predicted { rows: &rows, frames, rewards };
        scorer.add(&mut scores, &predicted, p.samples);
        let per_sample = p.horizon * frame_len;
        for (row, &(v, s)) in chunk.iter().enumerate().filter(|(_, (v, _))| *v < SHOWN_VIDEOS) {
            kept[v].offer(s, scores.psnr[v][s], &predicted.frames[row * per_sample..(row + 1) * per_sample]);
        }
        progress.inc(b as u64);
    }
    progress.finish_and_clear();

    let real_features = nets.i3d.as_ref().map(|net| {
        let real: Vec<f32> = clips.iter().flat_map(|c| c.frames.iter().copied()).collect();
        i3d_features(net, real, clips.len(), t, image_size, device).chunks(i3d::FEATURES).map(<[f64]>::to_vec).collect()
    });
    let copy_last = scorer.deterministic(&|rows| copy_last_frame(rows, &clips, p, image_size));
    let tokenizer_ceiling = scorer.deterministic(&|rows| reconstruct_future(tok, rows, &clips, p, image_size, device));
    let shown = kept.into_iter().enumerate().map(|(v, k)| k.shown(v, &clips, p, image_size)).collect();
    let videos = videos.iter().map(|(split, r)| (index.datasets[r.dataset].name.clone(), *split, r.episode)).collect();
    let rollout_s_per_video = rollout_s / clips.len() as f64;
    Ok(Outcome { videos, model: scores, copy_last, tokenizer_ceiling, real_features, rollout_s_per_video, shown })
}

/// What a shown video keeps while its samples come in: the first, and the best by PSNR so far
/// (strictly better only: a tie keeps the earlier, as [`Outcome::best_samples`] does).
#[derive(Default)]
struct Kept {
    first: Vec<f32>,
    best: Option<(f64, Vec<f32>)>,
}

impl Kept {
    fn offer(&mut self, sample: usize, psnr: f64, frames: &[f32]) {
        if sample == 0 {
            self.first = frames.to_vec();
        }
        if self.best.as_ref().is_none_or(|(best, _)| psnr > *best) {
            self.best = Some((psnr, frames.to_vec()));
        }
    }

    /// Video `v`'s rows of the grid, context frames in front.
    fn shown(self, v: usize, clips: &[Clip], p: &Protocol, size: usize) -> Shown {
        let frame_len = 3 * size * size;
        let full = |pred: &[f32]| with_context(&[v], clips, pred, p, size);
        Shown {
            truth: clips[v].frames[..(p.context + p.horizon) * frame_len].to_vec(),
            first: full(&self.first),
            best: full(&self.best.expect("samples >= 1").1),
            copy_last: full(&copy_last_frame(&[v], clips, p, size)),
        }
    }
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

impl Scorer<'_> {
    /// Adds each predicted row's scores to its video in `scores` (rows come video by video,
    /// samples in order, so a video's sample `s` lands at index `s`).
    fn add(&self, scores: &mut PredictorScores, predicted: &Predicted, samples: usize) {
        let videos = self.clips.len();
        let fresh = || vec![Vec::with_capacity(samples); videos];
        if scores.psnr.is_empty() {
            (scores.psnr, scores.ssim) = (fresh(), fresh());
            (scores.first_sample_psnr_by_offset, scores.first_sample_ssim_by_offset) = (fresh(), fresh());
        }
        let lpips = self.lpips(predicted);
        let features = self.nets.i3d.as_ref().map(|net| {
            let full = with_context(predicted.rows, self.clips, &predicted.frames, self.p, self.size);
            i3d_features(net, full, predicted.rows.len(), self.p.context + self.p.horizon, self.size, self.device)
        });
        for (row, &v) in predicted.rows.iter().enumerate() {
            let (psnr_by_frame, ssim_by_frame) = self.image_scores(v, &predicted.frames[row * self.per_row()..(row + 1) * self.per_row()]);
            scores.psnr[v].push(mean(&psnr_by_frame));
            scores.ssim[v].push(mean(&ssim_by_frame));
            if scores.psnr[v].len() == 1 {
                scores.first_sample_psnr_by_offset[v] = psnr_by_frame;
                scores.first_sample_ssim_by_offset[v] = ssim_by_frame;
            }
            if let Some(l) = &lpips {
                scores.lpips.get_or_insert_with(fresh)[v].push(l[row]);
            }
            if let Some(mse) = self.reward_mse(v, row, predicted) {
                scores.reward_mse.get_or_insert_with(fresh)[v].push(mse);
            }
            if let Some(f) = &features {
                scores.features.get_or_insert_with(fresh)[v].extend_from_slice(&f[row * i3d::FEATURES..(row + 1) * i3d::FEATURES]);
            }
        }
    }

    /// Values of one predicted clip.
    fn per_row(&self) -> usize {
        self.p.horizon * 3 * self.size * self.size
    }

    /// Clip `v`'s true frames over the predicted horizon, `[horizon, 3, H, W]`.
    fn true_future(&self, v: usize) -> &[f32] {
        let frame_len = 3 * self.size * self.size;
        &self.clips[v].frames[self.p.context * frame_len..(self.p.context + self.p.horizon) * frame_len]
    }

    /// PSNR and SSIM of each frame of one prediction.
    fn image_scores(&self, v: usize, pred: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let frame_len = 3 * self.size * self.size;
        let unit = |x: &[f32]| x.iter().map(|v| (v + 1.0) / 2.0).collect::<Vec<f32>>();
        let truth = unit(self.true_future(v));
        let pred = unit(pred);
        let pairs = || pred.chunks(frame_len).zip(truth.chunks(frame_len));
        let psnrs = pairs().map(|(a, g)| psnr(a, g)).collect();
        let ssims = pairs().map(|(a, g)| ssim(a, g, 3, self.size, self.size)).collect();
        (psnrs, ssims)
    }

    /// Mean squared error of a row's predicted rewards against its clip's, when both exist.
    fn reward_mse(&self, v: usize, row: usize, predicted: &Predicted) -> Option<f64> {
        let pred = &predicted.rewards.as_ref()?[row * self.p.horizon..(row + 1) * self.p.horizon];
        let truth = self.clips[v].leading_rewards(self.p.context, self.p.context + self.p.horizon)?;
        Some(pred.iter().zip(truth).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>() / self.p.horizon as f64)
    }

    /// Each row's LPIPS, averaged over its predicted frames.
    fn lpips(&self, predicted: &Predicted) -> Option<Vec<f64>> {
        let net = self.nets.lpips.as_ref()?;
        let (p, size) = (self.p, self.size);
        let n = predicted.rows.len() * p.horizon;
        let truth: Vec<f32> = predicted.rows.iter().flat_map(|&v| self.true_future(v).iter().copied()).collect();
        let a = Tensor::<4>::from_data(TensorData::new(predicted.frames.clone(), [n, 3, size, size]), self.device);
        let b = Tensor::<4>::from_data(TensorData::new(truth, [n, 3, size, size]), self.device);
        let d = download(net.distance(a, b));
        Some(d.chunks(p.horizon).map(|c| c.iter().map(|&x| x as f64).sum::<f64>() / p.horizon as f64).collect())
    }

    /// A deterministic predictor's scores over every video (one sample each), `p.batch`
    /// videos at a time.
    fn deterministic(&self, predict: &dyn Fn(&[usize]) -> Vec<f32>) -> PredictorScores {
        let mut scores = PredictorScores::default();
        let all: Vec<usize> = (0..self.clips.len()).collect();
        for rows in all.chunks(self.p.batch) {
            self.add(&mut scores, &Predicted { rows, frames: predict(rows), rewards: None }, 1);
        }
        scores
    }
}

/// Rows of predicted frames with each clip's observed frames in front: `[rows, T, 3, H, W]`.
fn with_context(rows: &[usize], clips: &[Clip], pred: &[f32], p: &Protocol, size: usize) -> Vec<f32> {
    let frame_len = 3 * size * size;
    let per_row = p.horizon * frame_len;
    rows.iter().enumerate().flat_map(|(row, &v)| [&clips[v].frames[..p.context * frame_len], &pred[row * per_row..(row + 1) * per_row]].concat()).collect()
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
    download(recon)
}

/// I3D features of `n` clips of `t` frames (`[n, t, 3, size, size]` in `[-1, 1]`): frames
/// resized to 224 (bicubic), and clips shorter than I3D's minimum repeated frame by frame
/// (uniformly) to 16 frames.
pub fn i3d_features(net: &I3d, clips: Vec<f32>, n: usize, t: usize, size: usize, device: &Device) -> Vec<f64> {
    let frame_len = 3 * size * size;
    let (clips, t) = if t < i3d::MIN_FRAMES {
        let target = 16;
        let stretched =
            (0..n).flat_map(|c| (0..target).flat_map(|i| clips[(c * t + i * t / target) * frame_len..][..frame_len].to_vec()).collect::<Vec<_>>()).collect();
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
        let f = download(net.features(x));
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
        Clip { frames: (0..frames).flat_map(|t| [t as f32 + offset; 3]).collect(), actions: vec![], rewards: None, prompt: None, steps: (0..frames).collect() }
    }

    #[test]
    fn copy_last_repeats_the_last_observed_frame_of_each_clip() {
        let clips = [clip(5, 0.0), clip(5, 10.0)];
        let pred = copy_last_frame(&[1, 0], &clips, &protocol(2, 3), 1);
        assert_eq!(pred, [[11.0; 9], [1.0; 9]].concat());
        let full = with_context(&[1], &clips, &pred[..9], &protocol(2, 3), 1);
        assert_eq!(full, [vec![10.0; 3], vec![11.0; 3], vec![11.0; 9]].concat());
    }

    /// A row's reward MSE is against the rewards leading into its predicted frames
    /// (`reward[t − 1]` for frame `t`).
    #[test]
    fn reward_mse_against_the_leading_rewards() {
        let mut c = clip(4, 0.0);
        c.rewards = Some(vec![0.0, 1.0, 2.0, 3.0]);
        let clips = [c];
        let nets = MetricNets { lpips: None, i3d: None };
        let p = protocol(2, 2);
        let scorer = Scorer { nets: &nets, clips: &clips, p: &p, size: 1, device: &Device::flex() };
        // Frames 2 and 3 are reached by rewards 1 and 2; predicted 1.5 and 4: (0.25 + 4) / 2.
        let predicted = Predicted { rows: &[0], frames: vec![0.0; 6], rewards: Some(vec![1.5, 4.0]) };
        assert_eq!(scorer.reward_mse(0, 0, &predicted), Some(2.125));
    }
}
