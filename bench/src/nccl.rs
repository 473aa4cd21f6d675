//! The device gradient all-reduce (`NcclCollective`, what `sampo-train` runs when several ranks
//! train on GPUs) against the host path it replaces (download, MPI or nothing, upload), on the
//! same buffer in the same run, and a check that every element holds the sum over ranks.
//!
//! `bench-nccl [floats] [repeats]` — one process on one GPU, or under `mpirun` one per GPU
//! (built with the `mpi` feature). Default: SAMPO-B's 210.4 M parameters.

use std::time::Instant;

use burn::prelude::*;
use sampo_trainer::collective::all_reduce_through_host;
use sampo_trainer::nccl::NcclCollective;
use sampo_trainer::Collective;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(210_400_000);
    let repeats: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(10);
    let host = sampo_trainer::collective::launched()?;
    let (rank, world) = (host.rank(), host.world_size());
    let gpu = host.local_rank();
    let device = sampo_trainer::device::select(sampo_config::DeviceSpec::Cuda(Some(gpu)), gpu)?;
    let nccl = NcclCollective::init(host, gpu)?;

    // Rank r holds r + 1 + (i mod 7): the sum over ranks is world·(world + 1)/2 + world·(i mod 7).
    let pattern = Tensor::<1, Int>::arange(0..n as i64, &device).remainder_scalar(7).float();
    let mine = pattern.clone().add_scalar((rank + 1) as f32);
    let want = pattern.mul_scalar(world as f32).add_scalar((world * (world + 1) / 2) as f32);
    let summed = nccl.all_reduce_sum_device(mine.clone());
    let wrong: i64 = summed.not_equal(want).int().sum().into_scalar();
    anyhow::ensure!(wrong == 0, "rank {rank}: {wrong} of {n} elements differ from the sum over ranks");

    let time = |reduce: &dyn Fn(Tensor<1>) -> Tensor<1>| {
        let _: f32 = reduce(mine.clone()).slice(0..1).into_scalar(); // warm-up
        nccl.broadcast(&mut [0.0]); // a barrier
        let start = Instant::now();
        for _ in 0..repeats {
            let _: f32 = reduce(mine.clone()).slice(0..1).into_scalar();
        }
        start.elapsed().as_secs_f64() / repeats as f64
    };
    let through_host = time(&|t| all_reduce_through_host(&nccl, t));
    let on_device = time(&|t| nccl.all_reduce_sum_device(t));
    if rank == 0 {
        let gb = (n * 4) as f64 / 1e9;
        println!(
            "{}",
            serde_json::json!({
                "floats": n, "gb": gb, "ranks": world, "repeats": repeats, "sums_checked": true,
                "host_path_s": through_host, "nccl_s": on_device, "ratio_host_over_nccl": through_host / on_device,
                "nccl_bus_gb_per_s": gb * 2.0 * (world as f64 - 1.0) / world as f64 / on_device,
            })
        );
    }
    Ok(())
}
