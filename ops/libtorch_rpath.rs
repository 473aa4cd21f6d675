//! Build script of every crate whose binaries or tests link burn (and so LibTorch, in a build
//! with the `tch` feature): it writes the CPU libtorch the build linked (`LIBTORCH`, which
//! `scripts/libtorch.sh` sets) into them as their library search path, so that
//! `target/release/sampo-train` starts without LD_LIBRARY_PATH. torch-sys adds none of its own.
//!
//! (`ops/build.rs` calls it as a module, beside compiling the torch shim.)
//!
//! DT_RPATH rather than DT_RUNPATH: libtorch_cpu.so finds its own CUDA-runtime dependencies
//! (`cuda/`) only through the executable's DT_RPATH. A GPU libtorch (one with
//! libtorch_cuda.so) gets nothing here: the GPU machine points LD_LIBRARY_PATH at its own
//! torch/lib, and a DT_RPATH would win over that.

use std::path::PathBuf;

pub fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let Some(root) = std::env::var_os("LIBTORCH").map(PathBuf::from) else { return };
    if root.join("lib/libtorch_cuda.so").exists() {
        return;
    }
    let dirs: Vec<String> = ["lib", "cuda"].iter().map(|d| root.join(d)).filter(|d| d.is_dir()).map(|d| d.display().to_string()).collect();
    if !dirs.is_empty() {
        println!("cargo:rustc-link-arg=-Wl,--disable-new-dtags,-rpath,{}", dirs.join(":"));
    }
}
