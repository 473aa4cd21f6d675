//! Typed configuration for every SAMPO component, loaded from TOML and validated before
//! anything runs.
//!
//! # Brief overview
//! - [`TransformerConfig`]: the decoder-only world model (paper table B; `w = 64·d`, `h = d`,
//!   `dropout = 0.1·d/24` unless set).
//! - [`TokenizerConfig`]: the asymmetric multi-scale VQ tokenizer (table A).
//! - [`MixtureConfig`]: the weighted dataset mixture (table D).
//! - [`RunConfig`]: one training run; nests the three above and the optimiser settings;
//!   [`StageConfig`] says what it trains.
//! - [`Scales`]: a codebook's scale sides, with `N = Σ pₖ²` and each scale's offset.
//! - [`DeviceSpec`], [`Precision`], [`GpuReduce`]: the closed choices, as enums.
//! - [`load_toml`]: any config type from a TOML file, with the same file-and-key errors.
//! - [`WorkerEnv`] and [`worker_env`]: what a launcher tells the workers it starts.
//! - [`cli`]: the `--config`, `--set` and `--resume` flags the binaries that start runs share.
//!
//! A run file may name its component configs by path (`model = "../model/tiny.toml"`);
//! [`RunConfig::load`] inlines them, applies `--set key=value` overrides, rejects unknown keys
//! and wrong types, and then checks shapes. Every error names the file and the dotted key:
//!
//! ```
//! let err = sampo_config::RunConfig::from_toml_str(
//!     "run.toml", "[train]\nlrr = 1.0\n", std::path::Path::new("."), &[]).unwrap_err();
//! assert!(err.to_string().starts_with("run.toml: train.lrr: unknown field `lrr`"));
//! ```
#![deny(missing_docs)]

mod choice;
pub mod cli;
mod error;
mod load;
mod mixture;
mod model;
mod run;
mod stage;
pub mod worker_env;

pub use choice::{ActivationCheckpointing, DeviceSpec, GpuReduce, Precision};
pub use error::ConfigError;
pub use load::load_toml;
pub use mixture::{DataFormat, DatasetSource, DatasetSpec, MixtureConfig, RldsSpec};
pub use model::{Scales, StageChannels, TokenizerConfig, TransformerConfig};
pub use run::{AugmentConfig, DataConfig, FrameSelection, MotionPromptConfig, OptimConfig, RunConfig, TrainConfig};
pub use stage::{Stage, StageConfig};
pub use worker_env::WorkerEnv;
