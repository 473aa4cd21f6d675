//! The collective operations a data-parallel step needs, behind one small interface so MPI
//! (host memory) and NCCL (device memory) implementations can sit side by side.

/// Rank and world of this process, and the reductions over it.
pub trait Collective {
    /// This process's rank, `0..world_size`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn world_size(&self) -> usize;
    /// Element-wise sum over ranks, in place (every rank gets the result).
    fn all_reduce_sum(&self, buf: &mut [f32]);
    /// Rank 0's buffer copied to every rank, in place.
    fn broadcast(&self, buf: &mut [f32]);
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
