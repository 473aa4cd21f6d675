//! The layout of a run dir, the contract between the launcher, the trainer, the evaluator,
//! sweeps and tests: every file and folder under it is named here and nowhere else.
//!
//! ```text
//! run_dir/
//!   config.json             the run's resolved RunConfig, written by rank 0 at the start
//!   metrics.jsonl           train and validation lines (crate::metrics)
//!   tb/                     the same lines as TensorBoard scalars (crate::events)
//!   trace/rank_K.json       with train.profile, rank K's Chrome trace of its steps' phases
//!   data_index.json         the episode index cache
//!   downloads/              checkpoints fetched from URLs
//!   logs/rank_K.log         each rank's log, under sampo-launch
//!   progress/rank_K         the rank's last finished step, rewritten every step
//!   progress/rank_K.pid     the rank's process id
//!   checkpoints/            step_XXXXXXXX/ folders and `latest` (crate::publish)
//!   checkpoints/superseded/ folders newer than the one `--resume-from` continued from
//!   DONE.json               a finished sweep size's result row
//! ```

use std::path::{Path, PathBuf};

use sampo_config::RunConfig;
use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// A run dir: the paths of its files, and its config read and written as a [`RunConfig`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

/// A finished sweep size's results, one row of the sweep's table, kept in the size's run dir
/// so that a rerun of the sweep skips it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// The size's name (`configs/model/<size>.toml`) or model config path.
    pub size: String,
    /// Trained parameters.
    pub parameters: u64,
    /// Tokens the size trained on.
    pub tokens_seen: u64,
    /// The last training loss logged.
    pub train_loss: Option<f64>,
    /// The last validation cross-entropy (summed over scales).
    pub val_ce: Option<f64>,
    /// The last validation cross-entropy of each scale.
    pub val_ce_scale: Vec<f64>,
    /// Training time, seconds: the logged windows' steps times their seconds per step, so a
    /// size trained over several calls counts each part once.
    pub wall_s: f64,
    /// Mean training throughput over the logged windows.
    pub tokens_per_s: f64,
    /// Training FLOPs: 6 per parameter per token, plus attention's (`sampo_launch::sweep`).
    #[serde(default)]
    pub flops: f64,
}

/// A run-dir file that cannot be written or read back.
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
    /// The file does not hold what its name says.
    #[error("{path}: {source}")]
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

    /// `config.json`.
    pub fn config_file(&self) -> PathBuf {
        self.root.join("config.json")
    }

    /// Writes `cfg` as the run's `config.json`.
    pub fn write_config(&self, cfg: &RunConfig) -> Result<(), RunDirError> {
        write_json(&self.config_file(), cfg)
    }

    /// The run's config as it trained, `None` where the run dir has none.
    pub fn read_config(&self) -> Result<Option<RunConfig>, RunDirError> {
        read_json(&self.config_file())
    }

    /// Records the run as a finished sweep size with its results.
    pub fn write_sweep_row(&self, row: &SweepRow) -> Result<(), RunDirError> {
        write_json(&self.sweep_row_file(), row)
    }

    /// The run's sweep results, `None` while it is not a finished sweep size.
    pub fn read_sweep_row(&self) -> Result<Option<SweepRow>, RunDirError> {
        read_json(&self.sweep_row_file())
    }

    /// `metrics.jsonl`.
    pub fn metrics_file(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// `tb/`, TensorBoard's log dir for the run (`tensorboard --logdir run_dir/tb`).
    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tb")
    }

    /// `tb/events.out.tfevents.sampo`: the metrics as TensorBoard scalars (crate::events).
    pub fn event_file(&self) -> PathBuf {
        self.tensorboard().join("events.out.tfevents.sampo")
    }

    /// `trace/rank_K.json`: with `train.profile`, rank K's Chrome/Perfetto trace of its steps'
    /// phases (open it in `chrome://tracing` or ui.perfetto.dev).
    pub fn trace_file(&self, rank: usize) -> PathBuf {
        self.root.join("trace").join(format!("rank_{rank}.json"))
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

    /// `checkpoints/superseded/`: where a resume from an older checkpoint moves the newer
    /// ones, out of reach of the next `--resume` (which would continue the abandoned line).
    pub fn superseded_checkpoints(&self) -> PathBuf {
        self.checkpoints().join("superseded")
    }

    /// `DONE.json`: the result row of a finished sweep size.
    pub fn sweep_row_file(&self) -> PathBuf {
        self.root.join("DONE.json")
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), RunDirError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| RunDirError::Parse { path: path.to_path_buf(), source })?;
    std::fs::write(path, text).map_err(|source| RunDirError::Io { path: path.to_path_buf(), source })
}

/// `path` as a `T`, `None` where there is no such file.
fn read_json<T: DeserializeOwned>(path: &Path) -> Result<Option<T>, RunDirError> {
    let Some(bytes) = crate::file::read_if_exists(path).map_err(|source| RunDirError::Io { path: path.to_path_buf(), source })? else { return Ok(None) };
    serde_json::from_slice(&bytes).map(Some).map_err(|source| RunDirError::Parse { path: path.to_path_buf(), source })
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

    #[test]
    fn a_sweep_row_round_trips_and_reads_the_rows_written_before_it_was_typed() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        assert!(run.read_sweep_row().unwrap().is_none());
        let row = SweepRow {
            size: "tiny-1".into(),
            parameters: 1234,
            tokens_seen: 96,
            train_loss: Some(3.5),
            val_ce: None,
            val_ce_scale: vec![0.25, 1.5],
            wall_s: 2.0,
            tokens_per_s: 48.0,
            flops: 6.0e9,
        };
        run.write_sweep_row(&row).unwrap();
        assert_eq!(run.read_sweep_row().unwrap(), Some(row));
        let untyped = r#"{"size":"S","parameters":7,"tokens_seen":8,"train_loss":null,"val_ce":2.5,"val_ce_scale":[],"wall_s":1.0,"tokens_per_s":0.0}"#;
        std::fs::write(run.sweep_row_file(), untyped).unwrap();
        assert_eq!(run.read_sweep_row().unwrap().unwrap().val_ce, Some(2.5));
    }
}
