//! Everything written to and read from `run_dir/checkpoints/step_XXXXXXXX/`.
//!
//! # Brief overview
//! - [`model_safetensors`] / [`load_model`]: a module's weights as bf16 safetensors with
//!   PyTorch names and layouts (Linear weights `[out, in]`, norms `weight`/`bias`), loadable by
//!   Python's `safetensors`; loading casts back to f32 and fails on a missing tensor.
//! - [`TrainState`]: what exact resume needs (f32 master weights, AdamW moments, step, config),
//!   as an f32 safetensors file with JSON metadata.
//! - [`publish`]: writes files into `step_XXXXXXXX.tmp/`, then `manifest.json` (size and sha256
//!   of every file) last, then renames the folder into place and updates `latest`.
//! - [`verify`] / [`newest_valid`]: a torn or corrupt checkpoint is detected and skipped.
//! - [`BackgroundWriter`]: serialising and writing happen off the training thread;
//!   [`prune`] keeps the newest N.
#![deny(missing_docs)]

mod background;
mod folder;
pub mod mirror;
mod state;
mod weights;

pub use background::BackgroundWriter;
pub use folder::{newest_valid, prune, publish, step_dir, verify, verify_file, CheckpointError, Manifest, ManifestEntry};
pub use state::TrainState;
pub use weights::{load_model, model_safetensors, read_metadata};

/// File name of the bf16 weights inside a checkpoint folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// File name of the exact-resume state inside a checkpoint folder.
pub const STATE_FILE: &str = "train_state.safetensors";
