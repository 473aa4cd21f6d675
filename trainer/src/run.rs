//! A training run on this rank, as components: the loader reads this rank's share of each
//! global batch, the [`Trainer`] takes the step, the [`Logger`], [`Checkpointer`] and
//! [`Heartbeat`] keep their cadences.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{ensure, Context};
use burn::tensor::Device;
use sampo_checkpoint::metrics::Metrics;
use sampo_checkpoint::{self as ckpt, ModelMeta, TrainState};
use sampo_config::cli::Resume;
use sampo_config::{ActivationCheckpointing, DeviceSpec, FrameSelection, RunConfig, Stage, StageConfig};
use sampo_data::loader::{default_loader_threads, rank_slots, read_step, Prefetcher, StreamSpec};
use sampo_data::prompt::PromptSpec;
use sampo_data::{Clip, IndexOptions, MixtureIndex, RandomFrames, Split};
use sampo_model::tokenizer::{tokenizer, AsymmetricTokenizer};
use sampo_model::transformer::transformer;
use sampo_ops::device::float_dtype;

use crate::batches::BatchStream;
use crate::checkpointer::Checkpointer;
use crate::collective::Collective;
use crate::heartbeat::Heartbeat;
use crate::logger::Logger;
use crate::optim::lr_at;
use crate::stage::{ClipShape, Objective, TokenizerObjective, TransformerObjective};
use crate::step::{StepSettings, Trainer};

/// Where a finished run left its results.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// The run folder.
    pub run_dir: PathBuf,
    /// The last checkpoint written.
    pub checkpoint: PathBuf,
    /// The last validation metrics.
    pub final_eval: Metrics,
}

/// Trains the run described by `cfg` on this rank from where `resume` says: step 0, or the
/// run dir's newest valid checkpoint, or one chosen (bitwise: master weights, AdamW moments
/// and the step counter are restored, and the sample stream is a function of the step).
pub fn train(cfg: &RunConfig, collective: &dyn Collective, resume: &Resume) -> anyhow::Result<TrainOutcome> {
    let world = collective.world_size();
    ensure!(cfg.train.batch_size.is_multiple_of(world), "train.batch_size {} is not divisible by the {world} workers", cfg.train.batch_size);
    let micro = micro_batch(cfg, world)?;
    if *resume == Resume::Fresh {
        ckpt::ensure_unused(&cfg.run_dir)?;
    }
    // Checked on every rank before anything moves, so that all refuse alike.
    let resume_point = match resume {
        Resume::From(chosen) if cfg.train.checkpoint_url.is_some() => {
            let message =
                "with train.checkpoint_url the mirror keeps the newer checkpoints, which a restart would continue: resume with --resume, or unset the mirror";
            return Err(ckpt::CheckpointError::NotAResumePoint { path: chosen.clone(), message: message.into() }.into());
        }
        Resume::From(chosen) => Some(ckpt::resume_point(&cfg.run_dir, chosen)?),
        _ => None,
    };
    let local_rank = collective.local_rank();
    let chosen = cfg.device.gpu_index(local_rank).map_or(cfg.device, |gpu| DeviceSpec::Cuda(Some(gpu)));
    tracing::info!("rank {} of {world}, local rank {local_rank}: device {chosen}", collective.rank());
    let base = crate::device::select(cfg.device, local_rank)?;
    let device = base.clone().autodiff();
    crate::device::seed(&device, cfg.seed);
    // The data is checked before anything is written: a bad episode leaves no run dir behind.
    let index = Arc::new(MixtureIndex::build_with(&cfg.data.root, &cfg.data.mixture, index_options(cfg))?);
    ensure!(
        index.split_len(Split::Val) > 0,
        "no validation episodes in {}: add val_eps_* files or set data.val_fraction > 0 (each dataset needs two training episodes to hold one out)",
        cfg.data.root
    );
    for (d, dataset) in index.datasets.iter().enumerate() {
        if index.episode_count(d, Split::Val) == 0 && collective.rank() == 0 {
            tracing::warn!("{}: no validation episodes (fewer than two training episodes, or data.val_fraction = 0): validation leaves it out", dataset.name);
        }
    }
    std::fs::create_dir_all(&cfg.run_dir).with_context(|| format!("creating {}", cfg.run_dir.display()))?;
    if collective.rank() == 0 {
        ckpt::RunDir::new(&cfg.run_dir).write_config(cfg)?;
    }
    let shape = ClipShape::of(cfg);
    match &cfg.stage {
        StageConfig::Tokenizer => {
            let model = initial_weights(cfg, tokenizer(&cfg.tokenizer, &device), resume)?;
            let model = if cfg.train.decoders_only { model.with_codes_frozen() } else { model };
            let model = model.with_checkpointed_blocks(checkpoint_blocks(cfg)?);
            let perceptual = TokenizerObjective::perceptual(cfg, &device);
            let objective = TokenizerObjective { shape, device: base.clone(), perceptual, code_noise: TokenizerObjective::code_noise(cfg) };
            run_loop(cfg, &objective, model, index, collective, resume, resume_point.as_deref(), &base, micro)
        }
        StageConfig::Transformer { model, tokenizer_checkpoint } => {
            let (tok, tokenizer_sha256) = load_tokenizer(cfg, tokenizer_checkpoint, &base)?;
            let model = initial_weights(cfg, transformer(model, &cfg.tokenizer, &device), resume)?.with_checkpointed_blocks(checkpoint_blocks(cfg)?);
            let dtype = float_dtype(cfg.train.precision);
            let objective = TransformerObjective { tokenizer: tok, tokenizer_sha256, shape, device: base.clone(), dtype };
            run_loop(cfg, &objective, model, index, collective, resume, resume_point.as_deref(), &base, micro)
        }
    }
}

/// Whether the run checkpoints its blocks (`train.activation_checkpointing = "blocks"`),
/// refused on a build where its device is flex (the checkpoint needs LibTorch).
fn checkpoint_blocks(cfg: &RunConfig) -> anyhow::Result<bool> {
    let on = cfg.train.activation_checkpointing == ActivationCheckpointing::Blocks;
    anyhow::ensure!(
        !on || sampo_ops::device::backend_name(cfg.device) != "flex",
        "train.activation_checkpointing = \"blocks\" needs the LibTorch backend, and device = \"{}\" is flex in this build \
         (scripts/demo.sh and scripts/test.sh build with LibTorch)",
        cfg.device
    );
    Ok(on)
}

/// `model`, or at a fresh start with `train.init_from` that checkpoint's weights in it: a
/// checkpoint of this stage (for a transformer, trained over this run's tokenizer), every
/// tensor the shape this model wants.
fn initial_weights<M: burn::module::Module>(cfg: &RunConfig, model: M, resume: &Resume) -> anyhow::Result<M> {
    let Some(source) = &cfg.train.init_from else { return Ok(model) };
    // Whether the run continues a checkpoint of its own here (one only in the mirror is
    // restored over the initial weights, whatever they were).
    let resuming = matches!(resume, Resume::From(_)) || (*resume == Resume::Newest && ckpt::newest_valid(&cfg.run_dir).is_some());
    if resuming {
        tracing::info!("resuming: the run's own checkpoint, not train.init_from {source}");
        return Ok(model);
    }
    let located = ckpt::resolve(source, &ckpt::RunDir::new(&cfg.run_dir).downloads()).with_context(|| format!("train.init_from {source}"))?;
    let file = located.model_file();
    let meta = ModelMeta::read(&file)?;
    meta.expect_stage(cfg.stage.kind(), &file)?;
    if cfg.stage.kind() == Stage::Transformer && meta.tokenizer != cfg.tokenizer {
        let message = "a transformer trained over another tokenizer config than this run's: its codes mean other things here".to_string();
        return Err(ckpt::CheckpointError::Incompatible { path: file, message }.into());
    }
    let model = ckpt::load_model(model, &file)?;
    tracing::info!("weights from {} (its step {}): train.init_from; optimiser and schedule start at step 0", located.dir.display(), meta.step);
    Ok(model)
}

fn index_options(cfg: &RunConfig) -> IndexOptions {
    let d = &cfg.data;
    let random = RandomFrames { context: d.context_frames, window: d.future_span() };
    let random_train = (d.frame_selection == FrameSelection::Random).then_some(random);
    // The tokenizer validates at every offset of a wider window, however it trains.
    let random_val = (cfg.stage.kind() == Stage::Tokenizer && d.future_span() > d.future_frames()).then_some(random);
    IndexOptions {
        cache: Some(ckpt::RunDir::new(&cfg.run_dir).data_index_file()),
        skip_corrupt: cfg.data.skip_corrupt,
        augment: cfg.data.augment.clone(),
        motion_prompt: cfg
            .data
            .motion_prompt
            .clone()
            .filter(|_| cfg.stage.kind() == Stage::Transformer)
            .map(|config| PromptSpec { config, context_frames: cfg.data.context_frames }),
        clip_frames: Some(if random_val.is_some() || random_train.is_some() {
            cfg.data.context_frames + cfg.data.future_span()
        } else {
            cfg.data.sequence_length
        }),
        val_fraction: cfg.data.val_fraction,
        random_train_frames: random_train,
        random_val_frames: random_val,
    }
}

/// The frozen tokenizer a transformer trains over, and its weights' sha256 (which the
/// transformer's checkpoints record).
fn load_tokenizer(cfg: &RunConfig, source: &Path, device: &Device) -> anyhow::Result<(AsymmetricTokenizer, String)> {
    let located = ckpt::resolve(&source.to_string_lossy(), &ckpt::RunDir::new(&cfg.run_dir).downloads())
        .context("the tokenizer checkpoint (train the tokenizer first)")?;
    let file = located.model_file();
    let meta = ModelMeta::read(&file)?;
    meta.expect_stage(Stage::Tokenizer, &file)?;
    let stored = meta.tokenizer;
    ensure!(stored == cfg.tokenizer, "{}: trained with a different tokenizer config than the run's `tokenizer` ({stored:?})", file.display());
    tracing::info!("tokenizer from {}", located.dir.display());
    Ok((ckpt::load_model(tokenizer(&cfg.tokenizer, device), &file)?, located.model_sha256))
}

fn stream(cfg: &RunConfig, split: Split, slots: std::ops::Range<u64>, shape: ClipShape) -> StreamSpec {
    StreamSpec { split, seed: cfg.seed, slots, seq_len: shape.frames, image_size: shape.size, action_dim: shape.action_dim }
}

/// Compiles the fused kernels before the first step (a GPU's first backward would otherwise pay
/// for it) and says in the log whether they run.
fn log_fused_kernels(device: &Device) {
    match sampo_ops::kernels::status(device) {
        Some(status @ sampo_ops::kernels::FusedKernels::Compiled { .. }) => tracing::info!("fused kernels: {status}"),
        Some(status) => tracing::warn!("fused kernels: {status}"),
        None => {}
    }
}

/// The run on this rank: the model trained by `objective` from where `resume` says (its
/// `resume_point` checked and resolved), `micro` clips (see [`micro_batch`]) to a micro-step.
fn run_loop<O: Objective>(
    cfg: &RunConfig,
    objective: &O,
    model: O::Model,
    index: Arc<MixtureIndex>,
    collective: &dyn Collective,
    resume: &Resume,
    resume_point: Option<&Path>,
    base: &Device,
    micro: usize,
) -> anyhow::Result<TrainOutcome> {
    let (rank, world) = (collective.rank(), collective.world_size());
    let settings = StepSettings { grad_clip: cfg.optim.grad_clip, dtype: float_dtype(cfg.train.precision), seed: cfg.seed };
    let mut trainer = Trainer::new(model, &cfg.optim, settings, collective, base);
    trainer.profile = cfg.train.profile;
    trainer.use_cuda_graphs(cfg.train.cuda_graphs);
    log_fused_kernels(base);
    let mirror = cfg.train.checkpoint_url.as_deref().map(sampo_store::Store::open_or_create).transpose()?;
    let state = match (resume_point, resume) {
        (Some(dir), _) => Some(rewound_state(cfg, collective, dir, trainer.layout())?),
        // The mirror may hold a newer checkpoint than the run dir, or the only one.
        (None, Resume::Newest) => resume_state(cfg, collective, mirror.as_ref(), trainer.layout())?,
        (None, _) => None,
    };
    let start = match state {
        Some(state) => {
            trainer.restore(&state);
            state.meta.step
        }
        None => 0,
    };
    let (global_batch, steps) = (cfg.train.batch_size, cfg.train.steps);
    let shape = ClipShape::of(cfg);
    if rank == 0 {
        log_run_summary(cfg, O::STAGE, trainer.layout(), world, micro);
    }
    let held_out = read_held_out(cfg, &index, collective, shape, micro)?;
    // An all-reduce: every rank validates at the same steps (0, each eval_every, the last).
    let validate = |trainer: &Trainer<'_, O::Model>| objective.evaluate(trainer.model(), &held_out).reduce(collective);
    let mut log = Logger::open(cfg, (rank, collective.local_rank()), start, index.clone())?;
    let mut final_eval = if start == 0 { log.validation(0, || validate(&trainer))? } else { Metrics::new() };
    let loader = Prefetcher::spawn(index, stream(cfg, Split::Train, rank_slots(global_batch, rank, world), shape), start..steps, loader_threads(cfg));
    let ahead = cfg.data.prepare_ahead.unwrap_or(matches!(cfg.device, DeviceSpec::Cuda(_)));
    let mut batches = BatchStream::new(objective.clone(), loader, micro, start..steps, base.clone(), ahead);
    let mut checkpoints = Checkpointer::new(cfg, collective, mirror, objective.tokenizer_sha256());
    let heartbeat = Heartbeat::new(&cfg.run_dir, rank)?;
    log.start(start);
    let started = Instant::now();
    for step in start..steps {
        // A batch that fails to load fails the step that needs it, once the step before is
        // logged and checkpointed.
        let (micro_batches, data_wait) = tracing::debug_span!("data_wait").in_scope(|| batches.next_step())?;
        let lr = lr_at(&cfg.optim, step, steps);
        let stats = trainer.step(step, lr, &micro_batches, |model, b| objective.loss(model, b))?;
        heartbeat.beat(step + 1)?;
        let done = step + 1;
        let stop = time_is_up(cfg.train.time_limit_s, started, collective);
        let last = done == steps || stop;
        log.train(done, lr, &stats, data_wait, last)?;
        if done % cfg.train.eval_every == 0 || last {
            final_eval = tracing::debug_span!("validation").in_scope(|| log.validation(done, || validate(&trainer)))?;
        }
        tracing::debug_span!("checkpoint").in_scope(|| checkpoints.save_if_due::<O>(&trainer, done, last))?;
        if stop {
            if rank == 0 {
                tracing::info!("train.time_limit_s reached after step {done} of {steps}: stopping (--resume continues)");
            }
            break;
        }
    }
    log.finish();
    let checkpoint = checkpoints.finish()?.or_else(|| ckpt::newest_valid(&cfg.run_dir)).unwrap_or_default();
    Ok(TrainOutcome { run_dir: cfg.run_dir.clone(), checkpoint, final_eval })
}

/// This rank's share of the `train.eval_batches` held-out global batches, in micro-batches:
/// every clip is validated once over the ranks, on each at most the memory a training
/// micro-batch takes. A clip that fails to read fails its rank alone; the others wait in the
/// first validation's all-reduce until the launcher stops them.
fn read_held_out(cfg: &RunConfig, index: &MixtureIndex, collective: &dyn Collective, shape: ClipShape, micro: usize) -> anyhow::Result<Vec<Vec<Clip>>> {
    let slots = rank_slots(cfg.train.batch_size, collective.rank(), collective.world_size());
    let spec = stream(cfg, Split::Val, slots, shape);
    let mut batches = Vec::new();
    for i in 0..cfg.train.eval_batches as u64 {
        batches.extend(read_step(index, &spec, i)?.chunks(micro).map(<[Clip]>::to_vec));
    }
    Ok(batches)
}

/// Clips per micro-step: `train.micro_batch`, or each of the `world` workers' whole share of
/// the global batch; an error unless it divides that share.
fn micro_batch(cfg: &RunConfig, world: usize) -> anyhow::Result<usize> {
    let local = cfg.train.batch_size / world;
    let micro = cfg.train.micro_batch.unwrap_or(local);
    ensure!(micro > 0 && local.is_multiple_of(micro), "train.micro_batch {micro} does not divide the {local} clips of each of the {world} workers");
    Ok(micro)
}

/// Rank 0's opening line: the model, the batch's split over workers and micro-steps, the device.
fn log_run_summary(cfg: &RunConfig, stage: Stage, layout: &ckpt::ParamLayout, world: usize, micro: usize) {
    let (decayed, plain) = layout.decay_counts();
    let global_batch = cfg.train.batch_size;
    let threads = crate::device::compute_threads(cfg.device).map_or(String::new(), |n| format!(", {n} thread{}", if n == 1 { "" } else { "s" }));
    tracing::info!(
        "{}: {} parameters ({decayed} with weight decay, {plain} without); global batch {global_batch} = {world} workers × {} clips ({micro} per micro-step); {} tokens per step; validation on {} held-out clips per worker; device {} ({}{threads})",
        stage.name(),
        layout.total,
        global_batch / world,
        global_batch * cfg.tokens_per_clip(),
        cfg.train.eval_batches * global_batch / world,
        cfg.device,
        crate::device::backend_name(cfg.device),
    );
}

/// The config's loader threads; for 0, the default for where the model computes.
fn loader_threads(cfg: &RunConfig) -> usize {
    match cfg.data.loader_threads {
        0 => default_loader_threads(crate::device::rank_cores(), crate::device::compute_threads(cfg.device).is_some()),
        n => n,
    }
}

/// The train state to continue from: rank 0 first fetches a newer remote checkpoint into the
/// run dir, then every rank reads the newest valid one (`None`: start at step 0).
fn resume_state(
    cfg: &RunConfig,
    collective: &dyn Collective,
    mirror: Option<&sampo_store::Store>,
    layout: &ckpt::ParamLayout,
) -> anyhow::Result<Option<TrainState>> {
    if let (Some(store), 0) = (mirror, collective.rank()) {
        ckpt::mirror::sync_newest(store, &cfg.run_dir)?;
    }
    collective.barrier();
    let Some(dir) = ckpt::newest_valid(&cfg.run_dir) else {
        if collective.rank() == 0 {
            tracing::info!("no valid checkpoint in {}: starting at step 0", cfg.run_dir.display());
        }
        return Ok(None);
    };
    let state = TrainState::resume(&dir, cfg, layout)?;
    if collective.rank() == 0 {
        tracing::info!("resumed from {} at step {}", dir.display(), state.meta.step);
    }
    Ok(Some(state))
}

/// The train state of the chosen checkpoint `dir`, once rank 0 has set the newer ones aside.
fn rewound_state(cfg: &RunConfig, collective: &dyn Collective, dir: &Path, layout: &ckpt::ParamLayout) -> anyhow::Result<TrainState> {
    let state = TrainState::resume(dir, cfg, layout)?;
    if collective.rank() == 0 {
        let moved = ckpt::supersede_newer(&cfg.run_dir, dir)?;
        let aside = ckpt::RunDir::new(&cfg.run_dir).superseded_checkpoints();
        let note = if moved.is_empty() { String::new() } else { format!("; {} newer checkpoint(s) moved to {}", moved.len(), aside.display()) };
        tracing::info!("resumed from {} at step {}{note}", dir.display(), state.meta.step);
    }
    collective.barrier();
    Ok(state)
}

/// Whether `limit` seconds have passed since `started`, as rank 0's clock says: every rank
/// must stop after the same step, or the next all-reduce would wait for ranks that left.
fn time_is_up(limit: Option<f64>, started: Instant, collective: &dyn Collective) -> bool {
    let Some(limit) = limit else { return false };
    let mut up = [if started.elapsed().as_secs_f64() >= limit { 1.0 } else { 0.0 }];
    if collective.world_size() > 1 {
        collective.broadcast(&mut up);
    }
    up[0] > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16_rounded;
    use crate::flat::gather_values;

    fn tiny_tokenizer_run(run_dir: &Path, extra: &[&str]) -> RunConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/runs/tiny_tokenizer.toml");
        let overrides: Vec<String> = [format!("run_dir={:?}", run_dir.display().to_string())].into_iter().chain(extra.iter().map(|s| s.to_string())).collect();
        RunConfig::load(&path, &overrides).unwrap()
    }

    /// A fresh run with `train.init_from` holds the checkpoint's weights (its bf16 values,
    /// every one), a resumed run keeps its own, and a model of another shape is refused as
    /// bad input naming a tensor and both shapes.
    #[test]
    fn init_from_loads_the_checkpoint_weights_and_refuses_another_shape() {
        let dir = tempfile::tempdir().unwrap();
        let source_dir = dir.path().join("source");
        let cfg = tiny_tokenizer_run(&source_dir, &[]);
        let device = Device::flex();
        device.seed(1);
        let source = tokenizer(&cfg.tokenizer, &device);
        let meta = ModelMeta { stage: Stage::Tokenizer, step: 7, tokenizer: cfg.tokenizer.clone(), transformer: None, tokenizer_sha256: None };
        let bytes = ckpt::model_safetensors(&source, &meta).unwrap();
        ckpt::publish(&source_dir, 7, &[(ckpt::MODEL_FILE, &bytes)]).unwrap();

        let init = format!("train.init_from={:?}", source_dir.display().to_string());
        let run = tiny_tokenizer_run(&dir.path().join("fine_tune"), &[&init]);
        device.seed(2);
        let fresh = tokenizer(&run.tokenizer, &device);
        let own = gather_values(&fresh);
        let want: Vec<u32> = gather_values(&source).into_iter().map(|x| bf16_rounded(x).to_bits()).collect();
        let loaded: Vec<u32> = gather_values(&initial_weights(&run, fresh.clone(), &Resume::Fresh).unwrap()).into_iter().map(f32::to_bits).collect();
        assert_eq!(loaded.len(), want.len());
        assert_eq!(loaded.iter().zip(&want).filter(|(a, b)| a != b).count(), 0, "every weight is the checkpoint's");
        assert_eq!(
            gather_values(&initial_weights(&run, fresh, &Resume::From(PathBuf::from("step_00000001"))).unwrap()),
            own,
            "a resumed run keeps its own weights"
        );

        let narrower = tiny_tokenizer_run(&dir.path().join("narrower"), &[&init, "tokenizer.embed_dim=4"]);
        let err = initial_weights(&narrower, tokenizer(&narrower.tokenizer, &device), &Resume::Fresh).unwrap_err();
        let message = format!("{err:#}");
        let checkpoint_error = err.downcast_ref::<ckpt::CheckpointError>().expect("a checkpoint error");
        assert!(checkpoint_error.is_bad_input(), "{message}");
        assert!(message.contains("32 tensors (context.encoder.conv_out.weight 4×32×3×3 here, 16×32×3×3 in the checkpoint, "), "{message}");
    }
}
