//! The training loop, top to bottom: fetch, forward, loss, backward, all-reduce, clip, step, log.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use burn::optim::GradientsParams;
use burn::prelude::Tensor;
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use sampo_checkpoint::{self as ckpt, TrainState};
use sampo_config::{RunConfig, Stage};
use sampo_data::prompt::PromptSpec;
use sampo_data::{IndexOptions, MixtureIndex, Split};
use sampo_model::tokenizer::{tokenizer, AsymmetricTokenizer};
use sampo_model::transformer::transformer;
use serde_json::{json, Map, Value};

use crate::batch::{read_step, Prefetcher, StreamSpec};
use crate::collective::Collective;
use crate::flat::{self, ParamLayout};
use crate::metrics::MetricsWriter;
use crate::device_optim::{clip_grad_norm_device, DeviceAdamW};
use crate::optim::{clip_grad_norm, lr_at, AdamW};
use crate::stage::{ClipShape, Objective, TokenizerObjective, TransformerObjective};

/// Where a finished run left its results.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// The run folder.
    pub run_dir: PathBuf,
    /// The last checkpoint written.
    pub checkpoint: PathBuf,
    /// The last validation metrics.
    pub final_eval: Map<String, Value>,
}

/// Trains the run described by `cfg` on this rank; with `resume`, continues from the run dir's
/// newest valid checkpoint (bitwise: master weights, AdamW moments and the step counter are
/// restored, and the sample stream is a function of the step).
pub fn train(cfg: &RunConfig, collective: &dyn Collective, resume: bool) -> anyhow::Result<TrainOutcome> {
    let world = collective.world_size();
    ensure!(
        cfg.train.batch_size % world == 0,
        "train.batch_size {} is not divisible by the {world} workers",
        cfg.train.batch_size
    );
    let base = crate::device::select(&cfg.device, crate::device::local_rank())?;
    let device = base.clone().autodiff();
    device.seed(cfg.seed);
    let options = IndexOptions {
        cache: Some(cfg.run_dir.join("data_index.json")),
        skip_corrupt: cfg.data.skip_corrupt,
        augment: cfg.data.augment.clone(),
        motion_prompt: cfg
            .data
            .motion_prompt
            .clone()
            .filter(|_| cfg.stage == Stage::Transformer)
            .map(|config| PromptSpec { config, context_frames: cfg.data.context_frames }),
        clip_frames: Some(cfg.data.sequence_length),
    };
    // The data is checked before anything is written: a bad episode leaves no run dir behind.
    let index = Arc::new(MixtureIndex::build_with(&cfg.data.root, &cfg.data.mixture, options)?);
    std::fs::create_dir_all(&cfg.run_dir).with_context(|| format!("creating {}", cfg.run_dir.display()))?;
    if collective.rank() == 0 {
        let config = serde_json::to_string_pretty(cfg)?;
        std::fs::write(cfg.run_dir.join("config.json"), config).context("writing config.json")?;
    }
    let shape = ClipShape::of(cfg);
    match cfg.stage {
        Stage::Tokenizer => {
            let model = tokenizer(&cfg.tokenizer, &device);
            let objective = TokenizerObjective { shape, device: base.clone(), perceptual: TokenizerObjective::perceptual(cfg, &device) };
            run_loop(cfg, &objective, model, index, collective, resume, &base)
        }
        Stage::Transformer => {
            let tok = load_tokenizer(cfg, &base)?;
            let model = transformer(cfg.transformer(), &cfg.tokenizer, &device);
            let dtype = precision(cfg);
            run_loop(cfg, &TransformerObjective { tokenizer: tok, shape, device: base.clone(), dtype }, model, index, collective, resume, &base)
        }
    }
}

/// The folder a `tokenizer_checkpoint` names: a checkpoint folder, or a run dir's newest valid one.
fn resolve_checkpoint(path: &Path) -> anyhow::Result<PathBuf> {
    if path.join("manifest.json").exists() {
        ckpt::verify(path)?;
        return Ok(path.to_path_buf());
    }
    ckpt::newest_valid(path).with_context(|| format!("{}: no valid checkpoint (train the tokenizer first)", path.display()))
}

fn load_tokenizer(cfg: &RunConfig, device: &Device) -> anyhow::Result<AsymmetricTokenizer> {
    let dir = resolve_checkpoint(cfg.tokenizer_checkpoint.as_ref().expect("validated"))?;
    let file = dir.join(ckpt::MODEL_FILE);
    let meta = ckpt::read_metadata(&file)?;
    let stored: sampo_config::TokenizerConfig = serde_json::from_str(meta.get("tokenizer_config").map(String::as_str).unwrap_or("null"))
        .with_context(|| format!("{}: no tokenizer_config in its metadata", file.display()))?;
    ensure!(
        stored == cfg.tokenizer,
        "{}: trained with a different tokenizer config than the run's `tokenizer` ({stored:?})",
        file.display()
    );
    tracing::info!("tokenizer from {}", dir.display());
    Ok(ckpt::load_model(tokenizer(&cfg.tokenizer, device), &file)?)
}

fn stream(cfg: &RunConfig, split: Split, slots: std::ops::Range<u64>, shape: ClipShape) -> StreamSpec {
    StreamSpec {
        split,
        seed: cfg.seed,
        slots,
        seq_len: shape.frames,
        image_size: shape.size,
        action_dim: shape.action_dim,
    }
}

fn run_loop<O: Objective>(
    cfg: &RunConfig,
    objective: &O,
    mut model: O::Model,
    index: Arc<MixtureIndex>,
    collective: &dyn Collective,
    resume: bool,
    base: &Device,
) -> anyhow::Result<TrainOutcome> {
    let (rank, world) = (collective.rank(), collective.world_size());
    let shape = ClipShape::of(cfg);
    let device = base.clone().autodiff();

    // Parameters as one flat buffer; rank 0's initial values everywhere.
    let layout = flat::layout(&model);
    let mut master = flat::gather_values(&model);
    collective.broadcast(&mut master);
    model = flat::scatter_values(model, &master);
    let mut optim = AdamW::new(&cfg.optim, layout.total);
    let mirror = cfg.train.checkpoint_url.as_deref().map(sampo_store::Store::open_or_create).transpose()?;
    let mut start = 0;
    if resume {
        // Rank 0 fetches a newer remote checkpoint into the run dir; the others wait for it.
        if let (Some(store), 0) = (&mirror, rank) {
            ckpt::mirror::sync_newest(store, &cfg.run_dir)?;
        }
        collective.broadcast(&mut [0.0]); // note: a barrier
        let newest = ckpt::newest_valid(&cfg.run_dir);
        if let Some(dir) = newest {
            start = restore(&dir, cfg, &layout, &mut master, &mut optim)?;
            model = flat::scatter_values(model, &master);
            if rank == 0 {
                tracing::info!("resumed from {} at step {start}", dir.display());
            }
        } else if rank == 0 {
            tracing::info!("no valid checkpoint in {}: starting at step 0", cfg.run_dir.display());
        }
    }

    // On an accelerator the master weights, moments and gradients stay there; the host
    // buffers above are the checkpoint's view, refreshed before each save.
    let mut on_device = (!crate::device::is_host(&cfg.device))
        .then(|| DeviceAdamW::upload(&cfg.optim, &layout, &master, &optim.m, &optim.v, optim.t, base));
    if let Some(d) = &on_device {
        model = flat::scatter_device_as(model, &d.master, precision(cfg));
    }

    let global_batch = cfg.train.batch_size;
    let local = (global_batch / world) as u64;
    let micro = cfg.train.micro_batch.unwrap_or(local as usize);
    ensure!(
        local as usize % micro == 0,
        "train.micro_batch {micro} does not divide the {local} clips of each of the {world} workers"
    );
    // Gradients are summed over every micro-batch of the global batch, then averaged.
    let micro_steps_global = global_batch / micro;
    let slots = rank as u64 * local..(rank as u64 + 1) * local;
    let (decayed, plain) = layout.decay_counts();
    let tokens_per_step = global_batch * cfg.tokens_per_clip();
    if rank == 0 {
        tracing::info!(
            "{}: {} parameters ({decayed} with weight decay, {plain} without); global batch {global_batch} = {world} workers × {local} clips ({micro} per micro-step); {tokens_per_step} tokens per step",
            O::NAME,
            layout.total
        );
    }

    let eval_batches: Vec<_> = (0..cfg.train.eval_batches as u64)
        .map(|i| read_step(&index, &stream(cfg, Split::Test, 0..global_batch as u64, shape), i))
        .collect::<Result<_, _>>()?;
    let mut metrics = if rank == 0 { Some(MetricsWriter::open(&cfg.run_dir.join("metrics.jsonl"))?) } else { None };
    // One writer for train and val lines; the closure takes it as an argument.
    let evaluate = |model: &O::Model, step: u64, metrics: &mut Option<MetricsWriter>| -> anyhow::Result<Map<String, Value>> {
        let fields = objective.evaluate(model, &eval_batches);
        if let Some(m) = metrics.as_mut() {
            let mut line = json!({ "step": step, "split": "val" }).as_object().cloned().unwrap();
            line.append(&mut fields.clone());
            m.write(line)?;
            tracing::info!("step {step} validation {}", serde_json::Value::Object(fields.clone()));
        }
        Ok(fields)
    };
    let steps = cfg.train.steps;
    let mut final_eval = if start == 0 { evaluate(&model, 0, &mut metrics)? } else { Map::new() };
    let threads = if cfg.data.loader_threads == 0 { crate::batch::default_loader_threads() } else { cfg.data.loader_threads };
    let prefetch = Prefetcher::spawn(index.clone(), stream(cfg, Split::Train, slots, shape), start..steps, threads);
    let heartbeat = Heartbeat::new(&cfg.run_dir, rank)?;
    let progress = progress_bar(steps, rank);
    progress.set_position(start);
    let mut checkpoint = PathBuf::new();
    let mut writer = ckpt::BackgroundWriter::default().with_mirror(if rank == 0 { mirror.clone() } else { None });
    let (mut window_start, mut window_wait, mut window_reduce) = (Instant::now(), 0.0f64, 0.0f64);
    let started = Instant::now();
    for step in start..steps {
        // 1. fetch
        let wait = Instant::now();
        let clips = prefetch.next()?;
        window_wait += wait.elapsed().as_secs_f64();
        // 2. forward, loss, backward per micro-batch; gradients summed in slot order
        let lr = lr_at(&cfg.optim, step, steps);
        let mut grad = Gradient::new(on_device.is_some(), layout.total, base);
        let mut loss_sum = 0.0f64;
        let mut parts = Map::new();
        for (i, mb) in clips.chunks(micro).enumerate() {
            // Dropout masks depend on (seed, step, global micro-batch), never on the world size.
            let micro_index = rank as u64 * (local / micro as u64) + i as u64;
            device.seed(step_seed(cfg.seed, step, micro_index));
            let (loss, mb_parts) = objective.loss(&model, mb, &device);
            loss_sum += loss.clone().into_scalar::<f32>() as f64; // note: a host sync point
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            grad.add(&model, &grads, base);
            parts = mb_parts;
        }
        // 3. all-reduce the gradient sum (and the loss sum, packed behind it) over ranks
        let reduce = Instant::now();
        let (grad, loss_sum) = grad.all_reduce(loss_sum, collective);
        window_reduce += reduce.elapsed().as_secs_f64();
        let loss_value = loss_sum / micro_steps_global as f64;
        // 4. the mean over micro-batches is the gradient of the global batch's mean loss;
        // 5. clip, check, step
        let inv = 1.0 / micro_steps_global as f32;
        let grad_norm = match (grad, on_device.as_mut()) {
            (Gradient::Host(mut g), None) => {
                g.iter_mut().for_each(|x| *x *= inv);
                let norm = clip_grad_norm(&mut g, cfg.optim.grad_clip);
                check_finite(step, loss_value, norm)?;
                optim.step(&mut master, &g, &layout, lr);
                model = flat::scatter_values(model, &master);
                norm
            }
            (Gradient::Device(g), Some(d)) => {
                let (g, norm) = clip_grad_norm_device(g.mul_scalar(inv), cfg.optim.grad_clip);
                check_finite(step, loss_value, norm)?;
                d.step(g, lr);
                model = flat::scatter_device_as(model, &d.master, precision(cfg));
                norm
            }
            _ => unreachable!("the gradient lives where the optimiser does"),
        };
        heartbeat.beat(step + 1)?;
        progress.inc(1);
        progress.set_message(format!("loss {loss_value:.4}"));

        let done = step + 1;
        let stop = time_is_up(cfg.train.time_limit_s, started, collective);
        let last = done == steps || stop;
        if done % cfg.train.log_every == 0 || last {
            let elapsed = window_start.elapsed().as_secs_f64();
            let n = (done - 1) % cfg.train.log_every + 1;
            if let Some(m) = metrics.as_mut() {
                let mut line = json!({
                    "step": done,
                    "split": "train",
                    "loss": loss_value,
                    "grad_norm": grad_norm,
                    "lr": lr,
                    "tokens_per_s": (tokens_per_step as f64 * n as f64) / elapsed,
                    "step_s": elapsed / n as f64,
                    "data_wait_share": window_wait / elapsed,
                    "allreduce_share": window_reduce / elapsed,
                    "skipped_episodes": index.skipped(),
                })
                .as_object()
                .cloned()
                .unwrap();
                line.append(&mut parts.clone());
                m.write(line)?;
            }
            window_start = Instant::now();
            window_wait = 0.0;
            window_reduce = 0.0;
        }
        if done % cfg.train.eval_every == 0 || last {
            final_eval = evaluate(&model, done, &mut metrics)?;
        }
        let save = last || (cfg.train.checkpoint_every > 0 && done % cfg.train.checkpoint_every == 0);
        if save && rank == 0 {
            if let Some(d) = &on_device {
                (master, optim.m, optim.v) = d.download();
                optim.t = d.t;
            }
            // Only the copy out of the model happens here; the write runs on its own thread.
            let files = checkpoint_files::<O>(cfg, &model, &layout, &master, &optim, done, world)?;
            if let Some(dir) = writer.submit(&cfg.run_dir, done, cfg.train.keep_last, files)? {
                tracing::info!("checkpoint {}", dir.display());
            }
        }
        if stop {
            if rank == 0 {
                tracing::info!("train.time_limit_s reached after step {done} of {steps}: stopping (--resume continues)");
            }
            break;
        }
    }
    progress.finish_and_clear();
    if let Some(dir) = writer.finish()? {
        tracing::info!("checkpoint {}", dir.display());
        checkpoint = dir;
    }
    if checkpoint.as_os_str().is_empty() {
        checkpoint = ckpt::newest_valid(&cfg.run_dir).unwrap_or_default();
    }
    Ok(TrainOutcome { run_dir: cfg.run_dir.clone(), checkpoint, final_eval })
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

/// The weights' precision (validated: bf16 only for the transformer on a GPU).
fn precision(cfg: &RunConfig) -> burn::tensor::FloatDType {
    if cfg.train.precision == "bf16" {
        burn::tensor::FloatDType::BF16
    } else {
        burn::tensor::FloatDType::F32
    }
}

fn check_finite(step: u64, loss: f64, grad_norm: f64) -> anyhow::Result<()> {
    if !loss.is_finite() || !grad_norm.is_finite() {
        bail!("step {step}: non-finite loss {loss} or gradient norm {grad_norm}; stopping before the update");
    }
    Ok(())
}

/// A step's gradient sum: a host buffer, or a flat tensor on the accelerator.
enum Gradient {
    Host(Vec<f32>),
    Device(Tensor<1>),
}

impl Gradient {
    fn new(on_device: bool, total: usize, device: &Device) -> Self {
        if on_device {
            Gradient::Device(Tensor::zeros([total], device))
        } else {
            Gradient::Host(vec![0.0; total])
        }
    }

    /// Adds one micro-batch's gradients, in slot order.
    fn add<M: burn::module::Module>(&mut self, model: &M, grads: &GradientsParams, device: &Device) {
        match self {
            Gradient::Host(acc) => acc.iter_mut().zip(flat::gather_grads(model, grads)).for_each(|(a, x)| *a += x),
            Gradient::Device(acc) => *acc = acc.clone() + flat::gather_grads_device(model, grads, device),
        }
    }

    /// Sums over ranks, the loss sum packed behind the gradient so one reduction carries both.
    /// One rank on a device skips the collective entirely.
    fn all_reduce(self, loss_sum: f64, collective: &dyn Collective) -> (Self, f64) {
        match self {
            Gradient::Device(g) if collective.world_size() == 1 => (Gradient::Device(g), loss_sum),
            Gradient::Device(g) => {
                let n = g.dims()[0];
                let loss = Tensor::<1>::from_data([loss_sum as f32], &g.device());
                let summed = collective.all_reduce_sum_device(Tensor::cat(vec![g, loss], 0));
                let loss_sum: f32 = summed.clone().slice(n..n + 1).into_scalar();
                (Gradient::Device(summed.slice(0..n)), loss_sum as f64)
            }
            Gradient::Host(mut host) => {
                host.push(loss_sum as f32);
                collective.all_reduce_sum(&mut host);
                let loss_sum = host.pop().expect("loss slot") as f64;
                (Gradient::Host(host), loss_sum)
            }
        }
    }
}

/// Restores master weights and AdamW state from a checkpoint; returns the step to continue at.
fn restore(dir: &Path, cfg: &RunConfig, layout: &ParamLayout, master: &mut [f32], optim: &mut AdamW) -> anyhow::Result<u64> {
    let path = dir.join(ckpt::STATE_FILE);
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let state = TrainState::from_bytes(&bytes, &path)?;
    let meta = &state.meta;
    let saved_batch = meta["global_batch"].as_u64().unwrap_or(0);
    ensure!(
        saved_batch == cfg.train.batch_size as u64,
        "{}: saved with global batch {saved_batch}, this run has train.batch_size {}; resuming needs the same global batch",
        path.display(),
        cfg.train.batch_size
    );
    let saved_layout: ParamLayout = serde_json::from_value(meta["layout"].clone())?;
    ensure!(&saved_layout == layout, "{}: the model config differs from the checkpoint's (parameter layout)", path.display());
    let saved_cfg: RunConfig = serde_json::from_value(meta["config"].clone())?;
    ensure!(
        saved_cfg.tokenizer == cfg.tokenizer && saved_cfg.model == cfg.model && saved_cfg.stage == cfg.stage,
        "{}: the model config differs from the checkpoint's",
        path.display()
    );
    let buffer = |name: &str| state.buffer(name).with_context(|| format!("{}: no `{name}` buffer", path.display()));
    master.copy_from_slice(buffer("master")?);
    optim.m.copy_from_slice(buffer("adam_m")?);
    optim.v.copy_from_slice(buffer("adam_v")?);
    optim.t = meta["adam_t"].as_u64().unwrap_or(0);
    Ok(meta["step"].as_u64().unwrap_or(0))
}

/// `run_dir/progress/rank_K`: the last finished step, rewritten every step, so a launcher can
/// tell a slow rank from a hung one.
struct Heartbeat {
    path: PathBuf,
}

impl Heartbeat {
    fn new(run_dir: &Path, rank: usize) -> anyhow::Result<Self> {
        let dir = run_dir.join("progress");
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(format!("rank_{rank}.pid")), std::process::id().to_string())?;
        Ok(Heartbeat { path: dir.join(format!("rank_{rank}")) })
    }
    fn beat(&self, step: u64) -> anyhow::Result<()> {
        std::fs::write(&self.path, step.to_string()).with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Seed of one micro-step's randomness (dropout).
fn step_seed(seed: u64, step: u64, micro_index: u64) -> u64 {
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ micro_index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^ (z >> 31)
}

fn progress_bar(steps: u64, rank: usize) -> ProgressBar {
    if rank != 0 {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg} [{elapsed_precise} < {eta_precise}]")
            .expect("valid template"),
    );
    bar
}

/// The files of a checkpoint as a closure for the writer thread. The training thread only
/// copies the flat state and takes a handle on the model's (immutable) parameter tensors; the
/// bf16 conversion and every serialisation run on the writer.
fn checkpoint_files<O: Objective>(
    cfg: &RunConfig,
    model: &O::Model,
    layout: &ParamLayout,
    master: &[f32],
    optim: &AdamW,
    step: u64,
    world: usize,
) -> anyhow::Result<impl FnOnce() -> Vec<(String, Vec<u8>)> + Send + 'static> {
    let mut meta = HashMap::from([
        ("stage".to_string(), O::NAME.to_string()),
        ("step".to_string(), step.to_string()),
        ("tokenizer_config".to_string(), serde_json::to_string(&cfg.tokenizer)?),
    ]);
    if let Some(m) = &cfg.model {
        meta.insert("transformer_config".to_string(), serde_json::to_string(m)?);
    }
    let model = model.clone();
    let state = TrainState {
        buffers: vec![
            ("adam_m".into(), optim.m.clone()),
            ("adam_v".into(), optim.v.clone()),
            ("master".into(), master.to_vec()),
        ],
        meta: json!({
            "step": step,
            "adam_t": optim.t,
            "world_size": world,
            "global_batch": cfg.train.batch_size,
            "layout": layout,
            "config": cfg,
        }),
    };
    Ok(move || {
        let weights = ckpt::model_safetensors(&model, &meta).expect("weights serialise");
        vec![(ckpt::MODEL_FILE.to_string(), weights), (ckpt::STATE_FILE.to_string(), state.to_bytes())]
    })
}


#[cfg(test)]
mod tests {
    use super::*;

    /// Two ranks holding the same buffer: the sum doubles it.
    struct TwoAlike;

    impl Collective for TwoAlike {
        fn rank(&self) -> usize {
            0
        }
        fn world_size(&self) -> usize {
            2
        }
        fn all_reduce_sum(&self, buf: &mut [f32]) {
            buf.iter_mut().for_each(|x| *x *= 2.0);
        }
        fn broadcast(&self, _: &mut [f32]) {}
    }

    /// With several ranks a device gradient goes through the host collective and comes back
    /// to the device, the loss sum packed behind it; alone, it never leaves the device.
    #[test]
    fn device_gradients_reduce_through_the_host_collective() {
        let device = Device::flex();
        let g = Gradient::Device(Tensor::from_data([1.0f32, -2.0, 3.5], &device));
        let (reduced, loss) = g.all_reduce(0.25, &TwoAlike);
        let Gradient::Device(t) = reduced else { panic!("stays a device gradient") };
        assert_eq!(t.into_data().try_into_vec::<f32>().unwrap(), vec![2.0, -4.0, 7.0]);
        assert_eq!(loss, 0.5);
        let (alone, loss) = Gradient::Device(Tensor::from_data([1.0f32], &device)).all_reduce(0.25, &crate::SingleProcess);
        assert!(matches!(alone, Gradient::Device(_)) && loss == 0.25);
    }
}
