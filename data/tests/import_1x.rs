//! `sampo-data import-1x` on a raw shard made here with ffmpeg (lossless RGB H.264): the
//! segments and windows of Algorithm 1, frames paired with their own states, RGB order.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use sampo_data::import_1x::{import_split, Import1x, STATE_DIM};
use sampo_data::read_episode;

const SIZE: usize = 32;

/// Source frame `i` is flat colour R = i mod 256, G = 40·(i / 256), B = 200: its index can
/// be read back from any pixel, and R ≠ B tells RGB from BGR.
fn colour(i: usize) -> [u8; 3] {
    [(i % 256) as u8, (40 * (i / 256)) as u8, 200]
}

fn write_shard(dir: &Path, shard: usize, segments: &[(i32, usize)]) {
    let n: usize = segments.iter().map(|s| s.1).sum();
    std::fs::create_dir_all(dir.join("videos")).unwrap();
    let mut ffmpeg = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", &format!("{SIZE}x{SIZE}"), "-r", "30", "-i", "-"])
        .args(["-c:v", "libx264rgb", "-qp", "0", "-pix_fmt", "rgb24"])
        .arg(dir.join(format!("videos/video_{shard}.mp4")))
        .stdin(Stdio::piped())
        .spawn()
        .expect("ffmpeg (installed by scripts/setup.sh)");
    let mut stdin = ffmpeg.stdin.take().unwrap();
    for i in 0..n {
        let px = colour(i);
        stdin.write_all(&px.repeat(SIZE * SIZE)).unwrap();
    }
    drop(stdin);
    assert!(ffmpeg.wait().unwrap().success());
    let ids: Vec<u8> = segments.iter().flat_map(|&(s, len)| std::iter::repeat_n(s, len)).flat_map(i32::to_le_bytes).collect();
    std::fs::write(dir.join(format!("segment_idx_{shard}.bin")), ids).unwrap();
    let states: Vec<u8> = (0..n).flat_map(|i| (0..STATE_DIM).map(move |k| (i * 100 + k) as f32)).flat_map(f32::to_le_bytes).collect();
    std::fs::write(dir.join(format!("states_{shard}.bin")), states).unwrap();
}

#[test]
fn segments_windows_alignment_and_rgb() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("train_v2.0");
    // At 15 fps (every 2nd frame): segment 7 → 50 frames (< 51, skipped); segment 8 → 80
    // frames → windows 30, 30, 20; segment 9 → 5 frames (skipped).
    write_shard(&raw, 0, &[(7, 100), (8, 160), (9, 10)]);
    let out = tmp.path().join("data/1x");
    let p = Import1x { fps: 15, size: SIZE, ..Import1x::default() };
    let stats = import_split(&raw, &out, "train", &p).unwrap();
    assert_eq!((stats.shards, stats.segments, stats.short_segments, stats.episodes), (1, 1, 2, 3));
    let mut source = 100; // the first source frame of segment 8
    for (e, len) in [30, 30, 20].into_iter().enumerate() {
        let ep = read_episode(&out.join(format!("train_eps_{e:08}.npz"))).unwrap();
        assert_eq!((ep.len, ep.height, ep.width, ep.action_dim), (len, SIZE, SIZE, STATE_DIM));
        for t in 0..len {
            assert_eq!(&ep.frame(t)[..3], &colour(source), "episode {e} frame {t} is source frame {source}, in RGB order");
            assert_eq!(ep.actions[t * STATE_DIM], (source * 100) as f32, "its state is the same source frame's");
            source += 2;
        }
    }
}

#[test]
fn broken_inputs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("val");
    write_shard(&raw, 3, &[(1, 60)]);
    let p = Import1x { size: SIZE, ..Import1x::default() };
    // States of the wrong length.
    std::fs::write(raw.join("states_3.bin"), [0u8; 8]).unwrap();
    let err = import_split(&raw, &tmp.path().join("o"), "test", &p).unwrap_err().to_string();
    assert!(err.contains("states_3.bin") && err.contains("[60, 25]"), "{err}");
    // Segment indices that need more frames than the video has.
    write_shard(&raw, 3, &[(1, 60)]);
    let ids: Vec<u8> = std::iter::repeat_n(1i32, 90).flat_map(i32::to_le_bytes).collect();
    std::fs::write(raw.join("segment_idx_3.bin"), ids).unwrap();
    let states: Vec<u8> = std::iter::repeat_n(0u8, 90 * STATE_DIM * 4).collect();
    std::fs::write(raw.join("states_3.bin"), states).unwrap();
    let err = import_split(&raw, &tmp.path().join("o"), "test", &p).unwrap_err().to_string();
    assert!(err.contains("video_3.mp4: has 60 frames, but its segment indices need frame 60"), "{err}");
    // Not a video at all.
    std::fs::write(raw.join("videos/video_3.mp4"), b"not a video").unwrap();
    let err = import_split(&raw, &tmp.path().join("o"), "test", &p).unwrap_err().to_string();
    assert!(err.contains("video_3.mp4") && err.contains("ffmpeg"), "{err}");
    // A missing states file.
    std::fs::remove_file(raw.join("states_3.bin")).unwrap();
    let err = import_split(&raw, &tmp.path().join("o"), "test", &p).unwrap_err().to_string();
    assert!(err.contains("shard 3 has no states_3.bin"), "{err}");
}
