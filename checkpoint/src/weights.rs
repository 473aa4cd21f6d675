//! Module weights as bf16 safetensors with PyTorch names and layouts.

use std::path::Path;

use burn::module::Module;
use burn::store::{ApplyError, BurnToPyTorchAdapter, FloatCastAdapter, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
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
    // The store's own checks off: they fail with every tensor's debug line; the structured
    // result below says the same in one line.
    let mut store = SafetensorsStore::from_file(path)
        .with_from_adapter(PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32)))
        .skip_enum_variants(true)
        .validate(false)
        .allow_partial(true);
    let result = module.load_from(&mut store).map_err(|e| content(e.to_string()))?;
    // One line, however many tensors differ (a checkpoint of another structure differs in
    // most of them); the whole lists go to the debug log.
    let incompatible = |message: String| CheckpointError::Incompatible { path: path.to_path_buf(), message };
    let structure = "the model's structure differs from the checkpoint's (another config, or a checkpoint from before a change to the model)";
    if !result.missing.is_empty() || !result.unused.is_empty() {
        tracing::debug!("{}: missing {:?}; fitting no parameter {:?}", path.display(), result.missing, result.unused);
        let missing: Vec<&str> = result.missing.iter().map(|(n, _)| n.as_str()).collect();
        let (names, what) = if missing.is_empty() { (result.unused.iter().map(String::as_str).collect(), "fit no parameter") } else { (missing, "missing") };
        return Err(incompatible(format!("{structure}: {} {what}", count_and_first_three(&names))));
    }
    // A tensor of another shape is another config's model (a wider one, another codebook),
    // not a damaged file: named with both shapes, as the user must fix the config.
    let mismatched: Vec<String> = result
        .errors
        .iter()
        .filter_map(|e| match e {
            ApplyError::ShapeMismatch { path, expected, found } => {
                Some(format!("{path} {} here, {} in the checkpoint", dims(expected.as_slice()), dims(found.as_slice())))
            }
            _ => None,
        })
        .collect();
    if !mismatched.is_empty() {
        let shapes = "tensors of another shape than this model's (another config)";
        return Err(incompatible(format!("{shapes}: {}", count_and_first_three(&mismatched.iter().map(String::as_str).collect::<Vec<_>>()))));
    }
    if !result.errors.is_empty() {
        let errors: Vec<String> = result.errors.iter().map(|e| format!("{e:?}")).collect();
        return Err(content(format!("tensors that do not load: {}", count_and_first_three(&errors.iter().map(String::as_str).collect::<Vec<_>>()))));
    }
    Ok(module)
}

/// `4×32×3×3`.
fn dims(shape: &[usize]) -> String {
    shape.iter().map(usize::to_string).collect::<Vec<_>>().join("×")
}

/// `n tensors (a, b, c, …)`: a count and the first three.
fn count_and_first_three(names: &[&str]) -> String {
    let shown = names[..names.len().min(3)].join(", ");
    let more = if names.len() > 3 { ", …" } else { "" };
    match names.len() {
        1 => format!("1 tensor ({shown})"),
        n => format!("{n} tensors ({shown}{more})"),
    }
}
