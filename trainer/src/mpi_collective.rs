//! Gradient reduction over MPI (host memory): the fallback on one machine and the path between
//! machines. Buffers are reduced in buckets of about 25 MiB, all posted as non-blocking
//! all-reduces before any is awaited, so copies and reductions of different buckets overlap.

use mpi::collective::SystemOperation;
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::*;

use crate::Collective;

/// Elements per all-reduce bucket: 25 MiB of f32, as PyTorch DDP's default bucket.
pub const BUCKET_ELEMS: usize = 25 * 1024 * 1024 / 4;

/// `MPI_COMM_WORLD` of an initialised MPI universe.
pub struct MpiCollective {
    _universe: mpi::environment::Universe,
    world: SimpleCommunicator,
    local_rank: usize,
}

impl MpiCollective {
    /// Initialises MPI; `None` when it was initialised already.
    pub fn init() -> Option<Self> {
        let universe = mpi::initialize()?;
        let world = universe.world();
        // The ranks that share this host's memory, in world order: a local rank no launcher
        // variable has to name (MPICH's mpiexec names none of the ones Open MPI and Slurm set).
        let local_rank = world.split_shared(world.rank()).rank() as usize;
        Some(MpiCollective { _universe: universe, world, local_rank })
    }

    /// Sums `buf` over ranks with one blocking `MPI_Allreduce` (the benchmark's baseline).
    pub fn raw_all_reduce_sum(&self, buf: &mut [f32]) {
        let send = buf.to_vec();
        self.world.all_reduce_into(&send[..], buf, SystemOperation::sum());
    }

    /// Sums `buf` over ranks in buckets, all in flight at once.
    pub fn bucketed_all_reduce_sum(&self, buf: &mut [f32]) {
        let send = buf.to_vec();
        mpi::request::multiple_scope(send.len().div_ceil(BUCKET_ELEMS), |scope, requests| {
            for (src, dst) in send.chunks(BUCKET_ELEMS).zip(buf.chunks_mut(BUCKET_ELEMS)) {
                requests.add(self.world.immediate_all_reduce_into(scope, src, dst, SystemOperation::sum()));
            }
            let mut finished = Vec::new();
            requests.wait_all(&mut finished);
        });
    }
}

impl Collective for MpiCollective {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn barrier(&self) {
        self.world.barrier();
    }
    fn world_size(&self) -> usize {
        self.world.size() as usize
    }
    fn local_rank(&self) -> usize {
        self.local_rank
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) {
        if self.world_size() > 1 {
            self.bucketed_all_reduce_sum(buf);
        }
    }
    fn broadcast(&self, buf: &mut [f32]) {
        self.world.process_at_rank(0).broadcast_into(buf);
    }
}
