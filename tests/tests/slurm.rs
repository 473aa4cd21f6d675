//! `sampo-launch` under a real one-node Slurm cluster (`scripts/slurm-local.sh`: munge,
//! slurmctld and slurmd on this machine): ranks started by `srun` inside `salloc`, their rank
//! and local rank from Slurm, train as the same workers under `mpirun` do.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sampo_tests::{bin, master_weights, repo, short_run_args, synth_data};

const TOKENIZER: &[&str] = &["train.steps=6", "train.batch_size=4", "train.micro_batch=2", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=2"];

/// The cluster, stopped when dropped.
struct Cluster {
    dir: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Self {
        let out = Command::new("bash").arg(repo().join("scripts/slurm-local.sh")).arg("start").arg(dir).output().unwrap();
        assert!(out.status.success(), "slurm-local.sh start: {}", String::from_utf8_lossy(&out.stderr));
        Cluster { dir: dir.to_path_buf() }
    }

    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg(repo().join("scripts/slurm-local.sh")).arg("stop").arg(&self.dir).status();
    }
}

fn assert_ok(out: &Output, what: &str) {
    assert!(out.status.success(), "{what} failed ({:?}):\n{}", out.status, String::from_utf8_lossy(&out.stderr));
}

fn final_checkpoint(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints/step_00000006")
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
    assert_ok(&Command::new(bin("sampo-launch")).args(&mpirun).current_dir(dir.path()).output().unwrap(), "mpirun");

    let slurm_run = dir.path().join("slurm");
    let out = Command::new("salloc")
        .args(["-n", "2", "--quiet"])
        .arg(bin("sampo-launch"))
        .args(short_run_args("tiny_tokenizer.toml", &slurm_run, &data, TOKENIZER))
        .env("SLURM_CONF", cluster.conf())
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_ok(&out, "salloc sampo-launch");
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(said.contains("srun --ntasks=2 --mpi=pmix"), "not launched through srun:\n{said}");

    let (a, b) = (master_weights(&final_checkpoint(&dir.path().join("mpirun"))), master_weights(&final_checkpoint(&slurm_run)));
    let differ = a.iter().zip(&b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
    assert!(a.len() == b.len() && differ == 0, "{differ} of {} parameters differ", a.len());
    for rank in 0..2 {
        assert!(slurm_run.join(format!("logs/rank_{rank}.log")).exists(), "no log of rank {rank}");
    }
}
