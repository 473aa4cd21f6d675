//! The 1X World Model raw layout → per-episode `.npz`, as the paper's Algorithm 1.
//!
//! A split folder (`train_v2.0`, `val_v2.0`) holds shards `i` as `video_i.mp4` (512² RGB,
//! 30 Hz), `segment_idx_i.bin` (int32 per frame), `states_i.bin` (float32 `[frames, 25]`),
//! either flat or under `videos/`, `segment_indices/`, `robot_states/`. Per shard: keep every
//! δ-th frame (δ = ⌊30 / fps⌋), find each segment's bounds, drop segments shorter than
//! `min_segment` frames, cut the rest into consecutive `clip_len`-frame windows, and drop
//! windows shorter than `min_clip`. Frame `j` is always paired with state `j` of the same
//! shard (the public script pairs them off by its subsampling), and frames stay RGB.
//!
//! Videos are decoded by the `ffmpeg` program (streamed, one frame at a time: a shard is
//! tens of gigabytes of raw frames), which also resizes them with its area filter.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::{DataError, Episode};

/// Algorithm 1's parameters.
#[derive(Debug, Clone)]
pub struct Import1x {
    /// Target frame rate; the 30 Hz source is subsampled by ⌊30 / fps⌋.
    pub fps: u32,
    /// Segments with fewer (subsampled) frames are skipped (51).
    pub min_segment: usize,
    /// Window length (30).
    pub clip_len: usize,
    /// Windows with fewer frames are dropped (15).
    pub min_clip: usize,
    /// Stored frame side length.
    pub size: usize,
}

impl Default for Import1x {
    fn default() -> Self {
        Import1x { fps: 30, min_segment: 51, clip_len: 30, min_clip: 15, size: 256 }
    }
}

/// What an import wrote.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ImportStats {
    /// Shards read.
    pub shards: usize,
    /// Segments that gave at least one episode.
    pub segments: usize,
    /// Segments skipped as shorter than `min_segment`.
    pub short_segments: usize,
    /// Episodes written.
    pub episodes: usize,
}

/// State width of the 1X robot (joints, hand closures, velocities).
pub const STATE_DIM: usize = 25;

/// One shard's three files.
struct Shard {
    video: PathBuf,
    segments: PathBuf,
    states: PathBuf,
}

fn find(dir: &Path, subdirs: &[&str], name: &str) -> Option<PathBuf> {
    std::iter::once("").chain(subdirs.iter().copied()).map(|s| dir.join(s).join(name)).find(|p| p.is_file())
}

/// The shards of a split folder, in shard order.
fn shards(dir: &Path) -> Result<Vec<Shard>, DataError> {
    let io = |source| DataError::Io { path: dir.to_path_buf(), source };
    let videos = if dir.join("videos").is_dir() { dir.join("videos") } else { dir.to_path_buf() };
    let mut ids: Vec<u64> = std::fs::read_dir(&videos)
        .map_err(io)?
        .filter_map(|e| e.ok()?.file_name().to_str()?.strip_prefix("video_")?.strip_suffix(".mp4")?.parse().ok())
        .collect();
    ids.sort_unstable();
    if ids.is_empty() {
        return Err(DataError::EmptyDataset { path: videos, split: "video_*.mp4 (1X)".into() });
    }
    ids.into_iter()
        .map(|i| {
            let missing = |what: &str| DataError::BadSource { path: dir.join(format!("video_{i}.mp4")), message: format!("shard {i} has no {what}") };
            Ok(Shard {
                video: videos.join(format!("video_{i}.mp4")),
                segments: find(dir, &["segment_indices", "segment_indicies"], &format!("segment_idx_{i}.bin"))
                    .ok_or_else(|| missing(&format!("segment_idx_{i}.bin")))?,
                states: find(dir, &["robot_states"], &format!("states_{i}.bin")).ok_or_else(|| missing(&format!("states_{i}.bin")))?,
            })
        })
        .collect()
}

fn read_le<const N: usize, T>(path: &Path, from: fn([u8; N]) -> T) -> Result<Vec<T>, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io { path: path.to_path_buf(), source })?;
    if bytes.len() % N != 0 {
        return Err(DataError::BadSource { path: path.to_path_buf(), message: format!("{} bytes is not a whole number of {N}-byte values", bytes.len()) });
    }
    Ok(bytes.chunks_exact(N).map(|c| from(c.try_into().expect("chunk of N"))).collect())
}

/// Windows `(start, end)` over the subsampled frames of one shard, by Algorithm 1.
pub fn windows(segment_ids: &[i32], p: &Import1x) -> (Vec<(usize, usize)>, usize) {
    let mut out = Vec::new();
    let mut short = 0;
    let mut start = 0;
    while start < segment_ids.len() {
        let end = start + segment_ids[start..].iter().take_while(|&&s| s == segment_ids[start]).count();
        if end - start < p.min_segment {
            short += 1;
        } else {
            out.extend((start..end).step_by(p.clip_len).map(|w| (w, (w + p.clip_len).min(end))).filter(|(a, b)| b - a >= p.min_clip));
        }
        start = end;
    }
    (out, short)
}

/// Streams the frames of an mp4 as `size × size` RGB through `ffmpeg`.
struct Decoder {
    child: std::process::Child,
    path: PathBuf,
    frame_bytes: usize,
}

impl Decoder {
    fn open(path: &Path, size: usize) -> Result<Self, DataError> {
        let child = Command::new("ffmpeg")
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(path)
            .args(["-vf", &format!("scale={size}:{size}:flags=area"), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| DataError::BadSource { path: path.to_path_buf(), message: format!("cannot run ffmpeg to decode it ({e}); install ffmpeg") })?;
        Ok(Decoder { child, path: path.to_path_buf(), frame_bytes: size * size * 3 })
    }

    /// The next frame, or `None` at the end of the video.
    fn next(&mut self) -> Result<Option<Vec<u8>>, DataError> {
        let mut frame = vec![0u8; self.frame_bytes];
        let out = self.child.stdout.as_mut().expect("piped");
        let mut filled = 0;
        while filled < frame.len() {
            match out.read(&mut frame[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) => return Err(DataError::Io { path: self.path.clone(), source: e }),
            }
        }
        match filled {
            0 => Ok(None),
            n if n == frame.len() => Ok(Some(frame)),
            n => Err(DataError::BadSource { path: self.path.clone(), message: format!("video ends inside a frame ({n} bytes)") }),
        }
    }

    /// The error for a video that ended early: ffmpeg's own message when it failed.
    fn failure(&mut self, message: String) -> DataError {
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        let _ = self.child.wait();
        let message = if err.trim().is_empty() { message } else { format!("{message} (ffmpeg: {})", err.trim()) };
        DataError::BadSource { path: self.path.clone(), message }
    }
}

impl Drop for Decoder {
    /// Stops ffmpeg when the last wanted frame is read before the end of the video.
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Converts one split folder, writing `<out>/<split>_eps_XXXXXXXX.npz`.
pub fn import_split(dir: &Path, out: &Path, split: &str, p: &Import1x) -> Result<ImportStats, DataError> {
    let stride = (30 / p.fps.max(1)).max(1) as usize;
    std::fs::create_dir_all(out).map_err(|source| DataError::Io { path: out.to_path_buf(), source })?;
    let mut stats = ImportStats::default();
    for shard in shards(dir)? {
        let segment_ids = read_le(&shard.segments, i32::from_le_bytes)?;
        let states = read_le(&shard.states, f32::from_le_bytes)?;
        if states.len() != segment_ids.len() * STATE_DIM {
            return Err(DataError::BadArray {
                path: shard.states.clone(),
                key: "states".into(),
                expected: format!("float32 [{}, {STATE_DIM}] (one row per segment index)", segment_ids.len()),
                found: format!("{} floats", states.len()),
            });
        }
        let kept: Vec<usize> = (0..segment_ids.len()).step_by(stride).collect();
        let (wins, short) = windows(&kept.iter().map(|&i| segment_ids[i]).collect::<Vec<_>>(), p);
        stats.shards += 1;
        stats.short_segments += short;
        stats.segments += wins.iter().map(|w| segment_ids[kept[w.0]]).collect::<std::collections::BTreeSet<_>>().len();
        stats.episodes += write_windows(&shard, &kept, &wins, &states, out, split, stats.episodes, p)?;
        tracing::info!("{}: {} episodes so far", shard.video.display(), stats.episodes);
    }
    Ok(stats)
}

/// Decodes a shard once, front to back, writing each window as an episode as soon as its
/// last frame arrives; only one window of frames is ever held.
fn write_windows(
    shard: &Shard,
    kept: &[usize],
    wins: &[(usize, usize)],
    states: &[f32],
    out: &Path,
    split: &str,
    first: usize,
    p: &Import1x,
) -> Result<usize, DataError> {
    let mut decoder = Decoder::open(&shard.video, p.size)?;
    let mut frame_index = 0;
    let mut written = 0;
    for &(a, b) in wins {
        let mut frames = Vec::with_capacity((b - a) * p.size * p.size * 3);
        for &source in &kept[a..b] {
            // Skip to the source frame this subsampled position pairs with.
            let frame = loop {
                let Some(f) = decoder.next()? else {
                    return Err(decoder.failure(format!("has {frame_index} frames, but its segment indices need frame {source}")));
                };
                frame_index += 1;
                if frame_index - 1 == source {
                    break f;
                }
            };
            frames.extend_from_slice(&frame);
        }
        let rows: Vec<f32> = kept[a..b].iter().flat_map(|&i| states[i * STATE_DIM..(i + 1) * STATE_DIM].iter().copied()).collect();
        // The robot state is the 1X action signal (as in the paper's 1X setting).
        let ep = Episode { len: b - a, height: p.size, width: p.size, frames, action_dim: STATE_DIM, actions: rows, rewards: None, tracks: None };
        let path = out.join(format!("{split}_eps_{:08}.npz", first + written));
        let tmp = path.with_extension("npz.tmp");
        let bytes = ep.to_npz().map_err(|source| DataError::Io { path: path.clone(), source })?;
        std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, &path)).map_err(|source| DataError::Io { path: path.clone(), source })?;
        written += 1;
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_follow_algorithm_1() {
        let p = Import1x::default();
        // Segment 0: 50 frames (< 51, skipped); segment 1: 75 frames → windows of 30, 30, 15;
        // segment 2: 64 frames → 30, 30 (the last 4 frames are < 15, dropped).
        let ids: Vec<i32> = [(0, 50), (1, 75), (2, 64)].iter().flat_map(|&(s, n)| std::iter::repeat_n(s, n)).collect();
        let (w, short) = windows(&ids, &p);
        assert_eq!(short, 1);
        assert_eq!(w, vec![(50, 80), (80, 110), (110, 125), (125, 155), (155, 185)]);
    }
}
