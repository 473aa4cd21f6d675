//! Running the workers: spawn, forward rank 0's console, watch every rank's heartbeat, name the
//! first rank that fails, and restart everything from the newest valid checkpoint.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use sampo_checkpoint::RunDir;
use sampo_config::cli::Resume;

use crate::plan::{command, env_contract, threads_per_rank, World};

/// How a run is watched.
#[derive(Debug, Clone)]
pub struct Supervision {
    /// A rank whose heartbeat is older than this has failed (no silent hang).
    pub timeout: Duration,
    /// How long a rank may take to its first heartbeat (indexing, loading, the first step), when
    /// longer than `timeout`: startup under load must not read as a hang.
    pub startup_timeout: Duration,
    /// Restarts after a failure before giving up.
    pub max_restarts: usize,
    /// Where the first attempt starts (every restart continues from the newest checkpoint).
    pub start: Resume,
    /// Compute threads per worker; `None`: the host's cores split among its workers.
    pub threads_per_worker: Option<usize>,
}

/// Why an attempt ended without success.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Failure {
    /// A rank exited non-zero or died on a signal; `rank` when the launcher named it.
    Exit {
        /// First failing rank.
        rank: Option<usize>,
        /// Its exit code (128 + signal for a signal).
        code: i32,
    },
    /// A rank made no progress for the timeout.
    Hang {
        /// The stalled rank.
        rank: usize,
        /// Seconds since its last heartbeat.
        seconds: u64,
    },
}

impl Failure {
    /// The exit code the launcher propagates.
    pub fn code(&self) -> i32 {
        match self {
            Failure::Exit { code, .. } => (*code).max(1),
            Failure::Hang { .. } => 124,
        }
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::Exit { rank: Some(r), code } if *code > 128 => write!(f, "rank {r} died on signal {} (exit code {code})", code - 128),
            Failure::Exit { rank: Some(r), code } => write!(f, "rank {r} failed with exit code {code}"),
            Failure::Exit { rank: None, code } => write!(f, "the workers failed with exit code {code}"),
            Failure::Hang { rank, seconds } => write!(f, "rank {rank} made no progress for {seconds} s; stopping the run"),
        }
    }
}

/// First failing rank and exit code from one line of `mpirun`'s or `srun`'s report.
fn parse_failure(line: &str, pending_rank: &mut Option<usize>) -> Option<(usize, i32)> {
    let line = line.trim();
    // mpirun: "Process name: [[13684,1],1]" then "Exit code:    101"
    if let Some(rest) = line.strip_prefix("Process name: [[") {
        *pending_rank = rest.split(']').next()?.split(',').nth(1)?.trim().parse().ok();
        return None;
    }
    if let Some(code) = line.strip_prefix("Exit code:") {
        return Some((pending_rank.take()?, code.trim().parse().ok()?));
    }
    // mpirun: "... process rank 1 with PID 42 on node x exited on signal 9 (Killed)."
    if let Some(i) = line.find("process rank ") {
        let rank = line[i + 13..].split_whitespace().next()?.parse().ok()?;
        let signal: i32 = line.split("signal ").nth(1)?.split_whitespace().next()?.parse().ok()?;
        return Some((rank, 128 + signal));
    }
    // srun: "srun: error: node: task 1: Exited with exit code 2" or "task 1: Killed"
    if let Some(i) = line.find("task ") {
        let rest = &line[i + 5..];
        let rank = rest.split(':').next()?.trim().parse().ok()?;
        let code = rest.rsplit("exit code ").next().and_then(|c| c.trim().parse().ok()).unwrap_or(137);
        return Some((rank, code));
    }
    None
}

/// The seconds rank `rank` has gone without progress, if past its limit: `timeout` since its last
/// heartbeat, or the startup limit since launch while it has none yet.
fn stalled(run_dir: &Path, rank: usize, started: Instant, sup: &Supervision) -> Option<Duration> {
    let path = RunDir::new(run_dir).heartbeat_file(rank);
    let (age, limit) = match std::fs::metadata(path).and_then(|m| m.modified()) {
        Ok(t) => (SystemTime::now().duration_since(t).unwrap_or_default(), sup.timeout),
        Err(_) => (started.elapsed(), sup.timeout.max(sup.startup_timeout)),
    };
    (age > limit).then_some(age)
}

fn kill_group(pid: u32) {
    // The workers run in their own process group: stop all of it, politely first.
    unsafe { libc::killpg(pid as i32, libc::SIGTERM) };
    std::thread::sleep(Duration::from_secs(3));
    unsafe { libc::killpg(pid as i32, libc::SIGKILL) };
}

/// One attempt: `Ok` when every rank finished.
fn attempt(world: &World, worker: &Path, args: &[String], run_dir: &Path, restart: usize, sup: &Supervision) -> Result<(), Failure> {
    let run = RunDir::new(run_dir);
    let _ = std::fs::remove_dir_all(run.progress());
    std::fs::create_dir_all(run.logs()).ok();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = sup.threads_per_worker.unwrap_or_else(|| threads_per_rank(world, cores));
    let cmd = command(world, worker, args, env_contract(&run.logs(), world, restart, threads), unsafe { libc::geteuid() } == 0);
    tracing::info!("{} {}", cmd.program, cmd.args.join(" "));
    let mut child = match Command::new(&cmd.program).args(&cmd.args).envs(&cmd.env).stderr(Stdio::piped()).process_group(0).spawn() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("sampo-launch: cannot start {}: {e}", cmd.program);
            return Err(Failure::Exit { rank: None, code: 127 });
        }
    };
    let first = Arc::new(Mutex::new(None::<(usize, i32)>));
    let stderr = child.stderr.take().expect("piped");
    let seen = first.clone();
    let forward = std::thread::spawn(move || {
        let mut pending = None;
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("{line}");
            if let Some(found) = parse_failure(&line, &mut pending) {
                seen.lock().unwrap().get_or_insert(found);
            }
        }
    });
    let started = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            let _ = forward.join();
            if status.success() {
                return Ok(());
            }
            let code = status.code().unwrap_or(1);
            return Err(match *first.lock().unwrap() {
                Some((rank, code)) => Failure::Exit { rank: Some(rank), code },
                None => Failure::Exit { rank: None, code },
            });
        }
        for rank in 0..world.workers() {
            if let Some(age) = stalled(run_dir, rank, started, sup) {
                kill_group(child.id());
                let _ = child.wait();
                return Err(Failure::Hang { rank, seconds: age.as_secs() });
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Whether Slurm still runs job `job_id` (after `scancel` or at its time limit it does not, and
/// every srun in it would fail).
fn slurm_job_running(job_id: &str) -> bool {
    Command::new("squeue").args(["-h", "-j", job_id, "-o", "%T"]).output().is_ok_and(|out| String::from_utf8_lossy(&out.stdout).trim() == "RUNNING")
}

/// Runs the workers until they finish, restarting from the newest valid checkpoint after a
/// failure, at most `max_restarts` times. Returns the exit code to propagate (0 on success).
pub fn supervise(world: &World, worker: &Path, args: &[String], run_dir: &Path, sup: &Supervision) -> i32 {
    for restart in 0..=sup.max_restarts {
        let mut argv = args.to_vec();
        match (&sup.start, restart) {
            (Resume::From(dir), 0) => argv.extend(["--resume-from".into(), dir.display().to_string()]),
            (Resume::Fresh, 0) => {}
            _ => argv.push("--resume".into()),
        }
        match attempt(world, worker, &argv, run_dir, restart, sup) {
            Ok(()) => return 0,
            Err(failure) => {
                eprintln!("sampo-launch: {failure}");
                if restart == sup.max_restarts {
                    eprintln!("sampo-launch: giving up after {restart} restart(s)");
                    return failure.code();
                }
                let from: PathBuf = sampo_checkpoint::newest_valid(run_dir).unwrap_or_else(|| "step 0 (no valid checkpoint yet)".into());
                if let World::Slurm { job_id, .. } = world {
                    if !slurm_job_running(job_id) {
                        eprintln!(
                            "sampo-launch: Slurm job {job_id} is no longer running (cancelled or out of time): not restarting; newest valid checkpoint {}",
                            from.display()
                        );
                        return failure.code();
                    }
                }
                eprintln!("sampo-launch: restart {}/{} from {}", restart + 1, sup.max_restarts, from.display());
            }
        }
    }
    unreachable!("the loop returns on its last attempt")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_mpirun_and_srun_reports() {
        let mut pending = None;
        assert_eq!(parse_failure("  Process name: [[13684,1],1]", &mut pending), None);
        assert_eq!(parse_failure("  Exit code:    101", &mut pending), Some((1, 101)));
        let line = "mpirun noticed that process rank 1 with PID 0 on node host exited on signal 9 (Killed).";
        assert_eq!(parse_failure(line, &mut None), Some((1, 137)));
        assert_eq!(parse_failure("srun: error: gpu01: task 3: Exited with exit code 2", &mut None), Some((3, 2)));
        assert_eq!(parse_failure("step 10 validation", &mut None), None);
        assert_eq!(Failure::Exit { rank: Some(1), code: 137 }.to_string(), "rank 1 died on signal 9 (exit code 137)");
    }

    #[test]
    fn startup_gets_its_own_limit_and_progress_the_timeout() {
        let run = tempfile::tempdir().unwrap();
        let sup = Supervision {
            timeout: Duration::from_secs(8),
            startup_timeout: Duration::from_secs(60),
            max_restarts: 0,
            start: Resume::Fresh,
            threads_per_worker: None,
        };
        let launched = |ago| Instant::now() - Duration::from_secs(ago);
        // No heartbeat yet: 20 s into startup is within the startup limit, 70 s is not.
        assert_eq!(stalled(run.path(), 0, launched(20), &sup), None);
        assert!(stalled(run.path(), 0, launched(70), &sup).is_some_and(|age| age >= Duration::from_secs(70)));
        // Once it has beaten, the timeout counts from the heartbeat, whenever the launch was.
        std::fs::create_dir_all(RunDir::new(run.path()).progress()).unwrap();
        let beat = std::fs::File::create(RunDir::new(run.path()).heartbeat_file(0)).unwrap();
        assert_eq!(stalled(run.path(), 0, launched(70), &sup), None);
        beat.set_modified(SystemTime::now() - Duration::from_secs(10)).unwrap();
        assert!(stalled(run.path(), 0, launched(70), &sup).is_some_and(|age| (10..12).contains(&age.as_secs())));
        // A startup limit shorter than the timeout does not shorten it.
        let short = Supervision { startup_timeout: Duration::from_secs(1), ..sup };
        assert_eq!(stalled(run.path(), 1, launched(5), &short), None);
    }
}
