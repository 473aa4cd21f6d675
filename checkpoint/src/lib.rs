//! Everything written to and read from a run dir (`checkpoints/step_XXXXXXXX/`,
//! `metrics.jsonl`), as types.
//!
//! # Brief overview
//! - [`model_safetensors`] / [`load_model`]: a module's weights as bf16 safetensors with
//!   PyTorch names and layouts (Linear weights `[out, in]`, norms `weight`/`bias`), loadable by
//!   Python's `safetensors`; loading casts back to f32 and fails on a missing tensor. Its
//!   header holds a [`ModelMeta`] (stage, step, the configs that rebuild the module).
//! - [`TrainState`]: what exact resume needs (f32 master weights, AdamW moments) with its
//!   [`TrainMeta`] (step, global batch, [`ParamLayout`], config), streamed from the buffers;
//!   [`TrainState::resume`] refuses a state the run cannot continue bitwise.
//! - [`publish_files`]: streams files into `step_XXXXXXXX.tmp/` (hashing as they are written),
//!   then `manifest.json` (size and sha256 of every file) last, then renames the folder into
//!   place and updates `latest`.
//! - [`verify`] / [`newest_valid`]: a torn or corrupt checkpoint is detected and skipped;
//!   [`resolve`] turns a folder, run dir or URL into one checked checkpoint.
//! - [`BackgroundWriter`]: writing happens off the training thread; [`prune`] keeps the
//!   newest N; [`mirror`] copies checkpoints to and from an object store.
//! - [`metrics`]: the run's `metrics.jsonl`, written and read.
#![deny(missing_docs)]

mod background;
mod folder;
mod layout;
mod meta;
pub mod metrics;
pub mod mirror;
mod resolve;
mod state;
mod weights;

pub use background::BackgroundWriter;
pub use folder::{
    newest_valid, prune, publish, publish_files, step_dir, verify, verify_file, CheckpointError, CheckpointFile, Manifest, ManifestEntry, WriteFn,
};
pub use layout::{ParamLayout, ParamSpec};
pub use meta::{read_metadata, ModelMeta};
pub use resolve::{resolve, Located};
pub use state::{TrainMeta, TrainState};
pub use weights::{load_model, model_safetensors};

/// The files of a checkpoint, as a closure for the writer thread: the bf16 weights of
/// `model` (converted there, not on the training thread) and the train state, streamed.
pub fn checkpoint_files<M: burn::module::Module + Send + 'static>(
    model: M,
    meta: ModelMeta,
    state: TrainState,
) -> impl FnOnce() -> Vec<CheckpointFile<'static>> + Send + 'static {
    move || {
        let weights = model_safetensors(&model, &meta).expect("weights serialise");
        drop(model);
        vec![CheckpointFile::bytes(MODEL_FILE, weights), CheckpointFile { name: STATE_FILE.into(), write: Box::new(move |out| state.write_to(out)) }]
    }
}

/// File name of the bf16 weights inside a checkpoint folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// File name of the exact-resume state inside a checkpoint folder.
pub const STATE_FILE: &str = "train_state.safetensors";
