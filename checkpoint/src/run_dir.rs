//! The layout of a run dir, the contract between the launcher, the trainer, the evaluator,
//! sweeps and tests: every file and folder under it is named here and nowhere else.
//!
//! ```text
//! run_dir/
//!   config.json             the run's resolved RunConfig, written by rank 0 at the start
//!   metrics.jsonl           train and validation lines (crate::metrics)
//!   data_index.json         the episode index cache
//!   downloads/              checkpoints fetched from URLs
//!   logs/rank_K.log         each rank's log, under sampo-launch
//!   progress/rank_K         the rank's last finished step, rewritten every step
//!   progress/rank_K.pid     the rank's process id
//!   checkpoints/            step_XXXXXXXX/ folders and `latest` (crate::publish)
//!   DONE.json               a finished sweep size's result row
//! ```

use std::path::{Path, PathBuf};

use sampo_config::RunConfig;

/// A run dir: the paths of its files, and its config read and written as a [`RunConfig`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

/// A run's `config.json` that cannot be written or read back.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a run config.
    #[error("{path}: not a run config: {source}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: serde_json::Error,
    },
}

/// The folder checkpoints fetched from URLs go to, inside `dir` (a run dir, or an evaluation's
/// output folder).
pub fn downloads_in(dir: &Path) -> PathBuf {
    dir.join("downloads")
}

/// Rank `rank`'s log file in the log folder `logs` (the one [`RunDir::logs`] names).
pub fn rank_log_in(logs: &Path, rank: usize) -> PathBuf {
    logs.join(format!("rank_{rank}.log"))
}

impl RunDir {
    /// The run dir at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunDir { root: root.into() }
    }

    /// Its folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `config.json`.
    pub fn config_file(&self) -> PathBuf {
        self.root.join("config.json")
    }

    /// Writes `cfg` as the run's `config.json`.
    pub fn write_config(&self, cfg: &RunConfig) -> Result<(), RunDirError> {
        let path = self.config_file();
        let text = serde_json::to_string_pretty(cfg).map_err(|source| RunDirError::Parse { path: path.clone(), source })?;
        std::fs::write(&path, text).map_err(|source| RunDirError::Io { path, source })
    }

    /// The run's config as it trained, `None` where the run dir has none.
    pub fn read_config(&self) -> Result<Option<RunConfig>, RunDirError> {
        let path = self.config_file();
        let bytes = match std::fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(RunDirError::Io { path, source }),
        };
        serde_json::from_slice(&bytes).map(Some).map_err(|source| RunDirError::Parse { path, source })
    }

    /// `metrics.jsonl`.
    pub fn metrics_file(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// `data_index.json`, the episode index cache.
    pub fn data_index_file(&self) -> PathBuf {
        self.root.join("data_index.json")
    }

    /// `downloads/`.
    pub fn downloads(&self) -> PathBuf {
        downloads_in(&self.root)
    }

    /// `logs/`, where the ranks' logs go.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }

    /// `logs/rank_K.log`.
    pub fn rank_log(&self, rank: usize) -> PathBuf {
        rank_log_in(&self.logs(), rank)
    }

    /// `progress/`, the ranks' heartbeats (removed before each launch attempt).
    pub fn progress(&self) -> PathBuf {
        self.root.join("progress")
    }

    /// `progress/rank_K`: rank K's last finished step.
    pub fn heartbeat_file(&self, rank: usize) -> PathBuf {
        self.progress().join(format!("rank_{rank}"))
    }

    /// `progress/rank_K.pid`: rank K's process id.
    pub fn pid_file(&self, rank: usize) -> PathBuf {
        self.progress().join(format!("rank_{rank}.pid"))
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    /// `DONE.json`: the result row of a finished sweep size.
    pub fn sweep_row_file(&self) -> PathBuf {
        self.root.join("DONE.json")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_round_trips_and_a_missing_one_is_none() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        assert!(run.read_config().unwrap().is_none());
        let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/runs");
        let cfg = RunConfig::load(&configs.join("tiny_transformer.toml"), &[]).unwrap();
        run.write_config(&cfg).unwrap();
        assert_eq!(run.read_config().unwrap(), Some(cfg));
        std::fs::write(run.config_file(), "{\"stage\": 3}").unwrap();
        assert!(matches!(run.read_config(), Err(RunDirError::Parse { .. })));
    }
}
