//! Resolving the world and building the launch command: a pure function of the options and
//! the environment, so the Slurm path can be checked against a recorded `SLURM_*` environment.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sampo_config::WorkerEnv;

/// Where the workers run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum World {
    /// `workers` processes on this machine, through `mpirun`.
    Local {
        /// Process count.
        workers: usize,
    },
    /// Across the hosts of an Open MPI hostfile (`host slots=N` lines), through `mpirun`.
    Hostfile {
        /// The hostfile.
        path: PathBuf,
        /// Process count (default: the sum of slots).
        workers: usize,
    },
    /// Inside a Slurm allocation, through `srun`.
    Slurm {
        /// Process count (default: `SLURM_NTASKS`).
        workers: usize,
        /// `SLURM_JOB_ID`.
        job_id: String,
        /// srun's `--mpi` plugin: `SLURM_MPI_TYPE`, else `pmix`, which Open MPI's ranks need to
        /// find each other when srun starts them (a cluster's `MpiDefault` is often `none`).
        mpi: String,
        /// Tasks on this node (the first count of `SLURM_TASKS_PER_NODE`): they share its cores.
        tasks_per_node: usize,
    },
}

impl World {
    /// Process count.
    pub fn workers(&self) -> usize {
        match self {
            World::Local { workers } | World::Hostfile { workers, .. } | World::Slurm { workers, .. } => *workers,
        }
    }
}

/// A bad launch request.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum PlanError {
    /// The hostfile could not be read or has no usable line.
    #[error("{path}: {message}")]
    Hostfile {
        /// The hostfile.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The worker count is missing or zero.
    #[error("{0}")]
    Workers(String),
}

/// Total slots of an Open MPI hostfile (`host slots=N`; a bare host counts 1).
pub fn hostfile_slots(path: &Path) -> Result<usize, PlanError> {
    let bad = |message: String| PlanError::Hostfile { path: path.to_path_buf(), message };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut total = 0;
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut slots = 1;
        for field in line.split_whitespace().skip(1) {
            if let Some(v) = field.strip_prefix("slots=") {
                slots = v.parse().map_err(|_| bad(format!("line {}: slots=`{v}` is not a number", n + 1)))?;
            }
        }
        total += slots;
    }
    if total == 0 {
        return Err(bad("no hosts".into()));
    }
    Ok(total)
}

/// Picks the world: a hostfile if given, else a Slurm allocation if `SLURM_JOB_ID` is set,
/// else local processes.
pub fn resolve_world(workers: Option<usize>, hostfile: Option<&Path>, env: &BTreeMap<String, String>) -> Result<World, PlanError> {
    if workers == Some(0) {
        return Err(PlanError::Workers("--workers must be >= 1".into()));
    }
    if let Some(path) = hostfile {
        let slots = hostfile_slots(path)?;
        return Ok(World::Hostfile { path: path.to_path_buf(), workers: workers.unwrap_or(slots) });
    }
    if let Some(job_id) = env.get("SLURM_JOB_ID") {
        let ntasks = env.get("SLURM_NTASKS").and_then(|v| v.parse().ok());
        let workers = workers.or(ntasks).ok_or_else(|| PlanError::Workers("inside Slurm: pass --workers or set SLURM_NTASKS".into()))?;
        let mpi = env.get("SLURM_MPI_TYPE").cloned().unwrap_or_else(|| "pmix".into());
        // "4(x2)": four tasks on each of two nodes; "3,2": three here, two on the next.
        let tasks_per_node = env.get("SLURM_TASKS_PER_NODE").and_then(|v| v.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()).unwrap_or(1);
        return Ok(World::Slurm { workers, job_id: job_id.clone(), mpi, tasks_per_node });
    }
    let workers = workers.ok_or_else(|| PlanError::Workers("pass --workers N (or a --hostfile)".into()))?;
    Ok(World::Local { workers })
}

/// A command ready to spawn.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LaunchCommand {
    /// `mpirun` or `srun` (or the worker itself, alone).
    pub program: String,
    /// Its arguments, the worker's program and arguments last.
    pub args: Vec<String>,
    /// Variables set for every rank (the env contract).
    pub env: BTreeMap<String, String>,
}

/// Threads each rank gets when nobody says: the host's `cores` split among the ranks that
/// share it, instead of each spawning one thread per core.
pub fn threads_per_rank(world: &World, cores: usize) -> usize {
    let per_host = match world {
        World::Local { workers } => *workers,
        World::Slurm { tasks_per_node, .. } => *tasks_per_node,
        World::Hostfile { .. } => 1,
    };
    (cores / per_host.max(1)).max(1)
}

/// The environment every rank receives ([`WorkerEnv`]): logs in `log_dir`, `threads` compute
/// threads each. Rank and local rank come from the launcher itself (mpirun's or srun's own
/// variables), and a worker built with MPI takes both from MPI's world once it has joined it.
pub fn env_contract(log_dir: &Path, world: &World, restart: usize, threads: usize) -> BTreeMap<String, String> {
    WorkerEnv { log_dir: Some(log_dir.to_path_buf()), world_size: Some(world.workers()), restart_count: restart, threads: Some(threads) }.to_vars()
}

/// The `mpirun` or `srun` command that starts `worker` with `worker_args` on every rank; one
/// local worker is started as it is, rank 0 of 1, so that a machine without Open MPI (a lent
/// GPU, say) can launch and sweep.
pub fn command(world: &World, worker: &Path, worker_args: &[String], env: BTreeMap<String, String>, as_root: bool) -> LaunchCommand {
    if *world == (World::Local { workers: 1 }) {
        return LaunchCommand { program: worker.display().to_string(), args: worker_args.to_vec(), env };
    }
    let mut args: Vec<String> = Vec::new();
    let program = match world {
        World::Slurm { workers, mpi, .. } => {
            args.push(format!("--ntasks={workers}"));
            args.push(format!("--mpi={mpi}"));
            args.push("--kill-on-bad-exit=1".into());
            let exports: Vec<String> = env.iter().map(|(k, v)| format!("{k}={v}")).collect();
            args.push(format!("--export=ALL,{}", exports.join(",")));
            "srun".to_string()
        }
        World::Local { workers } | World::Hostfile { workers, .. } => {
            if as_root {
                args.push("--allow-run-as-root".into());
            }
            args.extend(["--oversubscribe", "--bind-to", "none", "-np"].map(String::from));
            args.push(workers.to_string());
            if let World::Hostfile { path, .. } = world {
                args.push("--hostfile".into());
                args.push(path.display().to_string());
            }
            for k in env.keys() {
                args.push("-x".into());
                args.push(k.clone());
            }
            "mpirun".to_string()
        }
    };
    args.push(worker.display().to_string());
    args.extend(worker_args.iter().cloned());
    LaunchCommand { program, args, env }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slurm_command_from_a_recorded_environment() {
        // Recorded inside `salloc -N2 --ntasks-per-node=4` on a two-node cluster.
        let env: BTreeMap<String, String> = [
            ("SLURM_JOB_ID", "4242"),
            ("SLURM_NTASKS", "8"),
            ("SLURM_JOB_NUM_NODES", "2"),
            ("SLURM_NODELIST", "gpu[01-02]"),
            ("SLURM_TASKS_PER_NODE", "4(x2)"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let world = resolve_world(None, None, &env).unwrap();
        assert_eq!(world, World::Slurm { workers: 8, job_id: "4242".into(), mpi: "pmix".into(), tasks_per_node: 4 });
        let contract = env_contract(Path::new("/runs/b/logs"), &world, 1, threads_per_rank(&world, 16));
        let cmd = command(&world, Path::new("/opt/sampo-train"), &["--config".into(), "b.toml".into()], contract, false);
        assert_eq!(cmd.program, "srun");
        assert_eq!(
            cmd.args,
            vec![
                "--ntasks=8",
                "--mpi=pmix",
                "--kill-on-bad-exit=1",
                "--export=ALL,NCCL_NVLS_ENABLE=0,RAYON_NUM_THREADS=4,SAMPO_LOG_DIR=/runs/b/logs,SAMPO_RESTART_COUNT=1,SAMPO_WORLD_SIZE=8",
                "/opt/sampo-train",
                "--config",
                "b.toml",
            ]
        );
    }

    #[test]
    fn a_clusters_own_mpi_plugin_and_uneven_tasks_per_node() {
        let env: BTreeMap<String, String> = [("SLURM_JOB_ID", "7"), ("SLURM_NTASKS", "5"), ("SLURM_TASKS_PER_NODE", "3,2"), ("SLURM_MPI_TYPE", "pmi2")]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let world = resolve_world(None, None, &env).unwrap();
        assert_eq!(world, World::Slurm { workers: 5, job_id: "7".into(), mpi: "pmi2".into(), tasks_per_node: 3 });
        assert_eq!(threads_per_rank(&world, 12), 4);
    }

    #[test]
    fn local_mpirun_command_and_contract() {
        let world = resolve_world(Some(2), None, &BTreeMap::new()).unwrap();
        assert_eq!(threads_per_rank(&world, 2), 1, "two ranks share two cores");
        let contract = env_contract(Path::new("runs/x/logs"), &world, 0, 1);
        assert_eq!(contract["RAYON_NUM_THREADS"], "1");
        let cmd = command(&world, Path::new("sampo-train"), &[], contract, true);
        assert_eq!(cmd.program, "mpirun");
        assert_eq!(&cmd.args[..6], ["--allow-run-as-root", "--oversubscribe", "--bind-to", "none", "-np", "2"]);
        assert!(cmd.args.windows(2).any(|w| w == ["-x", "SAMPO_LOG_DIR"]));
        assert_eq!(cmd.args.last().unwrap(), "sampo-train");

        let alone = resolve_world(Some(1), None, &BTreeMap::new()).unwrap();
        let cmd = command(&alone, Path::new("sampo-train"), &["--resume".into()], env_contract(Path::new("logs"), &alone, 0, 2), true);
        assert_eq!((cmd.program.as_str(), &cmd.args[..]), ("sampo-train", &["--resume".to_string()][..]), "one worker needs no mpirun");
        assert_eq!(cmd.env["SAMPO_WORLD_SIZE"], "1");
    }

    #[test]
    fn hostfile_slots_are_summed_and_bad_lines_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hosts");
        std::fs::write(&path, "# two hosts\nnode1 slots=2\nnode2 slots=3 max_slots=4\nnode3\n").unwrap();
        assert_eq!(hostfile_slots(&path), Ok(6));
        std::fs::write(&path, "node1 slots=two\n").unwrap();
        assert_eq!(hostfile_slots(&path).unwrap_err().to_string(), format!("{}: line 1: slots=`two` is not a number", path.display()));
        assert!(matches!(resolve_world(Some(0), None, &BTreeMap::new()), Err(PlanError::Workers(_))));
    }
}
