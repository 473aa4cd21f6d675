//! Our bucketed all-reduce of a SAMPO-B-sized gradient against one raw `MPI_Allreduce` of the
//! same bytes, in the same run. Run under MPI:
//!
//! `mpirun --allow-run-as-root --bind-to none -np 2 target/release/bench-allreduce [elements] [repeats]`

use std::time::Instant;

use sampo_trainer::mpi_collective::MpiCollective;
use sampo_trainer::Collective;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    // SAMPO-B's transformer: 210.4 M parameters (sampo-params); 330 M is the round figure of
    // the transformer with the tokenizer's 115 M.
    let n: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(330_000_000);
    let repeats: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(5);
    let mpi = MpiCollective::init().ok_or_else(|| anyhow::anyhow!("MPI already initialised"))?;
    let (rank, world) = (mpi.rank(), mpi.world_size());
    let mut buf: Vec<f32> = (0..n).map(|i| ((i % 1000) as f32) * 1e-3 + rank as f32).collect();

    let mut time = |f: &mut dyn FnMut(&mut [f32])| {
        f(&mut buf); // warm-up
        mpi.barrier();
        let start = Instant::now();
        for _ in 0..repeats {
            f(&mut buf);
        }
        mpi.barrier();
        start.elapsed().as_secs_f64() / repeats as f64
    };
    let raw = time(&mut |b| mpi.raw_all_reduce_sum(b));
    let ours = time(&mut |b| mpi.all_reduce_sum(b));
    if rank == 0 {
        let gb = (n * 4) as f64 / 1e9;
        println!("all-reduce of {n} f32 ({gb:.2} GB) over {world} ranks, {repeats} repeats");
        println!("raw MPI_Allreduce:       {:.3} s  ({:.2} GB/s algorithm bandwidth)", raw, gb / raw);
        println!("bucketed (25 MiB, async): {:.3} s  ({:.2} GB/s)", ours, gb / ours);
        println!("ratio (raw time / ours):  {:.3}", raw / ours);
    }
    Ok(())
}
