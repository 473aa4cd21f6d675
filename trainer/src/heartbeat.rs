//! Each rank's heartbeat: its last finished step in the run dir, rewritten every step, which
//! `sampo-launch` reads to tell a slow rank from a hung one.

use std::path::{Path, PathBuf};

use anyhow::Context;
use sampo_checkpoint::RunDir;

/// Rank K's heartbeat file ([`RunDir::heartbeat_file`]): the last finished step, rewritten every step, so a launcher can
/// tell a slow rank from a hung one.
pub(crate) struct Heartbeat {
    path: PathBuf,
}

impl Heartbeat {
    pub(crate) fn new(run_dir: &Path, rank: usize) -> anyhow::Result<Self> {
        let run = RunDir::new(run_dir);
        let dir = run.progress();
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let pid = run.pid_file(rank);
        std::fs::write(&pid, std::process::id().to_string()).with_context(|| format!("writing {}", pid.display()))?;
        Ok(Heartbeat { path: run.heartbeat_file(rank) })
    }
    pub(crate) fn beat(&self, step: u64) -> anyhow::Result<()> {
        std::fs::write(&self.path, step.to_string()).with_context(|| format!("writing {}", self.path.display()))
    }
}
