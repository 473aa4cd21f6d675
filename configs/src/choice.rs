//! The config's closed choices as enums: where a run trains, in which precision, and how GPU
//! ranks sum gradients. Each reads and writes as the string a config file holds, so a wrong
//! value is an error naming the file and key, with the values that would do.

use std::fmt;
use std::str::FromStr;

/// Serde through `FromStr` / `Display`: the config holds the name.
macro_rules! named {
    ($ty:ty) => {
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.collect_str(self)
            }
        }
        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let name = String::deserialize(d)?;
                name.parse().map_err(serde::de::Error::custom)
            }
        }
    };
}

/// `FromStr` / `Display` (and so serde) for an enum of unit variants, each with its name.
macro_rules! names {
    ($ty:ty, $expected:literal, $($variant:ident => $name:literal),+) => {
        impl FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                match s {
                    $($name => Ok(Self::$variant),)+
                    _ => Err(format!("`{s}`: {}", $expected)),
                }
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(match self {
                    $(Self::$variant => $name,)+
                })
            }
        }
        named!($ty);
    };
}

/// The device a worker trains or evaluates on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    /// The host CPU on the fastest backend the build has: LibTorch's CPU kernels in a build
    /// with LibTorch (what `scripts/demo.sh` and `scripts/test.sh` build), else burn's flex.
    #[default]
    Cpu,
    /// The host CPU on burn's pure-Rust flex backend, which every build has and which needs
    /// nothing installed.
    Flex,
    /// An NVIDIA GPU through LibTorch: `cuda:N`, or bare `cuda` for the GPU of this process's
    /// local rank, as torchrun binds them.
    Cuda(Option<usize>),
    /// The GPU code path (LibTorch tensors, torch's kernels) on LibTorch's CPU device: a GPU
    /// build's dry run on a machine without a GPU.
    LibTorchCpu,
}

impl DeviceSpec {
    /// Whether this is the plain CPU (`cpu` or `flex`), where training stays in f32; the GPU
    /// code path's dry run on LibTorch's CPU (`libtorch-cpu`) is not.
    pub fn is_host(self) -> bool {
        matches!(self, DeviceSpec::Cpu | DeviceSpec::Flex)
    }

    /// The GPU this process binds to, given its local rank; `None` off the GPU.
    pub fn gpu_index(self, local_rank: usize) -> Option<usize> {
        match self {
            DeviceSpec::Cuda(index) => Some(index.unwrap_or(local_rank)),
            DeviceSpec::Cpu | DeviceSpec::Flex | DeviceSpec::LibTorchCpu => None,
        }
    }
}

impl FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceSpec::Cpu),
            "flex" => Ok(DeviceSpec::Flex),
            "libtorch-cpu" => Ok(DeviceSpec::LibTorchCpu),
            "cuda" => Ok(DeviceSpec::Cuda(None)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(|n| DeviceSpec::Cuda(Some(n)))
                .ok_or_else(|| format!("`{s}`: expected cpu, flex, cuda, cuda:N or libtorch-cpu")),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Flex => f.write_str("flex"),
            DeviceSpec::LibTorchCpu => f.write_str("libtorch-cpu"),
            DeviceSpec::Cuda(None) => f.write_str("cuda"),
            DeviceSpec::Cuda(Some(n)) => write!(f, "cuda:{n}"),
        }
    }
}

named!(DeviceSpec);

/// The precision of the weights the forward and backward passes see.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 throughout.
    #[default]
    F32,
    /// bf16 weights, activations and gradients over f32 master weights, moments and
    /// gradient sum (mixed precision).
    Bf16,
}

names!(Precision, "expected f32 or bf16", F32 => "f32", Bf16 => "bf16");

/// Which activations a training step keeps for its backward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActivationCheckpointing {
    /// Every intermediate, kept from the forward.
    #[default]
    None,
    /// Each block's input only (the transformer's blocks, the tokenizer's residual blocks):
    /// the block runs again in the backward (LibTorch).
    Blocks,
}

names!(ActivationCheckpointing, "expected none or blocks", None => "none", Blocks => "blocks");

/// How several GPU ranks sum their gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GpuReduce {
    /// In GPU memory, over NCCL.
    #[default]
    Nccl,
    /// Through host memory, over the host collective (MPI): the fallback.
    Host,
}

names!(GpuReduce, "expected nccl or host", Nccl => "nccl", Host => "host");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_wrong_ones_say_what_would_do() {
        for name in ["cpu", "flex", "cuda", "cuda:3", "libtorch-cpu"] {
            assert_eq!(name.parse::<DeviceSpec>().unwrap().to_string(), name);
        }
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap().gpu_index(2), Some(2));
        assert_eq!("cuda:1".parse::<DeviceSpec>().unwrap().gpu_index(2), Some(1));
        assert_eq!("cuda:x".parse::<DeviceSpec>().unwrap_err(), "`cuda:x`: expected cpu, flex, cuda, cuda:N or libtorch-cpu");
        assert_eq!("f16".parse::<Precision>().unwrap_err(), "`f16`: expected f32 or bf16");
        assert_eq!(serde_json::to_string(&Precision::Bf16).unwrap(), "\"bf16\"");
        assert_eq!(serde_json::from_str::<GpuReduce>("\"host\"").unwrap(), GpuReduce::Host);
    }
}
