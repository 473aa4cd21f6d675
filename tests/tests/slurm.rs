//! `sampo-launch` under a real one-node Slurm cluster (`scripts/slurm-local.sh`: munge,
//! slurmctld and slurmd on this machine): ranks started by `srun` inside `salloc` (MPI joined
//! through srun's PMIx plugin) train as the same workers under `mpirun` do.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use sampo_checkpoint::RunDir;
use sampo_tests::{
    assert_bitwise, assert_ok, assert_stall_detected, bin, checkpoint_at, kill, pid_of, repo, run_args, short_run_args, synth_data, wait_for_step,
    RESTARTED_RUN,
};

const TOKENIZER: &[&str] =
    &["train.steps=6", "train.batch_size=4", "train.micro_batch=2", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=2"];

/// The cluster, stopped when dropped; one at a time (its daemons listen on fixed ports).
struct Cluster {
    dir: PathBuf,
    _one_at_a_time: std::sync::MutexGuard<'static, ()>,
}

static CLUSTER: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Cluster {
    fn start(dir: &Path) -> Self {
        let guard = CLUSTER.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let out = Command::new("bash").arg(repo().join("scripts/slurm-local.sh")).arg("start").arg(dir).output().unwrap();
        assert!(out.status.success(), "slurm-local.sh start: {}", String::from_utf8_lossy(&out.stderr));
        Cluster { dir: dir.to_path_buf(), _one_at_a_time: guard }
    }

    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }

    /// `salloc -n 2 sampo-launch ARGS` in `cwd`, its output piped.
    fn launch(&self, args: &[String], cwd: &Path) -> Child {
        Command::new("salloc")
            .args(["-n", "2", "--quiet"])
            .arg(bin("sampo-launch"))
            .args(args)
            .env("SLURM_CONF", self.conf())
            .current_dir(cwd)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg(repo().join("scripts/slurm-local.sh")).arg("stop").arg(&self.dir).status();
    }
}

/// `srun -n 2 sampo-train` with no PMI plugin starts two tasks that MPI never joins: both are
/// refused, by srun's task count, before either writes anything (task 0 used to train alone
/// into the run dir the two share).
#[test]
fn srun_tasks_that_mpi_did_not_join_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let run = dir.path().join("run");
    let out = Command::new("salloc")
        .args(["-n", "2", "--quiet", "srun", "--mpi=none"])
        .arg(bin("sampo-train"))
        .args(short_run_args("tiny_tokenizer.toml", &run, &dir.path().join("data"), TOKENIZER))
        .env("SLURM_CONF", cluster.conf())
        .current_dir(dir.path())
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{said}");
    for rank in 0..2 {
        assert!(said.contains(&format!("launched as rank {rank} of 2")), "task {rank} was not refused:\n{said}");
    }
    assert!(!run.exists(), "nothing may be written");
}

/// `salloc -n 2 sampo-launch …` ends with the parameters of `sampo-launch --workers 2 …` under
/// mpirun, bitwise, and leaves a log per rank.
#[test]
fn two_tasks_under_slurm_equal_two_mpirun_workers_bitwise() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let data = synth_data(dir.path());

    let mut mpirun = short_run_args("tiny_tokenizer.toml", &dir.path().join("mpirun"), &data, TOKENIZER);
    mpirun.extend(["--workers".into(), "2".into()]);
    assert_ok(&run_args("sampo-launch", &mpirun, dir.path()), "mpirun");

    let slurm_run = dir.path().join("slurm");
    let out = cluster.launch(&short_run_args("tiny_tokenizer.toml", &slurm_run, &data, TOKENIZER), dir.path()).wait_with_output().unwrap();
    assert_ok(&out, "salloc sampo-launch");
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(said.contains("srun --ntasks=2 --mpi=pmix"), "not launched through srun:\n{said}");

    assert_bitwise(&checkpoint_at(&dir.path().join("mpirun"), 6), &checkpoint_at(&slurm_run, 6));
    for rank in 0..2 {
        assert!(RunDir::new(&slurm_run).rank_log(rank).exists(), "no log of rank {rank}");
    }
}

/// `kill -9` of one task mid-run: the launcher names the rank, restarts the step from the
/// newest valid checkpoint inside the same allocation, and ends with the uninterrupted run's
/// parameters bitwise.
#[test]
fn killed_task_is_restarted_from_the_newest_checkpoint_bitwise() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let data = synth_data(dir.path());
    let cfg = RESTARTED_RUN;
    let straight = dir.path().join("straight");
    let child = cluster.launch(&short_run_args("tiny_tokenizer.toml", &straight, &data, &cfg), dir.path());
    assert_ok(&child.wait_with_output().unwrap(), "uninterrupted");

    let killed = dir.path().join("killed");
    let mut args = short_run_args("tiny_tokenizer.toml", &killed, &data, &cfg);
    args.extend(["--max-restarts", "1", "--timeout", "120"].map(String::from));
    let child = cluster.launch(&args, dir.path());
    wait_for_step(&killed, 1, 4, Duration::from_secs(120));
    kill(pid_of(&killed, 1), 9);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("sampo-launch: rank 1"), "names the rank: {stderr}");
    assert!(stderr.contains("restart 1/1 from"), "{stderr}");
    assert_bitwise(&checkpoint_at(&straight, 10), &checkpoint_at(&killed, 10));
}

/// A task stopped with SIGSTOP is a failure after `--timeout` (exit 124), not a hang.
#[test]
fn stalled_task_is_detected_within_the_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let data = synth_data(dir.path());
    let run = dir.path().join("stalled");
    let mut args =
        short_run_args("tiny_tokenizer.toml", &run, &data, &["train.steps=200", "train.batch_size=2", "train.eval_every=1000", "train.eval_batches=1"]);
    args.extend(["--max-restarts", "0", "--timeout", "8"].map(String::from));
    assert_stall_detected(cluster.launch(&args, dir.path()), &run, Duration::from_secs(60));
}

/// `scancel` of the job mid-run: the launcher does not restart into the dead allocation; it
/// exits non-zero with one line naming the job, and the newest checkpoint stays valid.
#[test]
fn cancelled_job_exits_non_zero_and_keeps_the_newest_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let data = synth_data(dir.path());
    let run = dir.path().join("cancelled");
    let mut args = short_run_args(
        "tiny_tokenizer.toml",
        &run,
        &data,
        &["train.steps=200", "train.checkpoint_every=2", "train.batch_size=2", "train.eval_every=1000", "train.eval_batches=1"],
    );
    args.extend(["--max-restarts", "2"].map(String::from));
    let child = cluster.launch(&args, dir.path());
    wait_for_step(&run, 0, 3, Duration::from_secs(120));
    let queue = Command::new("squeue").args(["-h", "-o", "%i"]).env("SLURM_CONF", cluster.conf()).output().unwrap();
    let job = String::from_utf8_lossy(&queue.stdout).trim().to_string();
    assert_ok(&Command::new("scancel").arg(&job).env("SLURM_CONF", cluster.conf()).output().unwrap(), "scancel");
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    let reason = format!("sampo-launch: Slurm job {job} is no longer running");
    assert_eq!(stderr.lines().filter(|l| l.contains(&reason)).count(), 1, "{stderr}");
    assert!(!stderr.contains("restart 1/2"), "restarted into a cancelled job: {stderr}");
    let newest = sampo_checkpoint::newest_valid(&run).expect("a valid checkpoint after scancel");
    assert!(newest.join("model.safetensors").exists());
}
