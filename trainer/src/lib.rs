//! The SAMPO training loop.
//!
//! # Brief overview
//! - [`train`]: runs one [`sampo_config::RunConfig`] on this rank as components: the loader
//!   (`sampo_data::loader`) streams this rank's slots of every global batch, the [`Trainer`]
//!   takes each step, the logger (`logger`) writes the metrics log, the checkpointer
//!   (`checkpointer`) writes checkpoints off the training thread, and every rank's heartbeat
//!   (`heartbeat`) tells the launcher it is alive.
//! - [`Trainer::step`]: forward, loss and backward per micro-batch, the gradient sum
//!   all-reduced over ranks ([`Collective`]: MPI, or NCCL on GPUs), averaged, clipped,
//!   checked, and one AdamW update; `sampo-train`, `bench-gpu` and the tests call it.
//! - [`batches`]: the steps' micro-batches; on a GPU prepared up to two steps ahead on a
//!   thread and stream of their own, so tokenizing the next batches runs beside the step.
//! - [`flat`]: parameters and gradients as one flat buffer in module visit order.
//! - `graphed`: the micro-step recorded as a CUDA graph and replayed (`train.cuda_graphs`).
//! - [`optim`]: AdamW over the flat buffers on the training device; warm-up + cosine schedule.
//! - [`oom`]: a GPU out of memory as one line naming the batch and what to change.
//! - [`parts`]: a loss's logged parts, left on the device until the step's one read-back.
//! - [`stage`]: each stage's batch preparation (upload, tokenization), loss and validation metrics.
//! - [`tally`]: validation metrics as sums over each rank's share of the held-out clips,
//!   summed over ranks.
//! - [`tensors`]: the loader's host batches as tensors.
#![deny(missing_docs)]

pub mod batches;
mod checkpointer;
pub mod code_noise;
pub mod collective;
pub mod device;
pub mod flat;
mod graphed;
mod heartbeat;
#[cfg(all(test, feature = "tch"))]
mod libtorch_step_tests;
mod logger;
#[cfg(feature = "mpi")]
pub mod mpi_collective;
#[cfg(feature = "nccl")]
pub mod nccl;
pub mod oom;
pub mod optim;
pub mod parts;
mod run;
pub mod stage;
mod step;
pub mod tally;
pub mod tensors;

pub use collective::{Collective, SingleProcess};
pub use graphed::GraphInput;
pub use parts::LossParts;
pub use run::{train, TrainOutcome};
pub use step::{Phases, StepSettings, StepStats, Trainer};

/// The backend's random generator is one per process, and [`Trainer::step`] reseeds it for
/// dropout. Tests that draw weights from it or step a trainer hold this lock, so no test
/// reseeds or draws in the middle of another's seeded initialisation, and each stays
/// deterministic however the harness schedules them.
#[cfg(test)]
fn lock_backend_rng() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A test that failed while holding the lock leaves nothing behind that needs undoing.
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The nearest bf16 (ties to even) as an f32: what bf16 weights, and a checkpoint's
/// `model.safetensors`, keep of an f32 value.
#[cfg(test)]
fn bf16_rounded(x: f32) -> f32 {
    let bits = x.to_bits();
    f32::from_bits((bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF_0000)
}
