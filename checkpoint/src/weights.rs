//! Module weights as bf16 safetensors with PyTorch names and layouts.

use std::path::Path;

use burn::module::Module;
use burn::store::{BurnToPyTorchAdapter, FloatCastAdapter, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::DType;

use crate::{CheckpointError, ModelMeta};

/// Serialises a module's weights: bf16, PyTorch layout (Linear `[out, in]`, norm `weight`/`bias`),
/// keys = module paths; `meta` goes into the safetensors header.
pub fn model_safetensors<M: Module>(module: &M, meta: &ModelMeta) -> Result<Vec<u8>, CheckpointError> {
    let content = |message: String| CheckpointError::Content { path: "model.safetensors".into(), message };
    let mut store = SafetensorsStore::from_bytes(None).with_to_adapter(BurnToPyTorchAdapter.chain(FloatCastAdapter::to(DType::BF16))).skip_enum_variants(true);
    for (k, v) in meta.header() {
        store = store.metadata(k, v);
    }
    module.save_into(&mut store).map_err(|e| content(e.to_string()))?;
    store.get_bytes().map_err(|e| content(e.to_string()))
}

/// Loads weights written by [`model_safetensors`] into `module` (cast to f32); every parameter
/// of the module must be present, and every tensor of the file must be used.
pub fn load_model<M: Module>(mut module: M, path: &Path) -> Result<M, CheckpointError> {
    let content = |message: String| CheckpointError::Content { path: path.to_path_buf(), message };
    let mut store = SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32))).skip_enum_variants(true);
    let result = module.load_from(&mut store).map_err(|e| content(e.to_string()))?;
    if !result.missing.is_empty() {
        let names: Vec<&str> = result.missing.iter().map(|(n, _)| n.as_str()).collect();
        return Err(content(format!("missing tensors: {}", names.join(", "))));
    }
    if !result.unused.is_empty() {
        return Err(content(format!("tensors that fit no parameter: {}", result.unused.join(", "))));
    }
    if !result.errors.is_empty() {
        return Err(content(format!("{:?}", result.errors)));
    }
    Ok(module)
}
