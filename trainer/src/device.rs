//! Which device a worker trains on (see [`sampo_ops::device`]).

pub use sampo_ops::device::{backend_name, compute_threads, local_rank, rank_cores, seed, select, DeviceError, DeviceSpec};
