//! `sampo-train --config FILE [--set key=value ...]`: one training worker.

use clap::Parser;
use sampo_config::{RunConfig, WorkerEnv};
use sampo_trainer::{train, Collective};

#[derive(Parser)]
#[command(name = "sampo-train", version, about = "Train a SAMPO tokenizer or transformer")]
struct Cli {
    #[command(flatten)]
    run: sampo_config::cli::RunArgs,
}

/// NCCL for the device gradients when several ranks train on GPUs and `train.gpu_reduce` is
/// `nccl` (the default); the host collective otherwise.
fn with_gpu_reduce(host: Box<dyn Collective>, cfg: &RunConfig) -> anyhow::Result<Box<dyn Collective>> {
    match cfg.device.gpu_index(host.local_rank()) {
        Some(gpu) if host.world_size() > 1 && cfg.train.gpu_reduce == sampo_config::GpuReduce::Nccl => nccl(host, gpu),
        _ => Ok(host),
    }
}

#[cfg(feature = "nccl")]
fn nccl(host: Box<dyn Collective>, gpu: usize) -> anyhow::Result<Box<dyn Collective>> {
    Ok(Box::new(sampo_trainer::nccl::NcclCollective::init(host, gpu)?))
}

#[cfg(not(feature = "nccl"))]
fn nccl(host: Box<dyn Collective>, _: usize) -> anyhow::Result<Box<dyn Collective>> {
    tracing::warn!("built without NCCL (feature nccl): gradients are summed through host memory");
    Ok(host)
}

/// Logs to stderr, and where `sampo-launch` names a log folder to `rank_K.log` there;
/// only rank 0 keeps the console.
/// With `train.profile`, also a Chrome trace of the trainer's spans (the steps' phases, data
/// waits, validations, checkpoints) in the run dir; the guard writes its end when dropped.
fn init_logging(env: &WorkerEnv, cfg: &RunConfig) -> Option<tracing_chrome::FlushGuard> {
    use tracing_subscriber::fmt::writer::{BoxMakeWriter, MakeWriterExt};
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let rank = sampo_trainer::collective::launcher_rank();
    let file = env.log_dir.as_ref().and_then(|dir| {
        let path = sampo_checkpoint::run_dir::rank_log_in(dir, rank);
        std::fs::OpenOptions::new().create(true).append(true).open(path).ok()
    });
    let writer = match (file, rank) {
        (Some(f), 0) => BoxMakeWriter::new(std::io::stderr.and(std::sync::Mutex::new(f))),
        (Some(f), _) => BoxMakeWriter::new(std::sync::Mutex::new(f)),
        (None, _) => BoxMakeWriter::new(std::io::stderr),
    };
    let console = tracing_subscriber::fmt::layer().with_writer(writer).with_ansi(false).with_filter(filter);
    let trace = trace_file(cfg, rank).map(|file| {
        let (layer, guard) = tracing_chrome::ChromeLayerBuilder::new().file(file).include_args(true).build();
        (layer.with_filter(tracing_subscriber::filter::Targets::new().with_target("sampo_trainer", tracing::Level::DEBUG)), guard)
    });
    let (layer, guard) = trace.unzip();
    tracing_subscriber::registry().with(console).with(layer).init();
    guard
}

/// Where rank `rank`'s trace goes with `train.profile`, its folder made; `None` without the
/// profile, or (with a warning) where the folder cannot be made.
fn trace_file(cfg: &RunConfig, rank: usize) -> Option<std::path::PathBuf> {
    let file = cfg.train.profile.then(|| sampo_checkpoint::RunDir::new(&cfg.run_dir).trace_file(rank))?;
    match std::fs::create_dir_all(file.parent()?) {
        Ok(()) => Some(file),
        Err(e) => {
            eprintln!("warning: no trace ({}: {e})", file.display());
            None
        }
    }
}

fn main() {
    let env = WorkerEnv::from_process();
    let cli = Cli::parse();
    let cfg = cli.run.config.load_or_exit();
    let trace = init_logging(&env, &cfg);
    if env.restart_count > 0 {
        tracing::info!("started again by sampo-launch after {} failed attempt(s)", env.restart_count);
    }
    sampo_trainer::oom::explain_out_of_memory(&cfg);
    let result =
        sampo_trainer::collective::launched().and_then(|c| with_gpu_reduce(c, &cfg)).and_then(|c| Ok((c.rank(), train(&cfg, c.as_ref(), &cli.run.start())?)));
    match result {
        // Rank 0's checkpoint, the one it wrote: the other ranks would print whichever was
        // newest on their disk.
        Ok((0, out)) => println!("{}", out.checkpoint.display()),
        Ok(_) => {}
        Err(err) => {
            tracing::error!("{err:#}");
            eprintln!("error: {err:#}");
            // Bad input (an unreadable or inconsistent episode, a run dir in use, a checkpoint
            // of the wrong kind) exits 2, like a bad config.
            let bad_data = err.downcast_ref::<sampo_data::DataError>().is_some_and(sampo_data::DataError::is_bad_input);
            let bad_checkpoint = err.downcast_ref::<sampo_checkpoint::CheckpointError>().is_some_and(sampo_checkpoint::CheckpointError::is_bad_input);
            let bad_input = bad_data || bad_checkpoint;
            drop(trace);
            std::process::exit(if bad_input { 2 } else { 1 });
        }
    }
}
