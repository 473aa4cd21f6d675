//! `sampo-launch --config FILE --workers N [--hostfile FILE] [--max-restarts K] [--timeout S] [--startup-timeout S] [--threads-per-worker T] [--resume] [--set k=v ...]`
//! `sampo-launch sweep --config FILE --sizes S,B,L [--tokens T | --steps N] [--workers N] [--sweep-dir DIR] [--threads-per-worker T] [--set k=v ...]`

use std::collections::BTreeMap;
use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use sampo_config::cli::{ConfigArgs, Resume, RunArgs};
use sampo_launch::plan::resolve_world;
use sampo_launch::supervise::{supervise, Supervision};

#[derive(Parser)]
#[command(
    name = "sampo-launch",
    version,
    about = "Start SAMPO training workers under mpirun or srun and keep them running",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    launch: LaunchArgs,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Train one model per size on the same data and budget, then fit a scaling law.
    Sweep(SweepArgs),
}

/// One run on N workers.
#[derive(clap::Args)]
struct LaunchArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Worker processes (default: the hostfile's slots, or SLURM_NTASKS inside Slurm).
    #[arg(long)]
    workers: Option<usize>,
    /// Open MPI hostfile (`host slots=N` per line).
    #[arg(long)]
    hostfile: Option<PathBuf>,
    #[command(flatten)]
    supervision: SupervisionArgs,
}

/// `sampo-launch sweep`: one training per model size, then `sweep.csv`, `fit.json`, `sweep.png`.
#[derive(clap::Args)]
struct SweepArgs {
    /// The run every size starts from, with overrides for every size.
    #[command(flatten)]
    base: ConfigArgs,
    /// Comma-separated sizes: names of configs/model/<name>.toml (S,B,L or tiny-1,tiny-2,tiny-3) or paths.
    #[arg(long, value_delimiter = ',', required = true)]
    sizes: Vec<String>,
    /// Token budget per size (steps = ceil(tokens / tokens per step)).
    #[arg(long, conflicts_with = "steps")]
    tokens: Option<u64>,
    /// Optimiser steps per size.
    #[arg(long)]
    steps: Option<u64>,
    /// Worker processes per run.
    #[arg(long)]
    workers: Option<usize>,
    /// Folder of the sweep (one run dir per size, sweep.csv, fit.json, sweep.png).
    #[arg(long, default_value = "runs/sweep")]
    sweep_dir: PathBuf,
    /// Seconds this call may train for (a GPU lent in slices): each size gets what is left as
    /// its train.time_limit_s; out of time, the sweep exits 75 and the same command continues it.
    #[arg(long)]
    time_limit: Option<f64>,
    #[command(flatten)]
    supervision: SupervisionArgs,
}

/// How workers are watched and restarted, the same for one run and for each size of a sweep.
#[derive(clap::Args)]
struct SupervisionArgs {
    /// Restarts from the newest valid checkpoint after a failure (per size in a sweep).
    #[arg(long, default_value_t = 0)]
    max_restarts: usize,
    /// Seconds without progress after which a worker counts as failed.
    #[arg(long, default_value_t = 600)]
    timeout: u64,
    /// Seconds a worker may take to its first step (indexing, loading), if longer than --timeout.
    #[arg(long, default_value_t = 600)]
    startup_timeout: u64,
    /// Compute threads per worker (default: this host's cores split among its workers). Give
    /// two runs the same value to keep them bitwise comparable across world sizes on
    /// LibTorch's CPU device, whose reductions split their work by thread count.
    #[arg(long)]
    threads_per_worker: Option<NonZeroUsize>,
}

impl SupervisionArgs {
    fn supervision(&self, start: Resume) -> Supervision {
        Supervision {
            timeout: Duration::from_secs(self.timeout),
            startup_timeout: Duration::from_secs(self.startup_timeout),
            max_restarts: self.max_restarts,
            start,
            threads_per_worker: self.threads_per_worker.map(NonZeroUsize::get),
        }
    }
}

fn worker_binary() -> PathBuf {
    std::env::current_exe().ok().and_then(|p| Some(p.parent()?.join("sampo-train"))).unwrap_or_else(|| "sampo-train".into())
}

fn sweep_main(cli: SweepArgs) -> ! {
    let env: BTreeMap<String, String> = std::env::vars().collect();
    let world = resolve_world(Some(cli.workers.unwrap_or(1)), None, &env).unwrap_or_else(|err| {
        eprintln!("error: {err}");
        std::process::exit(2);
    });
    // Validate the base config once, so a bad one fails before any size runs.
    cli.base.load_or_exit();
    let spec = sampo_launch::sweep::SweepSpec {
        config: cli.base.config().to_path_buf(),
        overrides: cli.base.overrides,
        sizes: cli.sizes,
        steps: cli.steps,
        tokens: cli.tokens,
        sweep_dir: cli.sweep_dir,
        time_limit_s: cli.time_limit,
    };
    // Each size resumes its own run dir, so a rerun sweep continues where it stopped.
    let sup = cli.supervision.supervision(Resume::Newest);
    match sampo_launch::sweep::run_sweep(&spec, &world, &worker_binary(), &sup) {
        Ok(code) => std::process::exit(code),
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::exit(1);
        }
    }
}

fn main() {
    // Colour only on a terminal: a log file or a batch job's output stays plain text.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Sweep(sweep)) => sweep_main(sweep),
        None => launch_main(cli.launch),
    }
}

fn launch_main(cli: LaunchArgs) -> ! {
    // Validate once here, so a bad config fails before any worker starts.
    let cfg = cli.run.config.load_or_exit();
    let env: BTreeMap<String, String> = std::env::vars().collect();
    let world = match resolve_world(cli.workers, cli.hostfile.as_deref(), &env) {
        Ok(w) => w,
        Err(err) => {
            eprintln!("error: {err}");
            std::process::exit(2);
        }
    };
    if !cfg.train.batch_size.is_multiple_of(world.workers()) {
        eprintln!("error: train.batch_size {} is not divisible by {} workers", cfg.train.batch_size, world.workers());
        std::process::exit(2);
    }
    // Here too, not only in the workers: a restart resumes, and would continue the old run.
    let start = cli.run.start();
    if let (Resume::Fresh, Err(err)) = (&start, sampo_checkpoint::ensure_unused(&cfg.run_dir)) {
        eprintln!("error: {err}");
        std::process::exit(2);
    }
    let sup = cli.supervision.supervision(start);
    std::process::exit(supervise(&world, &worker_binary(), &cli.run.config.to_args(), &cfg.run_dir, &sup));
}
