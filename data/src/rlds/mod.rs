//! Open X-Embodiment as it is published: TFDS datasets in the RLDS layout, read without
//! TensorFlow.
//!
//! A dataset is a version folder holding `features.json` (the feature tree TFDS wrote) and
//! shards `<name>-<split>.tfrecord-XXXXX-of-YYYYY`, one episode per record. A record is a
//! `tf.train.Example` whose keys are the flattened feature names: `steps/observation/image`
//! holds one encoded image per step, `steps/action` (or `steps/action/world_vector`, ...) the
//! step-major flattened values, `steps/reward` one float per step. Which features make an
//! episode's frames, actions and rewards is data ([`sampo_config::RldsSpec`] in the
//! mixture), checked against `features.json` when the dataset is opened.

mod example;
mod image;
mod tfrecord;

use std::collections::BTreeMap;

use sampo_config::RldsSpec;
use serde_json::Value;

pub use example::{encode_example, parse_example, FeatureValues, Features, WireError};
pub use image::{decode_rgb, Rgb};
pub use tfrecord::{framed_len, read_record, records, write_record, RecordError, RecordSpan};

use crate::Episode;

/// One leaf of a `features.json` tree.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureSpec {
    /// `Image`, `Tensor`, `Scalar`, `Text`, ... (TFDS's class name).
    pub class: String,
    /// `uint8`, `float32`, `bool`, ... (empty for text).
    pub dtype: String,
    /// Per-step shape; −1 where unknown.
    pub shape: Vec<i64>,
}

/// The leaves of a `features.json` under `steps/`, by name relative to it
/// (`observation/image`, `action/world_vector`, `reward`, ...).
pub fn step_features(features_json: &str) -> Result<BTreeMap<String, FeatureSpec>, String> {
    let root: Value = serde_json::from_str(features_json).map_err(|e| format!("features.json: {e}"))?;
    let steps = root
        .pointer("/featuresDict/features/steps/sequence/feature")
        .ok_or("features.json: no `steps` sequence (not an RLDS dataset)")?;
    let mut out = BTreeMap::new();
    collect_leaves(steps, "", &mut out);
    Ok(out)
}

fn collect_leaves(node: &Value, name: &str, out: &mut BTreeMap<String, FeatureSpec>) {
    if let Some(children) = node.pointer("/featuresDict/features").and_then(Value::as_object) {
        for (key, child) in children {
            collect_leaves(child, &if name.is_empty() { key.clone() } else { format!("{name}/{key}") }, out);
        }
        return;
    }
    let class = node["pythonClassName"].as_str().unwrap_or_default().rsplit('.').next().unwrap_or_default().to_string();
    let body = node.get("image").or_else(|| node.get("tensor")).unwrap_or(&Value::Null);
    let shape = body
        .pointer("/shape/dimensions")
        .and_then(Value::as_array)
        .map(|dims| dims.iter().map(|d| d.as_str().and_then(|s| s.parse().ok()).or_else(|| d.as_i64()).unwrap_or(-1)).collect())
        .unwrap_or_default();
    let dtype = body["dtype"].as_str().unwrap_or_default().to_string();
    out.insert(name.to_string(), FeatureSpec { class, dtype, shape });
}

/// Columns `columns` of the `width` values feature `key` holds per step.
#[derive(Debug, Clone, PartialEq)]
struct ActionPart {
    key: String,
    width: usize,
    columns: std::ops::Range<usize>,
}

/// `name` or `name[a:b]` (Python slice bounds, either may be negative or absent) of a
/// feature `width` values wide: the name and the columns taken.
fn parse_part(part: &str, width: usize) -> Result<(&str, std::ops::Range<usize>), String> {
    let Some((name, rest)) = part.split_once('[') else { return Ok((part, 0..width)) };
    let slice = rest.strip_suffix(']').ok_or_else(|| format!("action part `{part}`: expected name[start:end]"))?;
    let bound = |b: &str, default: usize| -> Result<usize, String> {
        if b.trim().is_empty() {
            return Ok(default);
        }
        let i: i64 = b.trim().parse().map_err(|_| format!("action part `{part}`: `{b}` is not an index"))?;
        Ok(if i < 0 { (width as i64 + i).max(0) as usize } else { (i as usize).min(width) })
    };
    let (a, b) = slice.split_once(':').ok_or_else(|| format!("action part `{part}`: expected name[start:end]"))?;
    let (start, end) = (bound(a, 0)?, bound(b, width)?);
    if start >= end {
        return Err(format!("action part `{part}` takes no columns of {width}"));
    }
    Ok((name, start..end))
}

/// Where a dataset's episodes come from in each record: checked once against its
/// `features.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct RldsLayout {
    /// Record key of the camera, `steps/<image>`.
    image: String,
    /// The action's parts: record key, its width per step, and the columns taken.
    action: Vec<ActionPart>,
    /// Record key of the reward, when the dataset has one.
    reward: Option<String>,
}

impl RldsLayout {
    /// Checks `spec` against the dataset's features: the camera is an image, each action
    /// part a numeric tensor of known shape, the reward a scalar.
    pub fn new(spec: &RldsSpec, features: &BTreeMap<String, FeatureSpec>) -> Result<Self, String> {
        let find = |name: &str| {
            features.get(name).ok_or_else(|| {
                let known: Vec<&str> = features.keys().map(String::as_str).collect();
                format!("no step feature `{name}` (features.json has {})", known.join(", "))
            })
        };
        let camera = find(&spec.image)?;
        if camera.class != "Image" || camera.dtype != "uint8" {
            return Err(format!("`{}` is a {} of {}, not a uint8 Image", spec.image, camera.class, camera.dtype));
        }
        let mut action = Vec::with_capacity(spec.action.len());
        for part in &spec.action {
            let f = find(parse_part(part, 0)?.0)?;
            if !numeric(&f.dtype) || f.shape.iter().any(|&d| d < 0) {
                return Err(format!("action part `{part}` is {} {:?}: not a numeric tensor of known shape", f.dtype, f.shape));
            }
            let width = f.shape.iter().product::<i64>() as usize;
            let (name, columns) = parse_part(part, width)?;
            action.push(ActionPart { key: format!("steps/{name}"), width, columns });
        }
        let reward = match &spec.reward {
            Some(name) => Some(name.as_str()),
            None => features.contains_key("reward").then_some("reward"),
        };
        if let Some(name) = reward {
            let f = find(name)?;
            if !numeric(&f.dtype) || !f.shape.is_empty() {
                return Err(format!("reward `{name}` is {} {:?}: not a numeric scalar", f.dtype, f.shape));
            }
        }
        Ok(RldsLayout { image: format!("steps/{}", spec.image), action, reward: reward.map(|r| format!("steps/{r}")) })
    }

    /// Record key of the camera (what a cached shard index was counted by).
    pub fn camera(&self) -> &str {
        &self.image
    }

    /// Action width per step.
    pub fn action_dim(&self) -> usize {
        self.action.iter().map(|p| p.columns.len()).sum()
    }

    /// Steps of a record's episode (its camera's image count), without decoding anything.
    pub fn steps(&self, features: &Features) -> Result<usize, String> {
        match features.get(&self.image) {
            Some(FeatureValues::Bytes(images)) if !images.is_empty() => Ok(images.len()),
            Some(FeatureValues::Bytes(_)) => Err("an episode with no steps".into()),
            Some(_) => Err(format!("`{}` holds numbers, not encoded images", self.image)),
            None => Err(format!("no `{}` in the record", self.image)),
        }
    }

    /// The episode a record holds, its first `max_len` steps (at least one, all where it has
    /// fewer): their frames decoded, actions assembled. A clip needs the steps up to its last
    /// only; the frames after it stay encoded, so a step whose image does not decode fails
    /// only the clips that reach it (the record's checksums cover its bytes, not whether they
    /// decode; indexing decodes nothing).
    pub fn episode(&self, features: &Features, max_len: usize) -> Result<Episode, String> {
        let steps = self.steps(features)?;
        let len = max_len.clamp(1, steps);
        let Some(FeatureValues::Bytes(images)) = features.get(&self.image) else { unreachable!("checked by steps") };
        let mut frames = Vec::new();
        let (mut height, mut width) = (0, 0);
        for (t, encoded) in images.iter().take(len).enumerate() {
            let rgb = decode_rgb(encoded).map_err(|e| format!("`{}` step {t}: {e}", self.image))?;
            if t == 0 {
                (height, width) = (rgb.height, rgb.width);
                frames.reserve(len * height * width * 3);
            } else if (rgb.height, rgb.width) != (height, width) {
                return Err(format!("`{}` step {t}: {}×{}, step 0 was {height}×{width}", self.image, rgb.height, rgb.width));
            }
            frames.extend_from_slice(&rgb.bytes);
        }
        let parts: Vec<Vec<f32>> = self.action.iter().map(|p| numbers(features, &p.key, steps * p.width)).collect::<Result<_, _>>()?;
        let action_dim = self.action_dim();
        let mut actions = Vec::with_capacity(len * action_dim);
        for t in 0..len {
            for (values, p) in parts.iter().zip(&self.action) {
                actions.extend_from_slice(&values[t * p.width..][p.columns.clone()]);
            }
        }
        let rewards = self.reward.as_ref().map(|key| numbers(features, key, steps)).transpose()?.map(|mut r| {
            r.truncate(len);
            r
        });
        Ok(Episode { frames, len, height, width, actions, action_dim, rewards, tracks: None })
    }
}

fn numeric(dtype: &str) -> bool {
    dtype.starts_with("float") || dtype.starts_with("int") || dtype.starts_with("uint") || dtype == "bool"
}

/// Feature `key` as exactly `want` floats (integers and booleans converted).
fn numbers(features: &Features, key: &str, want: usize) -> Result<Vec<f32>, String> {
    let values: Vec<f32> = match features.get(key) {
        Some(FeatureValues::Floats(v)) => v.clone(),
        Some(FeatureValues::Ints(v)) => v.iter().map(|&i| i as f32).collect(),
        Some(FeatureValues::Bytes(_)) => return Err(format!("`{key}` holds bytes, not numbers")),
        None => return Err(format!("no `{key}` in the record")),
    };
    if values.len() != want {
        return Err(format!("`{key}` has {} values, expected {want}", values.len()));
    }
    Ok(values)
}

/// The split a shard belongs to, from its name `<name>-<split>.tfrecord-XXXXX-of-YYYYY`.
pub fn shard_split(file: &str) -> Option<&str> {
    let (stem, _) = file.split_once(".tfrecord-")?;
    stem.rsplit_once('-').map(|(_, split)| split)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_parts_take_python_slices() {
        assert_eq!(parse_part("action", 7).unwrap(), ("action", 0..7));
        assert_eq!(parse_part("action[:3]", 8).unwrap(), ("action", 0..3));
        assert_eq!(parse_part("action[-8:-2]", 15).unwrap(), ("action", 7..13));
        assert_eq!(parse_part("action[-1:]", 5).unwrap(), ("action", 4..5));
        assert_eq!(parse_part("action/future/xyz_residual[:3]", 30).unwrap(), ("action/future/xyz_residual", 0..3));
        assert!(parse_part("action[3:3]", 7).is_err());
        assert!(parse_part("action[a:]", 7).is_err());
        assert!(parse_part("action[:3", 7).is_err(), "an unclosed slice is refused, not read as the whole feature");
    }

    #[test]
    fn shard_names_give_their_split() {
        assert_eq!(shard_split("fractal20220817_data-train.tfrecord-00003-of-01024"), Some("train"));
        assert_eq!(shard_split("bc_z-val.tfrecord-00000-of-00001"), Some("val"));
        assert_eq!(shard_split("dataset_info.json"), None);
    }
}
