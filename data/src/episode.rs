//! One episode in the per-episode `.npz` layout the public iVideoGPT/SAMPO converters write:
//! `image` uint8 `[T, H, W, 3]`, `action` float `[T, A]`, optional `reward` float `[T]`, and
//! optional point tracks `tracks` float `[T, N, 2]` (pixel `x, y`) with `track_conf` `[T, N]`
//! (e.g. from CoTracker3 run offline).

use std::io::{Cursor, Read};
use std::path::Path;

use npyz::npz::{NpzArchive, NpzWriter};
use npyz::{Order, WriterBuilder};

use crate::DataError;

/// Frames, actions and optional rewards of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `[T, H, W, 3]` RGB, row-major.
    pub frames: Vec<u8>,
    /// Frame count `T`.
    pub len: usize,
    /// Frame height.
    pub height: usize,
    /// Frame width.
    pub width: usize,
    /// `[T, A]`: the action applied after each frame.
    pub actions: Vec<f32>,
    /// Action width `A`.
    pub action_dim: usize,
    /// `[T]` rewards, when recorded.
    pub rewards: Option<Vec<f32>>,
    /// Point tracks stored with the episode, when present.
    pub tracks: Option<StoredTracks>,
}

/// Tracks of `n` points over every frame of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTracks {
    /// Points per frame.
    pub n: usize,
    /// `[T, n, 2]` pixel positions `(x, y)` in the episode's resolution.
    pub points: Vec<f32>,
    /// `[T, n]` confidence in `[0, 1]` (1 where the file has no `track_conf`).
    pub conf: Vec<f32>,
}

impl Episode {
    /// RGB bytes of frame `t`.
    pub fn frame(&self, t: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.frames[t * n..(t + 1) * n]
    }

    /// Decodes an episode; `path` only names the file in errors.
    pub fn from_npz(bytes: &[u8], path: &Path) -> Result<Self, DataError> {
        Self::from_npz_prefix(bytes, path, usize::MAX)
    }

    /// Decodes the episode's first `max_len` frames (at least one, all of them where it has
    /// fewer): the episode cut after them, every array with it. A clip needs the frames up to
    /// its last only, so a C-order image is inflated that far (the small float arrays, and a
    /// Fortran-order image, are read whole). An array's checksum is checked where its read
    /// reaches the array's end; indexing reads every episode it has not seen whole.
    pub fn from_npz_prefix(bytes: &[u8], path: &Path, max_len: usize) -> Result<Self, DataError> {
        let corrupt = |e: std::io::Error| DataError::Corrupt { path: path.to_path_buf(), message: e.to_string() };
        let mut npz = NpzArchive::new(Cursor::new(bytes)).map_err(corrupt)?;
        let bad = |key: &str, expected: &str, found: String| DataError::BadArray {
            path: path.to_path_buf(),
            key: key.to_string(),
            expected: expected.to_string(),
            found,
        };

        let image = npz.by_name("image").map_err(corrupt)?.ok_or_else(|| bad("image", "uint8 [T,H,W,3]", "no such key".into()))?;
        let shape: Vec<usize> = image.shape().iter().map(|&d| d as usize).collect();
        let dtype = descr(&image.dtype());
        if dtype != "|u1" || shape.len() != 4 || shape[3] != 3 || shape[0] == 0 {
            return Err(bad("image", "uint8 [T,H,W,3] with T >= 1", format!("{dtype} {shape:?}")));
        }
        let (full_len, height, width) = (shape[0], shape[1], shape[2]);
        let len = max_len.clamp(1, full_len);
        let frames = read_image(image, [full_len, height, width], len, path)?;

        let action = npz.by_name("action").map_err(corrupt)?.ok_or_else(|| bad("action", "float [T,A]", "no such key".into()))?;
        let a_shape: Vec<usize> = action.shape().iter().map(|&d| d as usize).collect();
        if a_shape.len() != 2 || a_shape[0] != full_len {
            return Err(bad("action", &format!("float [{full_len},A]"), format!("{a_shape:?}")));
        }
        let action_dim = a_shape[1];
        let actions = first_rows(action, "action", action_dim, len, path)?;

        let rewards = match npz.by_name("reward").map_err(corrupt)? {
            None => None,
            Some(reward) => {
                let r_shape: Vec<usize> = reward.shape().iter().map(|&d| d as usize).collect();
                if r_shape != [full_len] {
                    return Err(bad("reward", &format!("float [{full_len}]"), format!("{r_shape:?}")));
                }
                Some(first_rows(reward, "reward", 1, len, path)?)
            }
        };
        // Proprioceptive states are not trained on, but a NaN there marks a broken recording.
        if let Some(state) = npz.by_name("state").map_err(corrupt)? {
            let width = state.shape().iter().skip(1).product::<u64>().max(1) as usize;
            finite(read_floats(state, "state", path)?, "state", width, path)?;
        }
        let points = match npz.by_name("tracks").map_err(corrupt)? {
            None => None,
            Some(tracks) => {
                let t_shape: Vec<usize> = tracks.shape().iter().map(|&d| d as usize).collect();
                if t_shape.len() != 3 || t_shape[0] != full_len || t_shape[2] != 2 {
                    return Err(bad("tracks", &format!("float [{full_len},N,2]"), format!("{t_shape:?}")));
                }
                Some((t_shape[1], first_rows(tracks, "tracks", 2 * t_shape[1], len, path)?))
            }
        };
        let tracks = match points {
            None => None,
            Some((n, points)) => {
                let conf = match npz.by_name("track_conf").map_err(corrupt)? {
                    None => vec![1.0; len * n],
                    Some(c) => {
                        let c_shape: Vec<usize> = c.shape().iter().map(|&d| d as usize).collect();
                        if c_shape != [full_len, n] {
                            return Err(bad("track_conf", &format!("float [{full_len},{n}]"), format!("{c_shape:?}")));
                        }
                        first_rows(c, "track_conf", n, len, path)?
                    }
                };
                Some(StoredTracks { n, points, conf })
            }
        };
        Ok(Episode { frames, len, height, width, actions, action_dim, rewards, tracks })
    }

    /// Encodes the episode as a deflated `.npz`.
    pub fn to_npz(&self) -> std::io::Result<Vec<u8>> {
        let mut npz = NpzWriter::new(Cursor::new(Vec::new()));
        let opts = || zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        let shape = [self.len as u64, self.height as u64, self.width as u64, 3];
        let mut w = npz.array::<u8>("image", opts())?.default_dtype().shape(&shape).begin_nd()?;
        w.extend(self.frames.iter().copied())?;
        w.finish()?;
        let shape = [self.len as u64, self.action_dim as u64];
        let mut w = npz.array::<f32>("action", opts())?.default_dtype().shape(&shape).begin_nd()?;
        w.extend(self.actions.iter().copied())?;
        w.finish()?;
        if let Some(rewards) = &self.rewards {
            let mut w = npz.array::<f32>("reward", opts())?.default_dtype().shape(&[self.len as u64]).begin_nd()?;
            w.extend(rewards.iter().copied())?;
            w.finish()?;
        }
        if let Some(t) = &self.tracks {
            let mut w = npz.array::<f32>("tracks", opts())?.default_dtype().shape(&[self.len as u64, t.n as u64, 2]).begin_nd()?;
            w.extend(t.points.iter().copied())?;
            w.finish()?;
            let mut w = npz.array::<f32>("track_conf", opts())?.default_dtype().shape(&[self.len as u64, t.n as u64]).begin_nd()?;
            w.extend(t.conf.iter().copied())?;
            w.finish()?;
        }
        Ok(npz.zip_writer().finish()?.into_inner())
    }
}

/// The first `len` frames of a `[T, H, W, 3]` uint8 image array in C order: one read of
/// their bytes (element by element, the inflater would run once per byte). An array numpy
/// stored in Fortran order (as it saves a transposed array) is read whole and reordered.
fn read_image<R: Read>(image: npyz::NpyFile<R>, [full_len, height, width]: [usize; 3], len: usize, path: &Path) -> Result<Vec<u8>, DataError> {
    let shape = [full_len, height, width, 3];
    let corrupt = |message: String| DataError::Corrupt { path: path.to_path_buf(), message: format!("image: {message}") };
    let order = image.order();
    let whole = len == full_len || order == Order::Fortran;
    let frame = height.checked_mul(width).and_then(|n| n.checked_mul(3));
    let want = frame.and_then(|f| f.checked_mul(if whole { full_len } else { len })).ok_or_else(|| corrupt(format!("shape {shape:?} overflows")))?;
    let mut bytes = read_bytes(&mut image.into_inner(), want, whole, &shape).map_err(corrupt)?;
    if order == Order::Fortran {
        bytes = fortran_to_c(&bytes, &shape);
        bytes.truncate(want / full_len * len);
    }
    Ok(bytes)
}

/// The first `want` bytes of an array entry's data, in one read. A whole read (`to_end`) then
/// asks for one more byte, which must not come: reaching the entry's end is what makes the
/// zip reader check its CRC-32, and `np.savez` stores arrays uncompressed, so nothing else
/// would notice a flipped byte. The buffer grows with what the file holds, not with what its
/// header claims, so a corrupt shape is an error rather than a huge allocation.
fn read_bytes(reader: &mut impl Read, want: usize, to_end: bool, shape: &[usize]) -> Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    reader.by_ref().take(want as u64).read_to_end(&mut bytes).map_err(|e| e.to_string())?;
    if bytes.len() < want {
        return Err(format!("{} of the {want} bytes its shape {shape:?} holds", bytes.len()));
    }
    if to_end && reader.read(&mut [0u8]).map_err(|e| e.to_string())? != 0 {
        return Err(format!("more bytes than its shape {shape:?} holds"));
    }
    Ok(bytes)
}

/// An array's elements from Fortran order (first index fastest) to C order (last fastest).
fn fortran_to_c<T: Copy>(values: &[T], shape: &[usize]) -> Vec<T> {
    let strides: Vec<usize> = shape
        .iter()
        .scan(1, |stride, &d| {
            let this = *stride;
            *stride *= d;
            Some(this)
        })
        .collect();
    let (mut index, mut offset) = (vec![0; shape.len()], 0);
    let mut out = Vec::with_capacity(values.len());
    for _ in 0..values.len() {
        out.push(values[offset]);
        // Step the C-order index, last axis first; an axis that wraps carries into the one before.
        for axis in (0..shape.len()).rev() {
            index[axis] += 1;
            offset += strides[axis];
            if index[axis] < shape[axis] {
                break;
            }
            index[axis] = 0;
            offset -= strides[axis] * shape[axis];
        }
    }
    out
}

/// numpy's dtype string without quotes, e.g. `<f4`.
fn descr(dtype: &npyz::DType) -> String {
    dtype.descr().trim_matches('\'').to_string()
}

/// Reads a float32 or float64 array (converters write either) whole, as f32 in C order.
fn read_floats<R: Read>(file: npyz::NpyFile<R>, key: &str, path: &Path) -> Result<Vec<f32>, DataError> {
    let corrupt = |message: String| DataError::Corrupt { path: path.to_path_buf(), message: format!("{key}: {message}") };
    let size: usize = match descr(&file.dtype()).as_str() {
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(DataError::BadArray { path: path.to_path_buf(), key: key.to_string(), expected: "float32 or float64".into(), found: other.to_string() })
        }
    };
    let shape: Vec<usize> = file.shape().iter().map(|&d| d as usize).collect();
    let want = shape.iter().try_fold(size, |n, &d| n.checked_mul(d)).ok_or_else(|| corrupt(format!("shape {shape:?} overflows")))?;
    let order = file.order();
    let bytes = read_bytes(&mut file.into_inner(), want, true, &shape).map_err(corrupt)?;
    let values: Vec<f32> = match size {
        4 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
        _ => bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
    };
    Ok(if order == Order::Fortran { fortran_to_c(&values, &shape) } else { values })
}

/// The first `rows` rows (of `width` values) of a float array, every value of which is
/// checked finite: a prefix of an episode keeps its arrays' first rows.
fn first_rows<R: Read>(file: npyz::NpyFile<R>, key: &str, width: usize, rows: usize, path: &Path) -> Result<Vec<f32>, DataError> {
    let mut values = finite(read_floats(file, key, path)?, key, width, path)?;
    values.truncate(rows.saturating_mul(width));
    Ok(values)
}

/// `values` if every one is finite, else the first offender by `[row, column]` (rows of `width`).
fn finite(values: Vec<f32>, key: &str, width: usize, path: &Path) -> Result<Vec<f32>, DataError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(values),
        Some(i) => Err(DataError::BadArray {
            path: path.to_path_buf(),
            key: key.to_string(),
            expected: "finite values".into(),
            found: format!("{} at [{}, {}]", values[i], i / width.max(1), i % width.max(1)),
        }),
    }
}

/// Reads an episode file from a local path.
pub fn read_episode(path: &Path) -> Result<Episode, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io { path: path.to_path_buf(), source })?;
    Episode::from_npz(&bytes, path)
}
