//! What `model.safetensors` says about itself in its header: the stage, the step and the
//! configs that rebuild the module, so an evaluator needs nothing but the file.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use sampo_config::{Stage, TokenizerConfig, TransformerConfig};
use serde::de::DeserializeOwned;

use crate::CheckpointError;

/// The header metadata of a checkpoint's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelMeta {
    /// Which model the file holds.
    pub stage: Stage,
    /// Optimiser steps it was trained for.
    pub step: u64,
    /// The tokenizer (the model itself, or the one the transformer was trained over).
    pub tokenizer: TokenizerConfig,
    /// The transformer, for a transformer checkpoint.
    pub transformer: Option<TransformerConfig>,
    /// For a transformer, the sha256 of the tokenizer weights (`model.safetensors`) it was
    /// trained over: a tokenizer retrained with the same config gives other codes, which
    /// only this tells apart.
    pub tokenizer_sha256: Option<String>,
}

const STAGE: &str = "stage";
const STEP: &str = "step";
const TOKENIZER: &str = "tokenizer_config";
const TRANSFORMER: &str = "transformer_config";
const TOKENIZER_SHA256: &str = "tokenizer_sha256";

impl ModelMeta {
    /// As safetensors header strings (Python reads them with `safe_open(...).metadata()`).
    pub fn header(&self) -> HashMap<String, String> {
        let mut header = HashMap::from([
            (STAGE.to_string(), self.stage.name().to_string()),
            (STEP.to_string(), self.step.to_string()),
            (TOKENIZER.to_string(), json(&self.tokenizer)),
        ]);
        if let Some(t) = &self.transformer {
            header.insert(TRANSFORMER.to_string(), json(t));
        }
        if let Some(sha) = &self.tokenizer_sha256 {
            header.insert(TOKENIZER_SHA256.to_string(), sha.clone());
        }
        header
    }

    /// Reads the header of the safetensors file at `path` (not its tensors).
    pub fn read(path: &Path) -> Result<Self, CheckpointError> {
        let header = read_metadata(path)?;
        let field = |key: &str| header.get(key).map(String::as_str);
        let content = |message: String| CheckpointError::Content { path: path.to_path_buf(), message };
        let parse = |key: &str| -> Result<Option<serde_json::Value>, CheckpointError> {
            field(key).map(|text| serde_json::from_str(text).map_err(|e| content(format!("metadata {key}: {e}")))).transpose()
        };
        let missing = |key: &str| content(format!("no {key} in its metadata (not a SAMPO checkpoint?)"));
        let required = |key: &str| parse(key)?.ok_or_else(|| missing(key));
        let stage = field(STAGE).ok_or_else(|| missing(STAGE))?;
        let stage = typed(serde_json::Value::String(stage.to_string()), STAGE, path)?;
        Ok(ModelMeta {
            stage,
            step: field(STEP).and_then(|s| s.parse().ok()).unwrap_or(0),
            tokenizer: typed(required(TOKENIZER)?, TOKENIZER, path)?,
            transformer: parse(TRANSFORMER)?.map(|v| typed(v, TRANSFORMER, path)).transpose()?,
            tokenizer_sha256: field(TOKENIZER_SHA256).map(str::to_string),
        })
    }

    /// The transformer config, or an error naming the file when it holds none.
    pub fn transformer(&self, path: &Path) -> Result<&TransformerConfig, CheckpointError> {
        self.expect_stage(Stage::Transformer, path)?;
        self.transformer
            .as_ref()
            .ok_or_else(|| CheckpointError::Incompatible { path: path.to_path_buf(), message: "a transformer checkpoint without its config".into() })
    }

    /// Refuses a tokenizer other than the one this transformer was trained over: `tokenizer`
    /// located, its weights checked against their manifest (a header from before the
    /// fingerprint checks nothing).
    pub fn expect_tokenizer(&self, tokenizer: &crate::Located) -> Result<(), CheckpointError> {
        let Some(want) = &self.tokenizer_sha256 else { return Ok(()) };
        let found = &tokenizer.model_sha256;
        if found == want {
            return Ok(());
        }
        let message = format!(
            "not the tokenizer the transformer was trained over (its weights' sha256 {found}, the transformer's header names {want}): retrained since?"
        );
        Err(CheckpointError::Incompatible { path: tokenizer.model_file(), message })
    }

    /// Refuses a checkpoint of another stage than `stage`, naming both.
    pub fn expect_stage(&self, stage: Stage, path: &Path) -> Result<(), CheckpointError> {
        if self.stage == stage {
            return Ok(());
        }
        let message = format!("a {} checkpoint, where a {}'s is needed", self.stage.name(), stage.name());
        Err(CheckpointError::Incompatible { path: path.to_path_buf(), message })
    }
}

fn typed<T: DeserializeOwned>(value: serde_json::Value, key: &str, path: &Path) -> Result<T, CheckpointError> {
    serde_json::from_value(value).map_err(|e| CheckpointError::Content { path: path.to_path_buf(), message: format!("metadata {key}: {e}") })
}

fn json<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_string(value).expect("configs serialise")
}

/// The string metadata in a safetensors header, read without reading the tensors.
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>, CheckpointError> {
    let io = |source| CheckpointError::Io { path: path.to_path_buf(), source };
    let content = |message: String| CheckpointError::Content { path: path.to_path_buf(), message };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(io)?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        return Err(content(format!("a {len}-byte safetensors header: not a safetensors file")));
    }
    let mut header = vec![0u8; len as usize];
    file.read_exact(&mut header).map_err(io)?;
    #[derive(serde::Deserialize)]
    struct Header {
        #[serde(rename = "__metadata__", default)]
        metadata: HashMap<String, String>,
    }
    let parsed: Header = serde_json::from_slice(&header).map_err(|e| content(format!("safetensors header: {e}")))?;
    Ok(parsed.metadata)
}
