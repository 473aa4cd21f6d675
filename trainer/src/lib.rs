//! The SAMPO training loop.
//!
//! # Brief overview
//! - [`train`]: runs one [`sampo_config::RunConfig`] on this rank: builds the model of its
//!   stage, streams this rank's slots of every global batch, and per step runs forward, loss,
//!   backward, gradient all-reduce ([`Collective`]), global-norm clipping, AdamW, then logs to
//!   `run_dir/metrics.jsonl`, validates and checkpoints.
//! - [`flat`]: parameters and gradients as one flat buffer in module visit order.
//! - [`optim`]: AdamW (PyTorch's update), clipping, warm-up + cosine schedule.
//! - [`stage`]: each stage's loss and validation metrics.
#![deny(missing_docs)]

pub mod batch;
pub mod collective;
pub mod device;
pub mod device_optim;
pub mod flat;
pub mod metrics;
#[cfg(feature = "nccl")]
pub mod nccl;
#[cfg(feature = "mpi")]
pub mod mpi_collective;
pub mod optim;
mod run;
pub mod stage;

pub use collective::{Collective, SingleProcess};
pub use run::{train, TrainOutcome};
