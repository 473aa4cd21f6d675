//! The exact-resume train state: flat f32 buffers plus JSON metadata, in one safetensors file.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use crate::CheckpointError;

/// Named flat f32 buffers (master weights, optimiser moments) and a JSON description.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Buffers by name, e.g. `master`, `adam_m`, `adam_v`.
    #[serde(skip)]
    pub buffers: Vec<(String, Vec<f32>)>,
    /// Step, config, parameter layout, RNG, data position: whatever the trainer records.
    pub meta: serde_json::Value,
}

impl TrainState {
    /// Serialises to safetensors bytes (buffers as 1-D f32, `meta` in the header).
    pub fn to_bytes(&self) -> Vec<u8> {
        let views: Vec<(String, TensorView<'_>)> = self
            .buffers
            .iter()
            .map(|(name, v)| (name.clone(), TensorView::new(Dtype::F32, vec![v.len()], f32_bytes(v)).expect("consistent view")))
            .collect();
        let meta = HashMap::from([("meta".to_string(), self.meta.to_string())]);
        safetensors::serialize(views, &Some(meta)).expect("f32 buffers serialise")
    }

    /// Reads what [`TrainState::to_bytes`] wrote.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, CheckpointError> {
        let content = |message: String| CheckpointError::Content { path: path.to_path_buf(), message };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| content(e.to_string()))?;
        let meta_text = header.metadata().as_ref().and_then(|m| m.get("meta")).ok_or_else(|| content("no `meta` in header".into()))?;
        let meta = serde_json::from_str(meta_text).map_err(|e| content(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| content(e.to_string()))?;
        let mut names: Vec<String> = st.names().into_iter().cloned().collect();
        names.sort();
        let buffers = names
            .into_iter()
            .map(|name| {
                let t = st.tensor(&name).map_err(|e| content(e.to_string()))?;
                if t.dtype() != Dtype::F32 {
                    return Err(content(format!("{name}: expected F32, found {:?}", t.dtype())));
                }
                let v = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                Ok((name, v))
            })
            .collect::<Result<_, _>>()?;
        Ok(TrainState { buffers, meta })
    }

    /// The buffer called `name`.
    pub fn buffer(&self, name: &str) -> Option<&[f32]> {
        self.buffers.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }
}

/// The little-endian bytes of an f32 buffer, borrowed (no per-element copy).
fn f32_bytes(v: &[f32]) -> &[u8] {
    #[cfg(target_endian = "big")]
    compile_error!("checkpoints are written little-endian; add a byte-swapping path for big-endian hosts");
    // SAFETY: f32 has no padding or invalid bit patterns; u8 has alignment 1; the length is
    // the buffer's size in bytes.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), std::mem::size_of_val(v)) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_bitwise() {
        let s = TrainState {
            buffers: vec![("adam_m".into(), vec![1.5, -0.0, f32::MIN_POSITIVE]), ("master".into(), vec![0.1, 0.2])],
            meta: serde_json::json!({"step": 7, "layout": [["a.weight", [2]]]}),
        };
        let back = TrainState::from_bytes(&s.to_bytes(), "x".as_ref()).unwrap();
        assert_eq!(back.meta, s.meta);
        assert_eq!(back.buffer("master").unwrap().iter().map(|x| x.to_bits()).collect::<Vec<_>>(), vec![0.1f32.to_bits(), 0.2f32.to_bits()]);
        assert_eq!(back.buffer("adam_m").unwrap()[1].to_bits(), (-0.0f32).to_bits());
    }
}
