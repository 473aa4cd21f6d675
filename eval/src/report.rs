//! `report.json` and the PNG grid a person looks at.

use std::path::Path;

use serde_json::{json, Value};

use crate::protocol::{Outcome, Protocol, Shown};

/// Mean of `f` over videos, `None` when any video lacks the metric.
fn mean(outcome: &Outcome, f: impl Fn(&crate::protocol::VideoScores) -> Option<f64>) -> Option<f64> {
    let v: Option<Vec<f64>> = outcome.videos.iter().map(f).collect();
    v.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

/// The report: headline metrics (null with a reason where a metric's weights are missing),
/// the protocol, speed, and per-video scores.
pub fn report(outcome: &Outcome, p: &Protocol, sources: Value, missing: &[(String, String)]) -> Value {
    let missing: serde_json::Map<String, Value> = missing.iter().map(|(k, why)| (k.clone(), json!(why))).collect();
    json!({
        "sources": sources,
        "protocol": {
            "videos": outcome.videos.len(),
            "samples_per_video": p.samples,
            "context_frames": p.context,
            "predicted_frames": p.horizon,
            "batch": p.batch,
            "top_k": p.sampling.top_k,
            "top_p": p.sampling.top_p,
            "temperature": p.sampling.temperature,
            "seed": p.seed,
            "kv_cache": p.attention == sampo_model::rollout::Attention::Cached,
            "best_of_n": "per metric, each sample scored by its mean over predicted frames",
        },
        "psnr": mean(outcome, |v| Some(v.psnr)),
        "ssim": mean(outcome, |v| Some(v.ssim)),
        "lpips": mean(outcome, |v| v.lpips),
        "fvd": outcome.fvd,
        "baselines": {
            "copy_last_frame": outcome.copy_last,
            "tokenizer_reconstruction": outcome.tokenizer_ceiling,
            "about": "same videos, frames and metrics as the model; one deterministic prediction per video. copy_last_frame repeats the last observed frame; tokenizer_reconstruction is the tokenizer's reconstruction of the true future frames, the ceiling of a transformer over it",
        },
        "missing": missing,
        "seconds_per_video": outcome.rollout_s_per_video,
        "per_video": outcome.videos,
    })
}

/// One row per shown video and kind (truth, best sample, random sample, copy-last), one
/// column per frame; 2-pixel gaps, a wider gap between videos.
pub fn write_grid(path: &Path, shown: &[Shown], frames: usize, size: usize) -> anyhow::Result<()> {
    anyhow::ensure!(!shown.is_empty(), "no videos to draw");
    let rows: Vec<&[f32]> = shown.iter().flat_map(|s| [s.truth.as_slice(), &s.best, &s.random, &s.copy_last]).collect();
    sampo_data::picture::write_frame_rows(path, &rows, frames, size, 4)?;
    Ok(())
}
