//! The crate's build script: the LibTorch run path every crate that links burn gets
//! (`libtorch_rpath.rs`), and, in a build with the `tch` feature, the torch shim
//! (`shim/torch_shim.cpp`: entry points `tch` does not bind) compiled against the libtorch
//! that torch-sys links (`LIBTORCH`, with the flags torch-sys compiles its own wrapper with).

#[path = "libtorch_rpath.rs"]
mod libtorch_rpath;

use std::path::PathBuf;

fn main() {
    libtorch_rpath::main();
    println!("cargo:rerun-if-changed=shim/torch_shim.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    if std::env::var_os("CARGO_FEATURE_TCH").is_none() {
        return;
    }
    let root = PathBuf::from(std::env::var_os("LIBTORCH").expect(
        "the tch feature builds the torch shim against LIBTORCH: run the build through scripts/libtorch.sh \
         (scripts/demo.sh, scripts/test.sh, bench/gpu.sh build) or set LIBTORCH to a libtorch",
    ));
    cc::Build::new()
        .cpp(true)
        .file("shim/torch_shim.cpp")
        .include(root.join("include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={}", std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into())))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .warnings(false)
        .compile("sampo_torch_shim");
}
