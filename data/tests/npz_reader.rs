//! The `.npz` episode reader on files numpy wrote: a prefix of a real episode, arrays stored
//! in Fortran order, and flipped bytes that only the zip entries' checksums can reveal.
//! Expected numbers were computed offline with numpy (`fixtures/npz/make_fixture.py` and
//! `np.load(f)['image'][:10].astype(np.int64).sum()` on the Meta-World episode).

use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

use sampo_data::Episode;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/npz").join(name)).unwrap()
}

fn metaworld_episode() -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/metaworld-mini/metaworld_push_v3/train_eps_00000001.npz");
    std::fs::read(path).expect("../shared/data/metaworld-mini is beside the checkout")
}

fn sum(values: &[u8]) -> u64 {
    values.iter().map(|&b| b as u64).sum()
}

/// The first 10 of 32 frames, and every array cut with them.
#[test]
fn a_prefix_is_the_episode_cut_after_its_frames() {
    let bytes = metaworld_episode();
    let name = Path::new("push.npz");
    let prefix = Episode::from_npz_prefix(&bytes, name, 10).unwrap();
    assert_eq!((prefix.len, prefix.height, prefix.width, prefix.action_dim), (10, 64, 64, 4));
    assert_eq!(sum(&prefix.frames), 13_477_686);
    let actions: f64 = prefix.actions.iter().map(|&a| a as f64).sum();
    assert!((actions - -1.4895349021535367).abs() < 1e-5, "{actions}");
    let rewards: f64 = prefix.rewards.as_ref().unwrap().iter().map(|&r| r as f64).sum();
    assert!((rewards - 35.38374452292919).abs() < 1e-4, "{rewards}");

    let whole = Episode::from_npz(&bytes, name).unwrap();
    assert_eq!(prefix.frames[..], whole.frames[..prefix.frames.len()]);
    assert_eq!(Episode::from_npz_prefix(&bytes, name, 1000).unwrap(), whole, "a prefix longer than the episode is all of it");
}

/// Stored point tracks and their confidences are cut with the frames.
#[test]
fn a_prefix_cuts_the_tracks_too() {
    use sampo_data::synth::{synth_episode, SynthSpec};
    let mut ep = synth_episode(5, &SynthSpec { frames: 6, size: 16, action_dim: 2, blocks: 1 });
    let points: Vec<f32> = (0..6 * 3 * 2).map(|i| i as f32).collect();
    let conf: Vec<f32> = (0..6 * 3).map(|i| i as f32 / 18.0).collect();
    ep.tracks = Some(sampo_data::StoredTracks { n: 3, points: points.clone(), conf: conf.clone() });
    let bytes = ep.to_npz().unwrap();
    let prefix = Episode::from_npz_prefix(&bytes, "tracked.npz".as_ref(), 4).unwrap();
    let tracks = prefix.tracks.unwrap();
    assert_eq!((prefix.len, tracks.n), (4, 3));
    assert_eq!((&tracks.points[..], &tracks.conf[..]), (&points[..4 * 3 * 2], &conf[..4 * 3]));
    assert_eq!(prefix.actions[..], ep.actions[..4 * 2]);
}

/// numpy saves an F-contiguous array (a transposed one, say) in Fortran order; its frames
/// and actions come out as from the same arrays saved in C order.
#[test]
fn fortran_order_arrays_read_as_their_c_order_twins() {
    let fortran = Episode::from_npz(&fixture("fortran_order_episode.npz"), "f.npz".as_ref()).unwrap();
    let c = Episode::from_npz(&fixture("c_order_episode.npz"), "c.npz".as_ref()).unwrap();
    assert_eq!(fortran, c);
    assert_eq!((c.len, c.height, c.width), (5, 6, 7));
    assert_eq!(sum(&c.frames), 78_258);
    assert_eq!(c.frame(3)[(2 * 7 + 4) * 3..][..3], [50, 32, 44]);
    assert_eq!(c.actions[3 * 2..][..2], [-0.19728422, -1.1140672]);
    let prefix = Episode::from_npz_prefix(&fixture("fortran_order_episode.npz"), "f.npz".as_ref(), 2).unwrap();
    assert_eq!((prefix.len, sum(&prefix.frames)), (2, 31_034));
}

/// `np.savez` stores arrays uncompressed: a flipped pixel byte still parses, and only the
/// entry's CRC-32 tells. A whole read checks it; a prefix read short of the byte never sees it.
#[test]
fn a_flipped_pixel_in_a_stored_npz_fails_its_checksum() {
    let c = Episode::from_npz(&fixture("c_order_episode.npz"), "c.npz".as_ref()).unwrap();
    let mut stored = stored_npz(&c);
    let last_pixel = find(&stored, c.frame(4)).unwrap() + c.frame(4).len() - 1;
    assert_eq!(Episode::from_npz(&stored, "ok.npz".as_ref()).unwrap(), c, "unflipped, it reads");
    stored[last_pixel] ^= 0x40;
    let err = Episode::from_npz(&stored, "flipped.npz".as_ref()).unwrap_err().to_string();
    assert!(err.starts_with("flipped.npz: ") && err.contains("checksum"), "{err}");
    let prefix = Episode::from_npz_prefix(&stored, "flipped.npz".as_ref(), 4).unwrap();
    assert_eq!(prefix.frames[..], c.frames[..prefix.frames.len()]);
}

/// The same for a float array: a flipped low mantissa bit of the last action keeps every value
/// finite, and only the checksum tells.
#[test]
fn a_flipped_action_byte_in_a_stored_npz_fails_its_checksum() {
    let c = Episode::from_npz(&fixture("c_order_episode.npz"), "c.npz".as_ref()).unwrap();
    let actions: Vec<u8> = c.actions.iter().flat_map(|a| a.to_le_bytes()).collect();
    let mut stored = stored_npz(&c);
    let last_mantissa = find(&stored, &actions).unwrap() + actions.len() - 4;
    stored[last_mantissa] ^= 0x01;
    let err = Episode::from_npz(&stored, "flipped.npz".as_ref()).unwrap_err().to_string();
    assert!(err.starts_with("flipped.npz: ") && err.contains("action: ") && err.contains("checksum"), "{err}");
}

/// An image header claiming far more frames than the file holds (or more bytes than memory
/// can address) is a named error, not an allocation of what it claims.
#[test]
fn an_image_shape_beyond_its_bytes_is_corrupt() {
    let c = Episode::from_npz(&fixture("c_order_episode.npz"), "c.npz".as_ref()).unwrap();
    for len in [1 << 40, usize::MAX / 8] {
        let claimed = Episode { len, ..c.clone() };
        let err = Episode::from_npz(&stored_npz(&claimed), "huge.npz".as_ref()).unwrap_err();
        assert!(matches!(err, sampo_data::DataError::Corrupt { .. }) && err.to_string().starts_with("huge.npz: "), "{err}");
    }
}

/// `ep`'s image and action as `np.savez` writes them: `.npy` entries, stored, not deflated.
fn stored_npz(ep: &Episode) -> Vec<u8> {
    let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let options = zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let npy = |descr: &str, shape: String, data: &[u8]| {
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({shape}), }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(data);
        out
    };
    let image = npy("|u1", format!("{}, {}, {}, 3", ep.len, ep.height, ep.width), &ep.frames);
    let actions: Vec<u8> = ep.actions.iter().flat_map(|a| a.to_le_bytes()).collect();
    let action = npy("<f4", format!("{}, {}", ep.len, ep.action_dim), &actions);
    for (name, data) in [("image.npy", image), ("action.npy", action)] {
        zip.start_file(name, options).unwrap();
        zip.write_all(&data).unwrap();
    }
    zip.finish().unwrap().into_inner()
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}
