//! The transformer training step on one GPU: tokens/s, MFU and peak memory of our step
//! (forward, backward, flat device AdamW — what `sampo-train` runs with `device = "cuda"`)
//! for SAMPO-S and -B at 64 px (the 64 px tokenizer's code layout), 16-frame sequences.
//! `bench/gpu.sh` runs it beside the PyTorch reference (`bench/python/torch_step.py`, same
//! model and shapes) and prints the ratio.
//!
//! Usage: `bench-gpu --help`.
//!
//! `--attention-chunk-frames` overrides the model config's `attention_chunk_frames` (future
//! frames per query chunk of the attention; `all`: one chunk for every future frame).
//! `--tokenizer` sets the code layout (`tiny.toml` with `--frames 8`: the sequences of
//! `configs/runs/gpu_S_transformer.toml`, whose metrics the step is compared with).
//! `--dropout` is the model's dropout rate: 0 as in the reference, or `config` for the model
//! config's own (SAMPO-S: 0.05), as a `sampo-train` run trains it. `--checkpointing blocks`
//! recomputes each block in the backward (`train.activation_checkpointing`).
//!
//! `--reduce nccl` (feature `nccl`) adds the data-parallel all-reduce to every step, as
//! `sampo-train` runs it with several GPU ranks: one process per GPU under `mpirun` (`--device
//! cuda` binds each to its local rank's GPU; a build with `--features nccl,mpi`), or one rank
//! alone for the 1-GPU baseline of the scaling efficiency. It reports the reduction's share of
//! the step and, after the last step, whether every rank holds bit-identical weights.
//!
//! `bf16`: bf16 weights (cast from the f32 master weights at every update), activations and
//! gradients, f32 master weights, moments, gradient sum and softmax — mixed precision.
//!
//! `--stage tokenizer` times the tokenizer's step instead (frames/s): the tokenizer of
//! `--tokenizer` (the paper's 64 px one by default) on `--batch` clips of `--frames` frames,
//! `--context` observed (the Meta-World recipe's 16 × 8, 2 observed), with `sampo-train`'s
//! objective: L1, both VQ losses, LPIPS (`--lpips`). `bench/gpu.sh tokenizer` runs it beside
//! `bench/python/torch_tokenizer_step.py`.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use burn::prelude::*;
use burn::tensor::Distribution;
use sampo_config::{load_toml, ActivationCheckpointing, DeviceSpec, OptimConfig, TokenizerConfig, TransformerConfig};
use sampo_model::pretrained::lpips::Lpips;
use sampo_model::tokenizer::tokenizer;
use sampo_model::transformer::{transformer, TransformerBatch};
use sampo_ops::trace::Trace;
use sampo_trainer::stage::{ClipShape, Objective, TokenizerBatch, TokenizerObjective};
use sampo_trainer::tensors::ClipTensors;
use sampo_trainer::{Collective, LossParts, Phases, SingleProcess, StepSettings, Trainer};

#[derive(clap::Parser)]
#[command(name = "bench-gpu", version, about = "Tokens/s, MFU and peak memory of the transformer's training step on a GPU")]
struct Cli {
    /// The GPU (`cuda` binds each rank to its local rank's GPU).
    #[arg(long, default_value = "cuda:0")]
    device: DeviceSpec,
    /// Model sizes, comma-separated (`configs/model/<size>.toml`).
    #[arg(long, default_value = "S,B")]
    sizes: String,
    /// Precisions, comma-separated (`f32`, `bf16`).
    #[arg(long, default_value = "f32,bf16")]
    precision: String,
    /// Clips per step.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Frames per clip (2 observed).
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Timed steps (and as many profiled ones).
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// The data-parallel all-reduce in every step.
    #[arg(long, value_enum, default_value_t = Reduce::None)]
    reduce: Reduce,
    /// Future frames per query chunk of the attention (`all`: one chunk); default: the model config's.
    #[arg(long)]
    attention_chunk_frames: Option<String>,
    /// The tokenizer config whose code layout the sequences have.
    #[arg(long, default_value = "configs/tokenizer/64px.toml")]
    tokenizer: String,
    /// Dropout rate, or `config` for the model config's own.
    #[arg(long, default_value = "0")]
    dropout: String,
    /// `none`, or `blocks`: the transformer's blocks recomputed in the backward
    /// (`train.activation_checkpointing`).
    #[arg(long, default_value = "none")]
    checkpointing: ActivationCheckpointing,
    /// Which stage's step: `transformer` (the sizes of `--sizes`), or `tokenizer` (the
    /// tokenizer of `--tokenizer` with the recipe's losses: L1, both VQ losses and LPIPS).
    #[arg(long, value_enum, default_value_t = Stage::Transformer)]
    stage: Stage,
    /// The LPIPS weights of the tokenizer's perceptual term (`--stage tokenizer`).
    #[arg(long, default_value = "weights/lpips_alexnet.safetensors")]
    lpips: std::path::PathBuf,
    /// Observed frames per clip (`--stage tokenizer`; the transformer's sequences have 2).
    #[arg(long, default_value_t = 2)]
    context: usize,
    /// A `sampo-train` run dir whose training windows to report beside the step (`train_run`:
    /// the median tokens/s and data-wait share of its windows after the first, which holds
    /// start-up), for the ratio of the trainer's throughput to the bare step's.
    #[arg(long)]
    train_run: Option<std::path::PathBuf>,
    /// After timing, 3 more steps under torch's profiler, their Chrome trace written into this
    /// folder as `sampo-<stage>-<size>-<precision>.json` (bench/python/kernel_table.py reads it).
    #[arg(long)]
    trace: Option<std::path::PathBuf>,
    /// Run each backward on the step's own thread, not on torch's autograd thread for the GPU
    /// (the trainer's way), for the comparison of the two.
    #[arg(long)]
    backward_in_caller: bool,
    /// Record the micro-step as a CUDA graph after the first step and replay it
    /// (`train.cuda_graphs`).
    #[arg(long)]
    cuda_graphs: bool,
}

/// The training stage whose step is timed.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Stage {
    Transformer,
    Tokenizer,
}

/// How gradients are summed across ranks in the benchmarked step.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Reduce {
    /// One rank, no all-reduce.
    None,
    /// NCCL in GPU memory (a build with the `nccl` feature), one process per GPU under `mpirun`.
    Nccl,
}

fn main() -> anyhow::Result<()> {
    let cli = <Cli as clap::Parser>::parse();
    let train_run = cli.train_run.as_deref().map(train_windows).transpose()?;
    let gpu_spec = cli.device;
    let reduction = reduction(cli.reduce, gpu_spec)?;
    let collective: &dyn Collective = reduction.as_deref().unwrap_or(&SingleProcess);
    let local_rank = collective.local_rank();
    let base = sampo_trainer::device::select(gpu_spec, local_rank)?;
    let device = base.clone().autodiff();
    // Compiled before the warm-up, as sampo-train does at start, not in a timed backward.
    let _ = fused_kernels(&base);
    let (batch, frames, steps) = (cli.batch, cli.frames, cli.steps);
    let tok: TokenizerConfig = load_toml(Path::new(&cli.tokenizer))?;
    let optim: OptimConfig = toml::from_str("lr = 1e-4\nbeta2 = 0.95\nweight_decay = 0.05\n")?;
    if cli.stage == Stage::Tokenizer {
        for precision in cli.precision.split(',') {
            tokenizer_step(&cli, &tok, &optim, precision, collective, &base)?;
        }
        return Ok(());
    }
    let (dropout, sizes, precisions) = (&cli.dropout, &cli.sizes, &cli.precision);
    let runs = sizes.split(',').flat_map(|s| precisions.split(',').map(move |p| (s.to_string(), p.to_string())));
    for (size, precision) in runs {
        let dtype = sampo_ops::device::float_dtype(precision.parse().map_err(anyhow::Error::msg)?);
        let mut cfg: TransformerConfig = load_toml(Path::new(&format!("configs/model/{size}.toml")))?;
        if dropout != "config" {
            let rate = dropout.parse().ok().filter(|r| (0.0..1.0).contains(r));
            cfg.dropout = Some(rate.with_context(|| format!("--dropout {dropout:?}: a rate in [0, 1), or `config`"))?);
        }
        match cli.attention_chunk_frames.as_deref() {
            None => {}
            Some("all") => cfg.attention_chunk_frames = None,
            Some(n) => cfg.attention_chunk_frames = Some(n.parse().with_context(|| format!("--attention-chunk-frames {n:?}: a count, or `all`"))?),
        }
        let model = transformer(&cfg, &tok, &device).with_checkpointed_blocks(cli.checkpointing == ActivationCheckpointing::Blocks);
        let settings = StepSettings { grad_clip: 1.0, dtype, seed: 0 };
        let mut trainer = Trainer::new(model, &optim, settings, collective, &base);
        trainer.backward_in_caller = cli.backward_in_caller;
        trainer.use_cuda_graphs(cli.cuda_graphs);
        let (tc, tf) = (2, frames - 2);
        let (n_lat, n) = (tok.latent_size().pow(2), tok.future_tokens());
        let len = tc * n_lat + tf * n;
        let normal = Distribution::Normal(0.0, 1.0);
        let b = TransformerBatch {
            context_f_hat: Tensor::<4>::random([batch, tc, n_lat, tok.embed_dim], normal, &device).cast(dtype),
            teacher_forcing: Tensor::<4>::random([batch, tf, n - 1, tok.embed_dim], normal, &device).cast(dtype),
            actions: Tensor::<3>::random([batch, tf, cfg.action_dim], normal, &device).cast(dtype),
            targets: Tensor::<2>::random([batch, tf * n], Distribution::Uniform(0.0, tok.codebook_size as f64 - 1.0), &base).int().autodiff(),
            rewards: None,
            prompt: None,
        };
        let loss = |model: &sampo_model::transformer::SampoTransformer, b: &TransformerBatch| (model.loss(b).total(), LossParts::default());
        let trace = trace_path(&cli, &format!("transformer-{size}-{precision}"))?;
        let timing = time_steps(&mut trainer, &[b], loss, steps, gpu_spec, local_rank, trace.as_deref())?;
        let world = collective.world_size();
        let params_equal = reduction.as_ref().map(|c| same_on_every_rank(c.as_ref(), &trainer.optimizer().master));
        if collective.rank() != 0 {
            continue;
        }
        let layout = trainer.layout();
        let embeddings: usize = layout
            .params
            .iter()
            .filter(|p| ["level_embed", "pos_context", "pos_future", "start_token"].iter().any(|e| p.path.starts_with(e)))
            .map(|p| p.len())
            .sum();
        let (w, d) = (cfg.width(), cfg.depth);
        let flops = 6.0 * (layout.total - embeddings) as f64 * (batch * len) as f64 + 12.0 * (d * batch * len * len * w) as f64;
        println!(
            "{}",
            serde_json::json!({
                "impl": "sampo", "size": size, "precision": precision, "depth": d, "batch": batch, "seq_len": len, "params": layout.total,
                "ranks": world, "step_s": timing.step_s, "forward_s": timing.phases.forward_s, "backward_s": timing.phases.backward_s,
                "reduce_s": timing.phases.reduce_s, "update_s": timing.phases.update_s,
                "params_equal_across_ranks": params_equal, "attention_chunk_frames": cfg.attention_chunk_frames, "dropout": cfg.dropout(), "checkpointing": cli.checkpointing.to_string(), "backward_in_caller": cli.backward_in_caller, "cuda_graphs": cli.cuda_graphs, "cuda_graph": graph_status(&trainer), "fused_kernels": fused_kernels(&base), "tokens_per_s": (batch * len) as f64 / timing.step_s, "flops_per_step": flops, "peak_mem_gb": timing.peak_mem_gb, "loss": timing.last_loss,
                "train_run": train_run,
            })
        );
    }
    Ok(())
}

/// Where our fused kernels stand (compiled and launched how often, or why not), null off a GPU.
fn fused_kernels(device: &Device) -> Option<String> {
    sampo_ops::kernels::status(device).map(|status| status.to_string())
}

/// Where `--cuda-graphs` stands after the timed steps: `recorded`, why not, or null when off.
fn graph_status<M: burn::module::Module + Clone>(trainer: &Trainer<'_, M>) -> Option<String> {
    trainer.cuda_graph().map(|status| status.map_or_else(str::to_string, |()| "recorded".to_string()))
}

/// What [`time_steps`] measured.
struct Timing {
    /// Seconds a step, synced only where `sampo-train` syncs.
    step_s: f64,
    /// Each phase's seconds a step, from the profiled pass.
    phases: Phases,
    /// Peak device memory over both passes (a GPU's).
    peak_mem_gb: Option<f64>,
    last_loss: f64,
}

/// `sampo-train`'s own step, timed: as many warm-up steps as timed ones, 3 at most (one
/// before a single timed step, as `max-batch` runs it and PyTorch's side with `--warmup 1`),
/// then `steps` that sync only where it does (once: the gradient norm and the loss read back
/// together for the finiteness check), then `steps` profiled ones, each phase ending on a
/// one-element read-back, so its time is the GPU's, not the launch queue's: forward (to the
/// loss), backward (to the flat gradient), all-reduce (with `--reduce`), clipping and AdamW.
/// The PyTorch references time their steps the same two ways. With `trace`, [`TRACED_STEPS`]
/// more steps run under torch's profiler, whose trace goes there.
fn time_steps<M: burn::module::Module + Clone, B: sampo_trainer::GraphInput + 'static>(
    trainer: &mut Trainer<'_, M>,
    batches: &[B],
    loss: impl Fn(&M, &B) -> (Tensor<1>, LossParts),
    steps: usize,
    gpu_spec: DeviceSpec,
    local_rank: usize,
    trace: Option<&Path>,
) -> anyhow::Result<Timing> {
    let mut step = 0u64;
    let mut run = |trainer: &mut Trainer<'_, M>| -> anyhow::Result<sampo_trainer::StepStats> {
        step += 1;
        trainer.step(step, 1e-4, batches, &loss)
    };
    for _ in 0..steps.clamp(1, 3) {
        run(trainer)?;
    }
    // A replay allocates nothing: a recorded step's intermediates were allocated while it
    // was recorded, in the warm-up, so its peak keeps the warm-up's.
    if trainer.cuda_graph() != Some(Ok(())) {
        sampo_ops::device::take_memory_peak(gpu_spec, local_rank);
    }
    let start = Instant::now();
    let mut last_loss = 0.0;
    for _ in 0..steps {
        last_loss = run(trainer)?.loss;
    }
    let _: f32 = trainer.optimizer().master.clone().slice(0..1).into_scalar();
    let step_s = start.elapsed().as_secs_f64() / steps as f64;
    trainer.profile = true;
    let mut phases = Phases::default();
    for _ in 0..steps {
        phases += run(trainer)?.phases;
    }
    trainer.profile = false;
    let per_step = |p: f64| p / steps as f64;
    let phases = Phases {
        forward_s: per_step(phases.forward_s),
        backward_s: per_step(phases.backward_s),
        reduce_s: per_step(phases.reduce_s),
        update_s: per_step(phases.update_s),
    };
    let peak_mem_gb = sampo_ops::device::take_memory_peak(gpu_spec, local_rank).map(|b| b as f64 / 1e9);
    if let Some(path) = trace {
        let device = trainer.optimizer().master.device();
        Trace::record(&device, path, || -> anyhow::Result<()> {
            for _ in 0..TRACED_STEPS {
                run(trainer)?;
            }
            let _: f32 = trainer.optimizer().master.clone().slice(0..1).into_scalar();
            Ok(())
        })
        .context("--trace records what torch runs: this device is flex")??;
        eprintln!("bench-gpu: {TRACED_STEPS} steps traced into {}", path.display());
    }
    Ok(Timing { step_s, phases, peak_mem_gb, last_loss })
}

/// Steps a `--trace` records: the PyTorch references trace as many.
const TRACED_STEPS: usize = 3;

/// Where `--trace` puts the trace of `run`, the folder made; `None` without `--trace`.
fn trace_path(cli: &Cli, run: &str) -> anyhow::Result<Option<std::path::PathBuf>> {
    let Some(dir) = &cli.trace else { return Ok(None) };
    std::fs::create_dir_all(dir).with_context(|| format!("--trace {}", dir.display()))?;
    Ok(Some(dir.join(format!("sampo-{run}.json"))))
}

/// The tokenizer's training step at `precision`: `--batch` clips of `--frames` frames
/// (`--context` observed), random frames in `[-1, 1]`, the objective `sampo-train` trains
/// with (L1, both VQ losses, LPIPS at weight 1), as one JSON line.
fn tokenizer_step(cli: &Cli, tok: &TokenizerConfig, optim: &OptimConfig, precision: &str, collective: &dyn Collective, base: &Device) -> anyhow::Result<()> {
    let dtype = sampo_ops::device::float_dtype(precision.parse().map_err(anyhow::Error::msg)?);
    let device = base.clone().autodiff();
    let (batch, frames, context) = (cli.batch, cli.frames, cli.context);
    anyhow::ensure!(context >= 1 && context < frames, "--context {context}: at least 1 and fewer than --frames {frames}");
    let perceptual = Lpips::load(&cli.lpips, &device).with_context(|| format!("--lpips {}", cli.lpips.display()))?;
    let shape = ClipShape { frames, context, size: tok.image_size, action_dim: 1, future_window: frames - context };
    let objective = TokenizerObjective { shape, device: base.clone(), perceptual: Some((perceptual, 1.0)), code_noise: None };
    let settings = StepSettings { grad_clip: 1.0, dtype, seed: 0 };
    let mut trainer = Trainer::new(tokenizer(tok, &device), optim, settings, collective, base);
    trainer.backward_in_caller = cli.backward_in_caller;
    trainer.use_cuda_graphs(cli.cuda_graphs);
    let size = tok.image_size;
    let clip = ClipTensors { frames: Tensor::<5>::random([batch, frames, 3, size, size], Distribution::Uniform(-1.0, 1.0), &device), prompts: None };
    let b = TokenizerBatch { clips: clip, replaced_codes: None };
    let trace = trace_path(cli, &format!("tokenizer-{precision}"))?;
    let timing = time_steps(&mut trainer, &[b], |m, b| objective.loss(m, b), cli.steps, cli.device, collective.local_rank(), trace.as_deref())?;
    if collective.rank() == 0 {
        let p = &timing.phases;
        println!(
            "{}",
            serde_json::json!({
                "impl": "sampo", "stage": "tokenizer", "precision": precision, "batch": batch, "frames": frames, "context": context,
                "image_size": size, "params": trainer.layout().total, "step_s": timing.step_s, "forward_s": p.forward_s,
                "backward_s": p.backward_s, "update_s": p.update_s, "frames_per_s": (batch * frames) as f64 / timing.step_s,
                "peak_mem_gb": timing.peak_mem_gb, "loss": timing.last_loss, "backward_in_caller": cli.backward_in_caller, "cuda_graphs": cli.cuda_graphs, "cuda_graph": graph_status(&trainer),
            })
        );
    }
    Ok(())
}

/// A run's training windows after the first: how many, and their median tokens/s and
/// data-wait share.
fn train_windows(run_dir: &Path) -> anyhow::Result<serde_json::Value> {
    let lines = sampo_checkpoint::metrics::train_lines(run_dir).with_context(|| format!("{}: no metrics log", run_dir.display()))?;
    let windows = &lines[lines.len().min(1)..];
    anyhow::ensure!(!windows.is_empty(), "{}: fewer than two training windows", run_dir.display());
    let median = |f: fn(&sampo_checkpoint::metrics::TrainLine) -> f64| {
        let mut v: Vec<f64> = windows.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Ok(serde_json::json!({
        "windows": windows.len(),
        "median_tokens_per_s": median(|t| t.tokens_per_s),
        "median_data_wait_share": median(|t| t.data_wait_share),
    }))
}

/// The collective `--reduce` asks for: none, or NCCL over the ranks this process was
/// launched into.
#[cfg_attr(not(feature = "nccl"), allow(unused_variables))]
fn reduction(kind: Reduce, gpu_spec: DeviceSpec) -> anyhow::Result<Option<Box<dyn sampo_trainer::Collective>>> {
    match kind {
        Reduce::None => Ok(None),
        #[cfg(feature = "nccl")]
        Reduce::Nccl => {
            let host = sampo_trainer::collective::launched()?;
            let gpu = gpu_spec.gpu_index(host.local_rank()).ok_or_else(|| anyhow::anyhow!("--reduce nccl needs a cuda device"))?;
            Ok(Some(Box::new(sampo_trainer::nccl::NcclCollective::init(host, gpu)?)))
        }
        #[cfg(not(feature = "nccl"))]
        Reduce::Nccl => {
            let _ = gpu_spec;
            anyhow::bail!("--reduce nccl needs a build with the nccl feature")
        }
    }
}

/// Whether every rank's weights equal rank 0's, bit for bit (rank 0's copy broadcast over the
/// host collective).
fn same_on_every_rank(c: &dyn sampo_trainer::Collective, master: &Tensor<1>) -> bool {
    let mine = sampo_ops::device::download(master.clone());
    let mut rank0 = mine.clone();
    c.broadcast(&mut rank0);
    let same = mine.iter().zip(&rank0).all(|(a, b)| a.to_bits() == b.to_bits());
    let mut agree = [if same { 0.0 } else { 1.0 }];
    c.all_reduce_sum(&mut agree);
    agree[0] == 0.0
}
