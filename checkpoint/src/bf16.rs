//! `model.safetensors` streamed from the flat f32 master weights: bf16, with PyTorch's names
//! and layouts (Linear weights `[out, in]`, norms `weight`/`bias`), the same tensors
//! [`crate::model_safetensors`] writes from the module, without converting the module.

use std::collections::BTreeMap;
use std::io::Write;

use serde::Serialize;

use crate::{ModelMeta, ParamLayout, ParamSpec};

/// One tensor of the file: where its values lie in the flat buffer and how they are laid out.
struct Entry<'a> {
    spec: &'a ParamSpec,
    shape: Vec<usize>,
    /// A Linear weight: burn's `[in, out]` written as PyTorch's `[out, in]`.
    transposed: bool,
}

/// The PyTorch name and layout of a parameter.
fn entry(spec: &ParamSpec) -> (String, Entry<'_>) {
    let norm = matches!(spec.module.as_str(), "LayerNorm" | "GroupNorm" | "BatchNorm" | "RmsNorm");
    let (parent, name) = spec.path.rsplit_once('.').map_or(("", spec.path.as_str()), |(p, n)| (p, n));
    let name = match (norm, name) {
        (true, "gamma") => "weight",
        (true, "beta") => "bias",
        _ => name,
    };
    let path = if parent.is_empty() { name.to_string() } else { format!("{parent}.{name}") };
    let transposed = spec.module == "Linear" && name == "weight" && spec.shape.len() == 2;
    let shape = if transposed { vec![spec.shape[1], spec.shape[0]] } else { spec.shape.clone() };
    (path, Entry { spec, shape, transposed })
}

/// Writes the safetensors file of the parameters `layout` places in `values`: tensors by name
/// (as the safetensors library orders them), `meta` and the producer in the header.
pub fn write_model(layout: &ParamLayout, values: &[f32], meta: &ModelMeta, out: &mut dyn Write) -> std::io::Result<()> {
    assert_eq!(values.len(), layout.total, "the flat buffer does not match the layout");
    let entries: BTreeMap<String, Entry<'_>> = layout.params.iter().map(entry).collect();
    #[derive(Serialize)]
    #[serde(untagged)]
    enum Header<'a> {
        Metadata(BTreeMap<String, String>),
        Tensor { dtype: &'static str, shape: &'a [usize], data_offsets: [usize; 2] },
    }
    let mut metadata: BTreeMap<String, String> = meta.header().into_iter().collect();
    metadata.insert("format".into(), "pt".into());
    metadata.insert("producer".into(), "sampo".into());
    let mut header = BTreeMap::from([("__metadata__".to_string(), Header::Metadata(metadata))]);
    let mut offset = 0;
    for (name, e) in &entries {
        let end = offset + 2 * e.spec.len();
        header.insert(name.clone(), Header::Tensor { dtype: "BF16", shape: &e.shape, data_offsets: [offset, end] });
        offset = end;
    }
    let mut json = serde_json::to_vec(&header).expect("header serialises");
    json.resize(json.len().next_multiple_of(8), b' ');
    out.write_all(&(json.len() as u64).to_le_bytes())?;
    out.write_all(&json)?;
    let mut bytes = Vec::new();
    for e in entries.values() {
        let flat = &values[e.spec.offset..e.spec.offset + e.spec.len()];
        bytes.clear();
        if e.transposed {
            let (rows, cols) = (e.spec.shape[0], e.spec.shape[1]);
            bytes.extend((0..cols).flat_map(|c| (0..rows).map(move |r| flat[r * cols + c])).flat_map(bf16_bytes));
        } else {
            bytes.extend(flat.iter().copied().flat_map(bf16_bytes));
        }
        out.write_all(&bytes)?;
    }
    Ok(())
}

/// An f32 as bf16 (round to nearest even, as torch's and burn's casts), little-endian.
fn bf16_bytes(x: f32) -> [u8; 2] {
    half::bf16::from_f32(x).to_le_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::prelude::*;
    use safetensors::SafeTensors;
    use sampo_config::{Stage, TokenizerConfig, TransformerConfig};

    fn load<T: serde::de::DeserializeOwned>(path: &str) -> T {
        sampo_config::load_toml(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs").join(path)).unwrap()
    }

    /// Every tensor (name, dtype, shape, bytes) equals what burn's PyTorch adapter writes
    /// from the module itself, for both models of the tiny configs; burn loads the file back.
    fn same_as_burn<M: burn::module::Module>(model: M, layout: ParamLayout, values: Vec<f32>, meta: &ModelMeta) {
        let reference = crate::model_safetensors(&model, meta).unwrap();
        let mut ours = Vec::new();
        write_model(&layout, &values, meta, &mut ours).unwrap();
        let (a, b) = (SafeTensors::deserialize(&ours).unwrap(), SafeTensors::deserialize(&reference).unwrap());
        let mut names = a.names();
        names.sort();
        let mut expected = b.names();
        expected.sort();
        assert_eq!(names, expected);
        for name in names {
            let (x, y) = (a.tensor(name).unwrap(), b.tensor(name).unwrap());
            assert_eq!((x.dtype(), x.shape()), (y.dtype(), y.shape()), "{name}");
            assert!(x.data() == y.data(), "{name}: values differ");
        }
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("m.safetensors"), &ours).unwrap();
        assert_eq!(crate::ModelMeta::read(&dir.path().join("m.safetensors")).unwrap(), *meta);
        crate::load_model(model, &dir.path().join("m.safetensors")).unwrap();
    }

    #[test]
    fn streamed_weights_equal_burns_pytorch_export() {
        let device = Device::flex();
        let tok: TokenizerConfig = load("tokenizer/tiny.toml");
        let mut cfg: TransformerConfig = load("model/tiny.toml");
        cfg.reward_head = true;
        cfg.motion_prompt = true;
        let meta = ModelMeta { stage: Stage::Transformer, step: 3, tokenizer: tok.clone(), transformer: Some(cfg.clone()), tokenizer_sha256: None };
        let transformer = sampo_model::transformer::transformer(&cfg, &tok, &device);
        let (layout, values) = flat(&transformer);
        same_as_burn(transformer, layout, values, &meta);
        let tokenizer = sampo_model::tokenizer::tokenizer(&tok, &device);
        let (layout, values) = flat(&tokenizer);
        same_as_burn(tokenizer, layout, values, &ModelMeta { stage: Stage::Tokenizer, transformer: None, ..meta });
    }

    /// The layout and values of a module, read by hand (the trainer's `flat` module is the
    /// code under test's peer, not a dependency of this crate).
    fn flat<M: burn::module::Module>(module: &M) -> (ParamLayout, Vec<f32>) {
        use burn::module::{ModuleVisitor, Param};
        #[derive(Default)]
        struct V {
            stack: Vec<(String, String)>,
            layout: Vec<ParamSpec>,
            values: Vec<f32>,
        }
        impl ModuleVisitor for V {
            fn enter_module(&mut self, name: &str, ty: &str) {
                self.stack.push((name.into(), ty.into()));
            }
            fn exit_module(&mut self, _: &str, _: &str) {
                self.stack.pop();
            }
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                let path = self.stack.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(".");
                let module = self.stack.last().map(|(_, t)| t.trim_start_matches("Struct:").to_string()).unwrap_or_default();
                let shape = p.shape().dims::<D>().to_vec();
                self.layout.push(ParamSpec { path, shape, offset: self.values.len(), decay: false, module });
                self.values.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
            }
        }
        let mut v = V::default();
        module.visit(&mut v);
        let total = v.values.len();
        (ParamLayout { params: v.layout, total }, v.values)
    }
}
