//! Everything written to and read from a run dir, as types: its layout ([`RunDir`]), its
//! checkpoints and its metrics log.
//!
//! # Brief overview
//! - [`checkpoint_files`]: `model.safetensors`, the weights as bf16 safetensors with PyTorch
//!   names and layouts (Linear weights `[out, in]`, norms `weight`/`bias`), loadable by
//!   Python's `safetensors`, its header holding a [`ModelMeta`] (stage, step, the configs that
//!   rebuild the module); and the train state. Both stream from the flat master weights;
//!   [`model_safetensors`] writes the same tensors from a module, [`load_model`] reads them
//!   back (cast to f32, failing on a missing tensor).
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
//! - [`metrics`]: the run's metrics log, written and read.
//! - [`RunDir`]: every path under a run dir, and its config read back as a `RunConfig`.
#![deny(missing_docs)]

mod background;
mod bf16;
pub mod events;
mod file;
mod folder;
mod layout;
mod meta;
pub mod metrics;
pub mod mirror;
mod resolve;
pub mod run_dir;
mod state;
mod weights;

pub use background::BackgroundWriter;
pub use folder::{
    ensure_unused, newest_valid, prune, publish, publish_files, resume_point, step_dir, supersede_newer, verify, verify_file, CheckpointError, CheckpointFile,
    Manifest, ManifestEntry, WriteFn,
};
pub use layout::{ParamLayout, ParamSpec};
pub use meta::{read_metadata, ModelMeta};
pub use resolve::{resolve, Located};
pub use run_dir::{RunDir, RunDirError, SweepRow};
pub use state::{TrainMeta, TrainState};
pub use weights::{load_model, model_safetensors};

/// The files of a checkpoint, both streamed from the train state's buffers on the writer's
/// thread: `model.safetensors` (the master weights in bf16, PyTorch layout, `meta` in its
/// header) and `train_state.safetensors`.
pub fn checkpoint_files(meta: ModelMeta, state: TrainState) -> Vec<CheckpointFile<'static>> {
    let state = std::sync::Arc::new(state);
    let weights = state.clone();
    vec![
        CheckpointFile { name: MODEL_FILE.into(), write: Box::new(move |out| bf16::write_model(&weights.meta.layout, &weights.master, &meta, out)) },
        CheckpointFile { name: STATE_FILE.into(), write: Box::new(move |out| state.write_to(out)) },
    ]
}

/// File name of the bf16 weights inside a checkpoint folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// File name of the exact-resume state inside a checkpoint folder.
pub const STATE_FILE: &str = "train_state.safetensors";
