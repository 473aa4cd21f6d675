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
        "missing": missing,
        "seconds_per_video": outcome.rollout_s_per_video,
        "per_video": outcome.videos,
    })
}

/// One row per shown video and kind (truth, best sample, random sample), one column per
/// frame; 2-pixel gaps, a wider gap between videos.
pub fn write_grid(path: &Path, shown: &[Shown], frames: usize, size: usize) -> anyhow::Result<()> {
    anyhow::ensure!(!shown.is_empty(), "no videos to draw");
    let gap = 2;
    let rows = shown.len() * 3;
    let width = frames * (size + gap) + gap;
    let height = rows * (size + gap) + gap + (shown.len() - 1) * 3 * gap;
    let mut img = vec![255u8; width * height * 3];
    let frame_len = 3 * size * size;
    for (v, s) in shown.iter().enumerate() {
        for (k, clip) in [&s.truth, &s.best, &s.random].into_iter().enumerate() {
            let y0 = gap + (v * 3 + k) * (size + gap) + v * 3 * gap;
            for f in 0..frames {
                let x0 = gap + f * (size + gap);
                let frame = &clip[f * frame_len..(f + 1) * frame_len];
                for y in 0..size {
                    for x in 0..size {
                        for c in 0..3 {
                            let value = ((frame[c * size * size + y * size + x] + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
                            img[((y0 + y) * width + x0 + x) * 3 + c] = value;
                        }
                    }
                }
            }
        }
    }
    let file = std::fs::File::create(path)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img)?;
    Ok(())
}
