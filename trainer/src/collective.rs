//! The collective operations a data-parallel step needs, behind one small interface so MPI
//! (host memory) and NCCL (device memory) implementations can sit side by side.

use burn::prelude::*;

/// Rank and world of this process, and the reductions over it.
pub trait Collective {
    /// This process's rank, `0..world_size`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn world_size(&self) -> usize;
    /// This process's rank among the ranks on its host: the GPU a bare `cuda` takes. By
    /// default the launcher's ([`crate::device::local_rank`]); MPI counts the ranks that share
    /// this host's memory, whichever launcher started them.
    fn local_rank(&self) -> usize {
        crate::device::local_rank()
    }
    /// Element-wise sum over ranks, in place (every rank gets the result).
    fn all_reduce_sum(&self, buf: &mut [f32]);
    /// Rank 0's buffer copied to every rank, in place.
    fn broadcast(&self, buf: &mut [f32]);
    /// Waits for the other ranks. By default a one-word broadcast, which holds every rank
    /// until rank 0 arrives (all the trainer needs: rank 0 prepares, the others read); MPI
    /// overrides it with a full barrier.
    fn barrier(&self) {
        self.broadcast(&mut [0.0]);
    }
    /// Element-wise sum over ranks of a flat f32 tensor on an accelerator. By default through
    /// host memory (download, [`all_reduce_sum`](Collective::all_reduce_sum), upload); NCCL
    /// sums in device memory.
    fn all_reduce_sum_device(&self, buf: Tensor<1>) -> Tensor<1> {
        all_reduce_through_host(self, buf)
    }
}

/// [`Collective::all_reduce_sum_device`] through host memory: download, sum with
/// [`Collective::all_reduce_sum`], upload (the default, and the baseline NCCL is timed against).
pub fn all_reduce_through_host(collective: &(impl Collective + ?Sized), buf: Tensor<1>) -> Tensor<1> {
    let device = buf.device();
    let mut host = sampo_ops::device::download(buf);
    collective.all_reduce_sum(&mut host);
    let n = host.len();
    Tensor::from_data(TensorData::new(host, [n]), &device)
}

pub use sampo_config::worker_env::launcher_rank;

/// The collective this process was launched into: MPI under `mpirun`/`srun` (they export the
/// world size), else one process. Several ranks in a build without MPI is an error, not N
/// separate one-rank runs writing one run dir; so is an MPI world of another size than the
/// `sampo-launch` that started it asked for.
pub fn launched() -> anyhow::Result<Box<dyn Collective>> {
    #[cfg(feature = "mpi")]
    if sampo_config::worker_env::started_by_mpi() {
        let mpi = crate::mpi_collective::MpiCollective::init().ok_or_else(|| anyhow::anyhow!("MPI was already initialised"))?;
        if let Some(asked) = sampo_config::WorkerEnv::from_process().world_size {
            anyhow::ensure!(
                mpi.world_size() == asked,
                "sampo-launch started {asked} workers, but MPI joined {} into this one's world: the launcher and the MPI library disagree (srun's --mpi plugin?)",
                mpi.world_size()
            );
        }
        return Ok(Box::new(mpi));
    }
    let ranks = sampo_config::worker_env::launcher_world_size();
    let rank = launcher_rank();
    let why = if cfg!(feature = "mpi") {
        "no MPI launcher started it (mpirun, or srun with an --mpi plugin the MPI library speaks, such as pmix)"
    } else {
        "this build has no MPI (feature mpi)"
    };
    anyhow::ensure!(ranks == 1 && rank == 0, "launched as rank {rank} of {ranks}, but {why}: every rank would train alone into one run dir");
    Ok(Box::new(SingleProcess))
}

/// Rank 0's bytes copied to every rank, in place. They travel as f32 words, bit for bit (a
/// broadcast copies, it never computes, so no bit pattern is changed on the way).
pub fn broadcast_bytes(collective: &dyn Collective, bytes: &mut [u8]) {
    let mut words: Vec<f32> = bytes
        .chunks(4)
        .map(|c| {
            let mut word = [0u8; 4];
            word[..c.len()].copy_from_slice(c);
            f32::from_bits(u32::from_le_bytes(word))
        })
        .collect();
    collective.broadcast(&mut words);
    for (chunk, word) in bytes.chunks_mut(4).zip(words) {
        let n = chunk.len();
        chunk.copy_from_slice(&word.to_bits().to_le_bytes()[..n]);
    }
}

/// One process: reductions are the identity.
#[derive(Debug, Default, Clone, Copy)]
pub struct SingleProcess;

impl Collective for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, _: &mut [f32]) {}
    fn broadcast(&self, _: &mut [f32]) {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;

    /// Rank 0: records the words it broadcasts.
    struct Sender(RefCell<Vec<f32>>);
    /// Rank 1: receives the words rank 0 sent.
    struct Receiver(Vec<f32>);

    impl Collective for Sender {
        fn rank(&self) -> usize {
            0
        }
        fn world_size(&self) -> usize {
            2
        }
        fn all_reduce_sum(&self, _: &mut [f32]) {}
        fn broadcast(&self, buf: &mut [f32]) {
            *self.0.borrow_mut() = buf.to_vec();
        }
    }

    impl Collective for Receiver {
        fn rank(&self) -> usize {
            1
        }
        fn world_size(&self) -> usize {
            2
        }
        fn all_reduce_sum(&self, _: &mut [f32]) {}
        fn broadcast(&self, buf: &mut [f32]) {
            buf.copy_from_slice(&self.0);
        }
    }

    /// Every byte value arrives unchanged, NaN bit patterns (`ff ff ff 7f`, `01 00 80 ff`) and
    /// a tail shorter than a word included: the NCCL unique id travels this way.
    #[test]
    fn bytes_cross_the_float_broadcast_unchanged() {
        let sent: Vec<u8> = (0..=255u8).chain([0xff, 0xff, 0xff, 0x7f, 0x01, 0x00, 0x80, 0xff, 0xff]).collect();
        let sender = Sender(RefCell::new(Vec::new()));
        broadcast_bytes(&sender, &mut sent.clone());
        let mut got = vec![0u8; sent.len()];
        broadcast_bytes(&Receiver(sender.0.into_inner()), &mut got);
        assert_eq!(got, sent);
    }
}
