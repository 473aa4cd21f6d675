//! The command-line arguments every binary that starts a run takes the same way: the run
//! file and its overrides ([`ConfigArgs`]), and with a resume switch ([`RunArgs`]).
//! `sampo-train`, `sampo-launch` and `sampo-launch sweep` flatten them into their own
//! arguments, so the flags read and behave alike in all three.

use std::path::{Path, PathBuf};

use crate::RunConfig;

/// `--config FILE` and any number of `--set KEY=VALUE`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArgs {
    /// Run config (TOML), e.g. configs/runs/tiny_tokenizer.toml.
    // Required, but an `Option` so that a subcommand given instead (`sampo-launch sweep`, whose
    // own flags carry the config) leaves the top-level one absent rather than failing the parse.
    #[arg(long, required = true)]
    config: Option<PathBuf>,
    /// Override a config key, e.g. `--set train.steps=50` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Print the resolved config (component files inlined, overrides applied) as TOML that
    /// `--config` accepts back, and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl ConfigArgs {
    /// The run file.
    pub fn config(&self) -> &Path {
        self.config.as_deref().expect("clap requires --config where these arguments are parsed")
    }

    /// The config with its overrides applied and validated; on error, the one line naming the
    /// file and key, and exit code 2. With `--print-config`, prints it and exits 0.
    pub fn load_or_exit(&self) -> RunConfig {
        let cfg = RunConfig::load_or_exit(self.config(), &self.overrides);
        if self.print_config {
            print!("{}", cfg.to_toml());
            std::process::exit(0);
        }
        cfg
    }

    /// The same arguments again, for a worker started with them.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = vec!["--config".to_string(), self.config().display().to_string()];
        for o in &self.overrides {
            args.extend(["--set".to_string(), o.clone()]);
        }
        args
    }
}

/// [`ConfigArgs`], `--resume` and `--resume-from`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub config: ConfigArgs,
    /// Continue from the run dir's newest valid checkpoint (a fresh start if there is none).
    #[arg(long)]
    pub resume: bool,
    /// Continue from this checkpoint of the run dir (its folder, or the folder's name
    /// `step_XXXXXXXX`) rather than the newest; newer ones move to `checkpoints/superseded/`.
    #[arg(long, value_name = "CHECKPOINT", conflicts_with = "resume")]
    pub resume_from: Option<PathBuf>,
}

/// Where a run starts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Resume {
    /// At step 0, in a run dir without checkpoints.
    Fresh,
    /// From the run dir's newest valid checkpoint (step 0 if there is none).
    Newest,
    /// From this checkpoint folder of the run dir.
    From(PathBuf),
}

impl RunArgs {
    /// Where `--resume` and `--resume-from` say the run starts.
    pub fn start(&self) -> Resume {
        match (&self.resume_from, self.resume) {
            (Some(dir), _) => Resume::From(dir.clone()),
            (None, true) => Resume::Newest,
            (None, false) => Resume::Fresh,
        }
    }
}
