//! Rank 0's checkpoints at the run's cadence: the state copied off the device on the
//! training thread, everything after it (bf16 conversion, writing, hashing, publishing,
//! mirroring, pruning) on the background writer.

use std::path::PathBuf;

use sampo_checkpoint::{self as ckpt, ModelMeta, TrainMeta, TrainState};
use sampo_config::RunConfig;

use crate::collective::Collective;
use crate::stage::Objective;
use crate::step::Trainer;

/// Rank 0's checkpoints: the state copied off the device on the training thread, then
/// written, hashed, published, mirrored and pruned on the background writer.
pub(crate) struct Checkpointer<'a> {
    cfg: &'a RunConfig,
    writer: Option<ckpt::BackgroundWriter>,
    world: usize,
    tokenizer_sha256: Option<String>,
}

impl<'a> Checkpointer<'a> {
    /// `tokenizer_sha256`: the weights a transformer trains over, named in its checkpoints.
    pub(crate) fn new(cfg: &'a RunConfig, collective: &dyn Collective, mirror: Option<sampo_store::Store>, tokenizer_sha256: Option<String>) -> Self {
        let writer = (collective.rank() == 0).then(|| ckpt::BackgroundWriter::default().with_mirror(mirror));
        Checkpointer { cfg, writer, world: collective.world_size(), tokenizer_sha256 }
    }

    /// Saves after step `done` when it is the run's `last` or falls on `train.checkpoint_every`.
    pub(crate) fn save_if_due<O: Objective>(&mut self, trainer: &Trainer<'_, O::Model>, done: u64, last: bool) -> anyhow::Result<()> {
        let every = self.cfg.train.checkpoint_every;
        if last || (every > 0 && done.is_multiple_of(every)) {
            self.save::<O>(trainer, done)?;
        }
        Ok(())
    }

    pub(crate) fn save<O: Objective>(&mut self, trainer: &Trainer<'_, O::Model>, step: u64) -> anyhow::Result<()> {
        let Some(writer) = self.writer.as_mut() else { return Ok(()) };
        let (master, adam_m, adam_v) = trainer.optimizer().download();
        let cfg = self.cfg;
        let meta = TrainMeta {
            step,
            adam_t: trainer.optimizer().t,
            world_size: self.world,
            global_batch: cfg.train.batch_size,
            layout: trainer.layout().clone(),
            config: cfg.clone(),
        };
        let state = TrainState { meta, master, adam_m, adam_v };
        let model_meta = ModelMeta {
            stage: O::STAGE,
            step,
            tokenizer: cfg.tokenizer.clone(),
            transformer: cfg.stage.model().cloned(),
            tokenizer_sha256: self.tokenizer_sha256.clone(),
        };
        // Only the copy off the device happens here; the bf16 conversion and every write run
        // on the writer's thread.
        let files = move || ckpt::checkpoint_files(model_meta, state);
        writer.submit(&cfg.run_dir, step, cfg.train.keep_last, files)?;
        Ok(())
    }

    /// Waits for the checkpoint in flight; returns its folder.
    pub(crate) fn finish(&mut self) -> anyhow::Result<Option<PathBuf>> {
        Ok(self.writer.as_mut().map(ckpt::BackgroundWriter::finish).transpose()?.flatten())
    }
}
