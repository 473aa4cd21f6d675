//! The contract between a launcher and the workers it starts, carried in environment
//! variables: what `sampo-launch` exports to every rank ([`WorkerEnv`]), and where a worker
//! finds its rank, local rank and world size whichever launcher started it (`sampo-launch`,
//! or `mpirun`, PMI, PMIx and `srun` directly). Every variable of the contract is named here
//! and nowhere else, so the writer and the readers cannot drift apart.

use std::collections::BTreeMap;
use std::path::PathBuf;

/// Where each rank writes its `rank_K.log` (the run dir's log folder).
const LOG_DIR: &str = "SAMPO_LOG_DIR";
/// The world size the launcher asked for, whichever launcher it drives: an MPI world of
/// another size means the launcher and the MPI library disagree.
const WORLD_SIZE: &str = "SAMPO_WORLD_SIZE";
/// How many times the launcher has restarted the job after a failure (0 the first time).
const RESTART_COUNT: &str = "SAMPO_RESTART_COUNT";
/// Compute threads per rank: flex's pool and LibTorch's both read it.
const THREADS: &str = "RAYON_NUM_THREADS";
/// NCCL's NVLink multicast switch, kept off wherever NCCL runs.
const NCCL_NVLS: &str = "NCCL_NVLS_ENABLE";

/// The names launchers give this process's rank: mpirun's, PMI's, PMIx's (`srun --mpi=pmix`)
/// and Slurm's own.
const RANK_VARS: [&str; 4] = ["OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID"];
/// The names launchers give this process's rank on its host: Open MPI's, Slurm's, torchrun's.
const LOCAL_RANK_VARS: [&str; 3] = ["OMPI_COMM_WORLD_LOCAL_RANK", "SLURM_LOCALID", "LOCAL_RANK"];
/// The variables whose presence means an MPI launcher started this process.
const MPI_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"];
/// The names launchers give the world size: mpirun's, PMI's, `sampo-launch`'s and srun's. srun
/// sets its step's task count even without an `--mpi` plugin, so `srun -n 2` of a build that
/// cannot join them is refused on both tasks instead of task 0 training alone. (Not
/// `SLURM_NTASKS`: a batch script's one process sees the allocation's count there.)
const WORLD_VARS: [&str; 4] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", WORLD_SIZE, "SLURM_STEP_NUM_TASKS"];

/// What `sampo-launch` tells every worker it starts.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WorkerEnv {
    /// Folder for the ranks' `rank_K.log` files.
    pub log_dir: Option<PathBuf>,
    /// Workers the launcher started.
    pub world_size: Option<usize>,
    /// Launcher restarts before this start.
    pub restart_count: usize,
    /// Compute threads per rank (its share of the host's cores).
    pub threads: Option<usize>,
}

impl WorkerEnv {
    /// The variables the launcher exports, by name; NCCL's multicast is always switched off.
    pub fn to_vars(&self) -> BTreeMap<String, String> {
        let mut vars = BTreeMap::from([(RESTART_COUNT.to_string(), self.restart_count.to_string()), (NCCL_NVLS.to_string(), "0".to_string())]);
        if let Some(dir) = &self.log_dir {
            vars.insert(LOG_DIR.into(), dir.display().to_string());
        }
        if let Some(n) = self.world_size {
            vars.insert(WORLD_SIZE.into(), n.to_string());
        }
        if let Some(n) = self.threads {
            vars.insert(THREADS.into(), n.to_string());
        }
        vars
    }

    /// This process's contract, from its environment (unset or unparsable values are absent).
    pub fn from_process() -> Self {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Self {
        let number = |k: &str| get(k)?.parse::<usize>().ok();
        WorkerEnv {
            log_dir: get(LOG_DIR).map(PathBuf::from),
            world_size: number(WORLD_SIZE),
            restart_count: number(RESTART_COUNT).unwrap_or(0),
            threads: number(THREADS).filter(|&n| n > 0),
        }
    }
}

fn env_number(vars: &[&str]) -> Option<usize> {
    vars.iter().find_map(|v| std::env::var(v).ok()?.parse().ok())
}

/// This process's rank as its launcher exported it, 0 when started alone.
pub fn launcher_rank() -> usize {
    env_number(&RANK_VARS).unwrap_or(0)
}

/// This process's rank on its host as its launcher exported it, 0 when started alone.
pub fn local_rank() -> usize {
    env_number(&LOCAL_RANK_VARS).unwrap_or(0)
}

/// The world size any launcher exported, 1 when started alone.
pub fn launcher_world_size() -> usize {
    env_number(&WORLD_VARS).unwrap_or(1)
}

/// Whether an MPI launcher (mpirun, or srun with a PMI plugin) started this process.
pub fn started_by_mpi() -> bool {
    MPI_VARS.iter().any(|v| std::env::var_os(v).is_some())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_the_launcher_writes_the_worker_reads_back() {
        let sent = WorkerEnv { log_dir: Some("/runs/b/logs".into()), world_size: Some(8), restart_count: 1, threads: Some(4) };
        let vars = sent.to_vars();
        assert_eq!(vars.keys().collect::<Vec<_>>(), [NCCL_NVLS, THREADS, LOG_DIR, RESTART_COUNT, WORLD_SIZE]);
        assert_eq!(vars[NCCL_NVLS], "0");
        assert_eq!(WorkerEnv::from_lookup(|k| vars.get(k).cloned()), sent);
    }

    #[test]
    fn absent_or_bad_values_read_as_unset() {
        let vars = BTreeMap::from([(THREADS, "0"), (WORLD_SIZE, "two"), (RESTART_COUNT, "")]);
        assert_eq!(WorkerEnv::from_lookup(|k| vars.get(k).map(|v| v.to_string())), WorkerEnv::default());
    }
}
