//! Which device a worker trains on (see [`sampo_ops::device`]).

pub use sampo_ops::device::{gpu_index, is_host, local_rank, select, DeviceError};
