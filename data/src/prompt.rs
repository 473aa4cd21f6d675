//! The motion prompt of a clip (paper §3.3), built on the data-loading thread: tracks over
//! the observed frames — the episode's stored `tracks` when it has them, else the built-in
//! Lucas–Kanade tracker of [`crate::track`] — filtered to the moving ones and drawn on the last
//! observed frame.

use crate::track::{draw_prompt, dynamic_tracks, track, TrackerConfig, Tracks};
use sampo_config::MotionPromptConfig;

use crate::augment::Rect;
use crate::Episode;

/// Observed frames a prompt is built from, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptSpec {
    /// Filters and dropout.
    pub config: MotionPromptConfig,
    /// Observed frames at the start of each clip.
    pub context_frames: usize,
}

/// The episode's stored tracks over `source` frames, moved into the clip's pixel grid
/// (cropped by `rect`, resized to `size`).
fn stored_tracks(ep: &Episode, source: &[usize], rect: Rect, size: usize) -> Option<Tracks> {
    let st = ep.tracks.as_ref()?;
    let (sx, sy) = (size as f32 / rect.w as f32, size as f32 / rect.h as f32);
    let mut points = Vec::with_capacity(source.len() * st.n);
    let mut conf = Vec::with_capacity(source.len() * st.n);
    for &f in source {
        for i in 0..st.n {
            let k = f * st.n + i;
            // A pixel centre maps to a pixel centre: (x + ½)·s − ½.
            let x = (st.points[2 * k] - rect.x0 as f32 + 0.5) * sx - 0.5;
            let y = (st.points[2 * k + 1] - rect.y0 as f32 + 0.5) * sy - 0.5;
            points.push([x, y]);
            conf.push(st.conf[k]);
        }
    }
    Some(Tracks { t: source.len(), n: st.n, points, conf })
}

/// The prompt image `[3, size, size]` in `[-1, 1]`, or `None` with a single observed frame
/// and no stored tracks (nothing to track).
///
/// `observed` holds the clip's first `spec.context_frames` frames, planar, already cropped
/// and resized; `source` their frame indices in the episode.
pub fn motion_prompt(ep: &Episode, source: &[usize], rect: Rect, observed: &[f32], size: usize, spec: &PromptSpec) -> Option<Vec<f32>> {
    let t = spec.context_frames;
    let tracks = match stored_tracks(ep, &source[..t], rect, size) {
        Some(tracks) => tracks,
        None if t < 2 => return None,
        None => {
            let mut cfg = TrackerConfig::for_size(size);
            if let Some(g) = spec.config.grid {
                cfg.grid = g;
            }
            track(observed, t, size, size, &cfg)
        }
    };
    let diag = (2.0 * (size * size) as f32).sqrt();
    let kept = dynamic_tracks(&tracks, spec.config.min_conf as f32, spec.config.dt, spec.config.min_motion as f32 * diag);
    let n = 3 * size * size;
    Some(draw_prompt(&observed[(t - 1) * n..t * n], size, size, &tracks, &kept))
}
