//! `sampo-eval`: rollouts from a trained transformer + tokenizer (their bf16
//! `model.safetensors` only) on test videos, scored as the paper does; writes `report.json`
//! and `grid.png` to `--out`.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context};
use burn::prelude::*;
use burn::tensor::FloatDType;
use clap::Parser;
use sampo_checkpoint as ckpt;
use sampo_config::{DeviceSpec, MixtureConfig, Precision, RunConfig, StageConfig, TokenizerConfig, TransformerConfig};
use sampo_data::prompt::PromptSpec;
use sampo_data::{ClipRef, IndexOptions, MixtureIndex, Split};
use sampo_eval::i3d::I3d;
use sampo_eval::lpips::Lpips;
use sampo_eval::protocol::{evaluate, MetricNets, Protocol};
use sampo_eval::report::{report, table, write_grid, Sources};
use sampo_model::rollout::Attention;
use sampo_model::tokenizer::{tokenizer, AsymmetricTokenizer};
use sampo_model::transformer::{transformer, SampoTransformer};
use sampo_ops::sample::SamplingConfig;
use serde_json::json;

#[derive(Parser)]
#[command(name = "sampo-eval", version, about = "Video-prediction metrics of a SAMPO checkpoint")]
struct Cli {
    /// Transformer checkpoint: a checkpoint folder, a run dir (its newest valid checkpoint),
    /// or an object-store URL of either.
    #[arg(long)]
    checkpoint: String,
    /// Tokenizer checkpoint (same forms); default: the `tokenizer_checkpoint` of the
    /// transformer's run (`config.json` beside its checkpoints).
    #[arg(long)]
    tokenizer: Option<String>,
    /// Test data: a data root (path or URL) or a mixture `.toml`; default: the run's.
    #[arg(long)]
    data: Option<String>,
    /// Data root for a `--data` mixture file (default: the run's `data.root`).
    #[arg(long)]
    data_root: Option<String>,
    /// Samples per test video.
    #[arg(long, default_value_t = 100)]
    samples: usize,
    /// Observed frames (BAIR 1; RoboNet and 1X 2).
    #[arg(long, default_value_t = 2)]
    context: usize,
    /// Predicted frames (BAIR 15; RoboNet and 1X 10).
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Rollouts per batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Test videos to use (default: every test episode).
    #[arg(long)]
    videos: Option<usize>,
    /// Keep the `k` most likely codes.
    #[arg(long, default_value_t = 100)]
    top_k: usize,
    /// Nucleus mass.
    #[arg(long, default_value_t = 1.0)]
    top_p: f64,
    /// Sampling temperature (0 = greedy).
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    /// Sampling seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Recompute the whole sequence at every scale instead of using the KV cache.
    #[arg(long)]
    no_cache: bool,
    /// Roll out past the sequence length the model was trained on.
    #[arg(long)]
    allow_extrapolation: bool,
    /// Evaluate a prompted model without its motion prompts.
    #[arg(long)]
    no_prompt: bool,
    /// Where rollouts and the metric networks run: `cpu` (LibTorch's CPU kernels where the
    /// build has them, else flex), `flex`, or `cuda[:N]` or `libtorch-cpu` (a build with the
    /// `tch` feature: `bash scripts/test.sh` builds it for the CPU, `bash bench/gpu.sh build`
    /// for the GPU).
    #[arg(long, default_value = "cpu")]
    device: DeviceSpec,
    /// The weights of the transformer and the tokenizer's decoders during rollouts: `bf16` or
    /// `f32` (default: f32 on `cpu` and `flex`, bf16 elsewhere). The tokenizer's encoders and
    /// quantisers and the metric networks run in f32.
    #[arg(long)]
    precision: Option<Precision>,
    /// Folder with `lpips_{--lpips-net}.safetensors` and `i3d_kinetics400.safetensors`
    /// (`scripts/setup.sh` converts them); a missing one is reported missing, never 0.
    #[arg(long, default_value = "weights")]
    weights: PathBuf,
    /// LPIPS network: `vgg16` (the paper's) or `alexnet`.
    #[arg(long, default_value = "vgg16", value_parser = ["vgg16", "alexnet"])]
    lpips_net: String,
    /// Score a dataset that has no test episodes on its training episodes (it is refused
    /// otherwise: a model is never scored on what it trained on without saying so).
    #[arg(long)]
    allow_train_split: bool,
    /// The episodes to score: `test`, or `val` (the run's validation episodes, held out from
    /// training as `data.val_fraction` says): sampling settings are chosen on `val` so that
    /// the test episodes stay unseen until the final score.
    #[arg(long, value_enum, default_value_t = ScoredSplit::Test)]
    split: ScoredSplit,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

/// The episodes `sampo-eval` scores.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ScoredSplit {
    /// The test episodes, seen by nothing before.
    Test,
    /// The run's validation episodes.
    Val,
}

impl ScoredSplit {
    fn split(self) -> Split {
        match self {
            ScoredSplit::Test => Split::Test,
            ScoredSplit::Val => Split::Val,
        }
    }
}

fn main() {
    // Colour only on a terminal: a log file or a batch job's output stays plain text.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init();
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}

/// The transformer and the tokenizer it was trained over: where both checkpoints are and what
/// they were trained as, read from their metadata and the run's config without loading any
/// weights.
struct TrainedPair {
    model_path: PathBuf,
    tok_path: PathBuf,
    tok_cfg: TokenizerConfig,
    model_cfg: TransformerConfig,
    run_config: Option<RunConfig>,
}

struct Models {
    tok: AsymmetricTokenizer,
    model: SampoTransformer,
}

fn locate(cli: &Cli) -> anyhow::Result<TrainedPair> {
    let scratch = ckpt::run_dir::downloads_in(&cli.out);
    let model = ckpt::resolve(&cli.checkpoint, &scratch)?;
    let model_path = model.model_file();
    let meta = ckpt::ModelMeta::read(&model_path)?;
    let model_cfg = meta.transformer(&model_path)?.clone();
    let tok_cfg = meta.tokenizer.clone();
    let run_config = match &model.run_dir {
        Some(dir) => ckpt::RunDir::new(dir).read_config()?,
        None => None,
    };
    let tok_source = match (&cli.tokenizer, &run_config) {
        (Some(t), _) => t.clone(),
        (None, Some(c)) => match &c.stage {
            StageConfig::Transformer { tokenizer_checkpoint, .. } => tokenizer_checkpoint.to_string_lossy().into_owned(),
            StageConfig::Tokenizer => anyhow::bail!("{}: a tokenizer's run, not a transformer's", cli.checkpoint),
        },
        (None, None) => anyhow::bail!("{}: no run config beside it; pass --tokenizer", cli.checkpoint),
    };
    let tok_located = ckpt::resolve(&tok_source, &scratch)?;
    let tok_path = tok_located.model_file();
    let tok_meta = ckpt::ModelMeta::read(&tok_path)?;
    tok_meta.expect_stage(sampo_config::Stage::Tokenizer, &tok_path)?;
    let tok_stored = tok_meta.tokenizer;
    ensure!(tok_stored == tok_cfg, "{}: a different tokenizer than the one {} was trained on", tok_path.display(), model_path.display());
    meta.expect_tokenizer(&tok_located)?;
    Ok(TrainedPair { model_path, tok_path, tok_cfg, model_cfg, run_config })
}

fn load_models(at: &TrainedPair, device: &Device, dtype: FloatDType) -> anyhow::Result<Models> {
    tracing::info!("transformer {} ({dtype:?}) over tokenizer {}", at.model_path.display(), at.tok_path.display());
    let tok = ckpt::load_model(tokenizer(&at.tok_cfg, device), &at.tok_path)?;
    let model = ckpt::load_model(transformer(&at.model_cfg, &at.tok_cfg, device), &at.model_path)?;
    Ok(Models { tok: tok.cast_decoders(dtype), model: model.cast_weights(dtype) })
}

/// `--precision`, or bf16 off the host (the precision checkpoints store the weights in) and
/// f32 on it.
fn weight_dtype(cli: &Cli) -> FloatDType {
    let default = if cli.device.is_host() { Precision::F32 } else { Precision::Bf16 };
    sampo_ops::device::float_dtype(cli.precision.unwrap_or(default))
}

/// The episodes to score: every dataset's test episodes (or, with `--split val`, its
/// validation episodes). A dataset without any is refused, naming it, unless
/// `--allow-train-split` scores its training episodes instead.
fn scored_episodes(cli: &Cli, index: &MixtureIndex) -> anyhow::Result<Vec<(usize, Split, usize)>> {
    if cli.split == ScoredSplit::Val {
        return validation_episodes(index);
    }
    let mut episodes = Vec::new();
    for (d, dataset) in index.datasets.iter().enumerate() {
        let split = match index.episode_count(d, Split::Test) {
            0 if cli.allow_train_split => {
                tracing::warn!("{}: no test episodes; scoring its training episodes (--allow-train-split)", dataset.name);
                Split::Train
            }
            0 => anyhow::bail!(
                "{}/{}: no test episodes (test_eps_*.npz, or an RLDS dataset's test_split); pass --allow-train-split to score its training episodes",
                index.store.url(),
                dataset.name
            ),
            _ => Split::Test,
        };
        episodes.extend((0..index.episode_count(d, split)).map(|e| (d, split, e)));
    }
    Ok(episodes)
}

/// Every dataset's validation episodes; a dataset without any is refused, naming it.
fn validation_episodes(index: &MixtureIndex) -> anyhow::Result<Vec<(usize, Split, usize)>> {
    let mut episodes = Vec::new();
    for (d, dataset) in index.datasets.iter().enumerate() {
        let n = index.episode_count(d, Split::Val);
        ensure!(n > 0, "{}/{}: no validation episodes (val_eps_*.npz, or data.val_fraction of its training episodes)", index.store.url(), dataset.name);
        episodes.extend((0..n).map(|e| (d, Split::Val, e)));
    }
    Ok(episodes)
}

/// Refuses a protocol whose clips would run past the end of a scored episode (the last frame
/// would repeat and be scored as a prediction) or past the sequence the model was trained on.
fn check_protocol_fits(cli: &Cli, at: &TrainedPair, index: &MixtureIndex, episodes: &[(usize, Split, usize)]) -> anyhow::Result<()> {
    let t = cli.context + cli.horizon;
    let shortest = episodes
        .iter()
        .map(|&(d, split, e)| (index.episode_len(d, split, e), index.clip_span(d, t), index.episode_key(d, split, e)))
        .filter(|(len, span, _)| len < span)
        .min_by_key(|(len, _, _)| *len);
    if let Some((len, span, key)) = shortest {
        anyhow::bail!("--context {} + --horizon {} spans {span} source frames, but episode {key} has {len}: shorten the horizon", cli.context, cli.horizon);
    }
    let trained = at.run_config.as_ref().map(|c| c.data.sequence_length);
    match trained {
        Some(n) if t > n && !cli.allow_extrapolation => anyhow::bail!(
            "--context {} + --horizon {} = {t} frames is longer than the {n} the model was trained on (data.sequence_length); pass --allow-extrapolation to roll out past it",
            cli.context,
            cli.horizon
        ),
        None => tracing::warn!("no run config: cannot check {t} frames against the trained sequence length"),
        _ => {}
    }
    Ok(())
}

/// The test index: `--data` as a root or a mixture file, the run's otherwise; with motion
/// prompts (the run's settings, or the defaults) for a prompted model.
fn test_index(cli: &Cli, m: &TrainedPair) -> anyhow::Result<MixtureIndex> {
    let run_data = m.run_config.as_ref().map(|c| &c.data);
    let run_root = run_data.map(|d| d.root.clone());
    let run_mixture = || -> anyhow::Result<MixtureConfig> { Ok(run_data.context("no --data and no run config to take the mixture from")?.mixture.clone()) };
    let (root, mixture) = match &cli.data {
        Some(d) if d.ends_with(".toml") => {
            let mixture: MixtureConfig = sampo_config::load_toml(Path::new(d))?;
            let root = cli.data_root.clone().or(run_root).context("--data is a mixture file: pass --data-root")?;
            (root, mixture)
        }
        Some(root) => (root.clone(), run_mixture()?),
        None => (run_root.context("no --data and no run config to take data.root from")?, run_mixture()?),
    };
    let motion_prompt = (m.model_cfg.motion_prompt && !cli.no_prompt).then(|| -> anyhow::Result<PromptSpec> {
        let config = run_data.and_then(|d| d.motion_prompt.clone()).unwrap_or_default();
        Ok(PromptSpec { config, context_frames: cli.context })
    });
    // The run's validation share, so that `--split val` scores the episodes training held out.
    let val_fraction = run_data.map_or(IndexOptions::default().val_fraction, |d| d.val_fraction);
    let options = IndexOptions { motion_prompt: motion_prompt.transpose()?, val_fraction, ..Default::default() };
    Ok(MixtureIndex::build_with(&root, &mixture, options)?)
}

fn metric_nets(weights: &Path, lpips_net: &str, device: &Device, missing: &mut Vec<(String, String)>) -> MetricNets {
    let lpips = Lpips::load(&weights.join(format!("lpips_{lpips_net}.safetensors")), device).map_err(|e| missing.push(("lpips".into(), e.to_string()))).ok();
    let i3d = I3d::load(&weights.join("i3d_kinetics400.safetensors"), device).map_err(|e| missing.push(("fvd".into(), e.to_string()))).ok();
    for (metric, why) in missing.iter() {
        tracing::warn!("{metric} will be reported as missing: {why}");
    }
    MetricNets { lpips, i3d }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    ensure!(cli.samples >= 1 && cli.batch >= 1, "--samples and --batch must be >= 1");
    ensure!(cli.context >= 1 && cli.horizon >= 1, "--context and --horizon must be >= 1");
    let located = locate(&cli)?;
    let index = test_index(&cli, &located)?;
    let episodes = scored_episodes(&cli, &index)?;
    check_protocol_fits(&cli, &located, &index, &episodes)?;
    let device = sampo_ops::device::select(cli.device, sampo_ops::device::local_rank())?;
    std::fs::create_dir_all(&cli.out).with_context(|| format!("creating {}", cli.out.display()))?;
    let m = load_models(&located, &device, weight_dtype(&cli))?;
    let t = cli.context + cli.horizon;
    let mut videos: Vec<(Split, ClipRef)> = episodes.iter().map(|&(d, split, e)| (split, index.first_clip(d, split, e, t))).collect();
    if let Some(n) = cli.videos {
        videos.truncate(n);
    }
    ensure!(videos.len() >= 2, "{} test video(s) to score (--videos, or the test episodes): FVD and intervals need at least 2", videos.len());
    let mut missing = Vec::new();
    let nets = metric_nets(&cli.weights, &cli.lpips_net, &device, &mut missing);
    let protocol = Protocol {
        samples: cli.samples,
        context: cli.context,
        horizon: cli.horizon,
        batch: cli.batch,
        sampling: SamplingConfig { top_k: cli.top_k, top_p: cli.top_p, temperature: cli.temperature },
        seed: cli.seed,
        attention: if cli.no_cache { Attention::Recompute } else { Attention::Cached },
    };
    tracing::info!("{} {} videos × {} samples, {} + {} frames", videos.len(), cli.split.split().prefix(), cli.samples, cli.context, cli.horizon);
    let size = located.tok_cfg.image_size;
    let outcome = evaluate(&m.tok, &m.model, &nets, &index, &videos, size, located.model_cfg.action_dim, &protocol, &device)?;
    let summaries = outcome.summarise(cli.seed);
    let files = json!({ "transformer": located.model_path, "tokenizer": located.tok_path, "data": index.store.url() });
    let sources = Sources { files, lpips_net: nets.lpips.as_ref().map(|l| l.trunk().name()) };
    let rep = report(&outcome, &summaries, &protocol, &sources, &missing);
    std::fs::write(cli.out.join("report.json"), serde_json::to_string_pretty(&rep)?)?;
    // The report is written; a missing font costs the picture only.
    if let Err(err) = write_grid(&cli.out.join("grid.png"), &outcome.shown, cli.context, t, size) {
        tracing::warn!("no grid.png: {err:#}");
    }
    println!(
        "{} {} videos × {} samples, {} + {} frames, {:.2} s/video; 90 % bootstrap intervals over videos; LPIPS {}",
        videos.len(),
        cli.split.split().prefix(),
        cli.samples,
        cli.context,
        cli.horizon,
        outcome.rollout_s_per_video,
        sources.lpips_net.unwrap_or("missing")
    );
    if cli.split == ScoredSplit::Val {
        println!("scored on the validation episodes (--split val), not the test episodes");
    }
    let on_train = outcome.scored_on_train();
    if !on_train.is_empty() {
        println!("scored on their training episodes (--allow-train-split): {}", on_train.join(", "));
    }
    println!("{}", table(&summaries));
    println!("→ {}", cli.out.join("report.json").display());
    Ok(())
}
