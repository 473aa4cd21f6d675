//! `report.json`, the console table and the PNG grid a person looks at.

use std::path::Path;

use serde_json::{json, Value};

use sampo_plot::{FrameRow, FrameSheet};

use crate::bootstrap::{Estimate, RESAMPLES};
use crate::image::psnr;
use crate::protocol::{Outcome, Protocol, Shown, Summaries};
use crate::scores::{Reductions, Summary};

/// What the report names as the metrics' sources.
pub struct Sources {
    /// Checkpoints and data, as JSON.
    pub files: Value,
    /// The LPIPS network (`vgg16` or `alexnet`), when one is loaded.
    pub lpips_net: Option<&'static str>,
}

/// The report: every predictor's summary (the model, copy-last, the tokenizer's
/// reconstruction), the protocol, speed, per-video scores, and the metrics reported missing
/// with the reason.
pub fn report(outcome: &Outcome, summaries: &Summaries, p: &Protocol, sources: &Sources, missing: &[(String, String)]) -> Value {
    let missing: serde_json::Map<String, Value> = missing.iter().map(|(k, why)| (k.clone(), json!(why))).collect();
    let best = outcome.best_samples();
    let per_video: Vec<Value> = outcome
        .videos
        .iter()
        .enumerate()
        .map(|(v, (dataset, split, episode))| {
            let m = &outcome.model;
            json!({
                "dataset": dataset,
                "split": split.prefix(),
                "episode": episode,
                "psnr": m.psnr[v],
                "ssim": m.ssim[v],
                "lpips": m.lpips.as_ref().map(|l| &l[v]),
                "reward_mse": m.reward_mse.as_ref().map(|r| &r[v]),
                "best_sample": best[v],
                "copy_last_psnr": outcome.copy_last.psnr[v][0],
                "tokenizer_reconstruction_psnr": outcome.tokenizer_ceiling.psnr[v][0],
            })
        })
        .collect();
    json!({
        "sources": sources.files,
        "metrics": {
            "lpips_net": sources.lpips_net,
            "fvd_features": "I3D Kinetics-400 logits (400), clips resized to 224 (bicubic), context frames included",
            "interval": format!("bootstrap 90 % over test videos, {RESAMPLES} resampled test sets shared by every row: the 5th to 95th percentiles of the resampled scores, re-centred on the estimate ([v - (m - q5), v + (q95 - m)], m their mean)"),
            "reductions": "each sample is scored by its mean over predicted frames; first_sample: each video's first sample; mean_over_samples: each video's mean over its samples; best_of_n: each video's best sample per metric (the paper's protocol); then the mean over videos",
            "fvd": "single_sample: the first sample of each test video against the real videos (equal counts, every row); all_samples: every sample (the paper's count, the model only; past 400 fake videos its interval comes from the first 100 resampled test sets)",
        },
        "protocol": {
            "videos": outcome.videos.len(),
            "splits": outcome.splits(),
            "samples_per_video": p.samples,
            "context_frames": p.context,
            "predicted_frames": p.horizon,
            "batch": p.batch,
            "top_k": p.sampling.top_k,
            "top_p": p.sampling.top_p,
            "temperature": p.sampling.temperature,
            "seed": p.seed,
            "kv_cache": p.attention == sampo_model::rollout::Attention::Cached,
            "scored_on_training_episodes": outcome.scored_on_train(),
        },
        "model": summaries.model,
        "baselines": {
            "copy_last_frame": summaries.copy_last,
            "tokenizer_reconstruction": summaries.tokenizer_ceiling,
            "about": "same videos, frames and metrics as the model; one deterministic prediction per video. copy_last_frame repeats the last observed frame; tokenizer_reconstruction is the tokenizer's reconstruction of the true future frames, the ceiling of a transformer over it",
        },
        "missing": missing,
        "seconds_per_video": outcome.rollout_s_per_video,
        "per_video": per_video,
    })
}

/// The table the console prints: one line per predictor and reduction, each score with its
/// 90 % interval.
pub fn table(s: &Summaries) -> String {
    let n = s.model.samples_per_video;
    let mut lines = vec![format!("{:<28}{:<26}{:<26}{:<26}{}", "", "PSNR (dB) ↑", "SSIM ↑", "LPIPS ↓", "FVD ↓ (1 sample/video)")];
    let row = |name: &str, summary: &Summary, pick: fn(&Reductions) -> Estimate, fvd: String| {
        let metric = |r: Option<&Reductions>, d: usize| r.map_or("missing".into(), |r| pick(r).show(d));
        format!("{name:<28}{:<26}{:<26}{:<26}{fvd}", metric(Some(&summary.psnr), 2), metric(Some(&summary.ssim), 3), metric(summary.lpips.as_ref(), 3))
    };
    let fvd = |summary: &Summary| summary.fvd.map_or("missing".into(), |f| f.single_sample.show(0));
    lines.push(row("model, first sample", &s.model, |r| r.first_sample, fvd(&s.model)));
    lines.push(row(&format!("model, mean of {n}"), &s.model, |r| r.mean_over_samples, String::new()));
    lines.push(row(&format!("model, best of {n}"), &s.model, |r| r.best_of_n, String::new()));
    lines.push(row("copy last frame", &s.copy_last, |r| r.first_sample, fvd(&s.copy_last)));
    lines.push(row("tokenizer reconstruction", &s.tokenizer_ceiling, |r| r.first_sample, fvd(&s.tokenizer_ceiling)));
    if let Some(all) = s.model.fvd.and_then(|f| f.all_samples) {
        lines.push(format!("model FVD over all {n} samples per video (the paper's count): {}", all.show(0)));
    }
    let show = |values: &[f64], digits: usize| values.iter().map(|p| format!("{p:.digits$}")).collect::<Vec<_>>().join(" ");
    let rows = [&s.model, &s.copy_last, &s.tokenizer_ceiling];
    let by_offset = [("PSNR (dB)", 1, rows.map(|r| &r.first_sample_psnr_by_offset)), ("SSIM", 3, rows.map(|r| &r.first_sample_ssim_by_offset))];
    for (metric, digits, [model, copy_last, tokenizer]) in by_offset {
        lines.push(format!("first-sample {metric} at offsets 1…horizon:"));
        lines.push(format!("  model      {}", show(model, digits)));
        lines.push(format!("  copy last  {}", show(copy_last, digits)));
        lines.push(format!("  tokenizer  {}", show(tokenizer, digits)));
    }
    if let Some(r) = &s.model.reward_mse {
        lines.push(format!("model reward MSE: first sample {}, mean of {n} {}", r.first_sample.show(4), r.mean_over_samples.show(4)));
    }
    lines.join("\n")
}

/// One labelled row per shown video and kind (truth, first sample, best sample, copy-last),
/// one column per frame, the observed ones marked apart from the predicted; under the best
/// sample, each predicted frame's PSNR against the truth.
pub fn write_grid(path: &Path, shown: &[Shown], observed: usize, frames: usize, size: usize) -> anyhow::Result<()> {
    anyhow::ensure!(!shown.is_empty(), "no videos to draw");
    let row = |label: String, frames: &[f32], notes: Vec<String>| FrameRow { label, frames: frames.to_vec(), notes };
    let rows = shown
        .iter()
        .enumerate()
        .flat_map(|(v, s)| {
            let psnrs = frame_psnrs(&s.best, &s.truth, observed, 3 * size * size);
            [
                row(format!("video {}: truth", v + 1), &s.truth, vec![]),
                row("first sample".into(), &s.first, vec![]),
                row("best sample (PSNR)".into(), &s.best, psnrs),
                row("copy last".into(), &s.copy_last, vec![]),
            ]
        })
        .collect();
    FrameSheet { rows, columns: frames, size, observed, group: 4 }.write_png(path)
}

/// Blank under the observed frames, then each predicted frame's PSNR (dB, frames in [0, 1]).
fn frame_psnrs(pred: &[f32], truth: &[f32], observed: usize, frame_len: usize) -> Vec<String> {
    let unit = |x: &[f32]| x.iter().map(|v| (v + 1.0) / 2.0).collect::<Vec<f32>>();
    pred.chunks(frame_len)
        .zip(truth.chunks(frame_len))
        .enumerate()
        .map(|(t, (p, g))| if t < observed { String::new() } else { format!("{:.1}", psnr(&unit(p), &unit(g))) })
        .collect()
}
