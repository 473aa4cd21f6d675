//! Elementwise chains that torch runs as several kernels, fused into one: CUDA C++ compiled at
//! run time by NVRTC for the GPU's own architecture (through `cudarc`, which opens libnvrtc
//! and libcuda when first used, so the build needs no CUDA toolkit), and launched on torch's
//! current stream, ordered with torch's own kernels and recorded by a CUDA-graph capture as
//! theirs are. A GPU where NVRTC or the compile is missing gets torch's ops instead;
//! [`crate::kernels::status`] says which, and why.

// With `nvrtc` alone (CI's check) only the tests compile and run the source.
#![cfg_attr(not(feature = "cuda"), allow(dead_code))]

use cudarc::nvrtc::{CompileOptions, Ptx};

#[cfg(feature = "cuda")]
mod gpu;
#[cfg(feature = "cuda")]
pub(crate) use gpu::{cross_entropy_backward, gelu_backward, status};

/// The kernels' CUDA C++ (see the file for what each computes).
pub(crate) const SOURCE: &str = include_str!("../../kernels/fused.cu");

/// The kernels of [`SOURCE`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kernel {
    /// The feed-forward layer's backward past fc2 (GELU's gradient, GELU, fc1's bias gradient).
    GeluBackward,
    /// The cross-entropy's gradient from the logits and each row's log-sum-exp.
    CrossEntropyBackward,
}

/// The kernels' entry points: which kernel, for which element type.
pub(crate) const ENTRIES: [(&str, Kernel, tch::Kind); 4] = [
    ("gelu_backward_f32", Kernel::GeluBackward, tch::Kind::Float),
    ("gelu_backward_bf16", Kernel::GeluBackward, tch::Kind::BFloat16),
    ("cross_entropy_backward_f32", Kernel::CrossEntropyBackward, tch::Kind::Float),
    ("cross_entropy_backward_bf16", Kernel::CrossEntropyBackward, tch::Kind::BFloat16),
];

/// How a kernel of [`SOURCE`] covers `rows × cols` of elements `element_bytes` wide: `vector`
/// adjacent columns a thread (`16 / element_bytes` of them where `cols` is a multiple of that
/// count and the buffers start `aligned` to 16 bytes, else one), in blocks of `threads`;
/// `rows_per_block` rows a block (64, more where the grid's second axis, at most 65 535, would
/// not reach), so `row_blocks` partial sums a column where the kernel sums over rows.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Grid {
    pub(crate) threads: u32,
    pub(crate) col_blocks: u32,
    pub(crate) row_blocks: u32,
    pub(crate) rows_per_block: i64,
    pub(crate) vector: i64,
}

impl Grid {
    pub(crate) fn of(rows: i64, cols: i64, element_bytes: i64, aligned: bool) -> Grid {
        const THREADS: u32 = 256;
        let wide = 16 / element_bytes;
        let vector = if aligned && cols % wide == 0 { wide } else { 1 };
        // The kernel takes 4 (f32) or 8 (bf16) a thread, else 1: a grid sized for another
        // width would leave columns out.
        debug_assert!(matches!((element_bytes, vector), (_, 1) | (4, 4) | (2, 8)), "{element_bytes}-byte elements, {vector} a thread");
        let rows_per_block = 64.max((rows + 65_534) / 65_535);
        let row_blocks = ((rows + rows_per_block - 1) / rows_per_block).max(1);
        let col_blocks = ((cols / vector) as u32).div_ceil(THREADS);
        Grid { threads: THREADS, col_blocks, row_blocks: row_blocks as u32, rows_per_block, vector }
    }
}

/// [`SOURCE`] compiled by NVRTC for `arch` (`compute_90`: PTX the driver finishes for the GPU).
pub(crate) fn compile(arch: &'static str) -> Result<Ptx, String> {
    // SAFETY: only probes whether the library can be opened.
    if !unsafe { cudarc::nvrtc::sys::is_culib_present() } {
        return Err("libnvrtc is not on the library path (the PyPI wheel nvidia-cuda-nvrtc has it)".into());
    }
    let options = CompileOptions { arch: Some(arch), name: Some("sampo_fused.cu".into()), ..Default::default() };
    cudarc::nvrtc::compile_ptx_with_opts(SOURCE, options).map_err(|e| format!("NVRTC: {e:?}"))
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};
    use std::process::Command;

    use super::Grid;

    /// The kernels compile for Hopper (`compute_90`: the H100 and H200) with every entry point
    /// in the PTX. `bash bench/gpu.sh check` fetches the libnvrtc this needs.
    #[test]
    fn kernels_compile_under_nvrtc() {
        let ptx = super::compile("compute_90").unwrap_or_else(|why| panic!("{why}")).to_src();
        for (name, _, _) in super::ENTRIES {
            assert!(ptx.contains(&format!(".entry {name}(")), "{name} is missing from the PTX");
        }
    }

    /// `fused.cu` built for the host by the C++ compiler (`host_harness.cpp`), in a folder of
    /// its own, once for the tests that run it.
    fn host_harness() -> &'static Path {
        static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
        BUILT.get_or_init(build_host_harness)
    }

    fn build_host_harness() -> PathBuf {
        let kernels = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels");
        let dir = std::env::temp_dir().join(format!("sampo-kernels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let exe = dir.join("host_harness");
        let compiler = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
        let status = Command::new(&compiler)
            .args(["-O1", "-std=c++17", "-Wno-unknown-pragmas", "-I"])
            .arg(&kernels)
            .arg(kernels.join("host_harness.cpp"))
            .arg("-o")
            .arg(&exe)
            .status()
            .unwrap_or_else(|e| panic!("{compiler}: {e}"));
        assert!(status.success(), "{compiler} failed on host_harness.cpp");
        exe
    }

    /// `t`'s elements as bytes, bf16 as its bits.
    fn bytes(t: &tch::Tensor) -> Vec<u8> {
        match t.kind() {
            tch::Kind::BFloat16 => Vec::<i16>::try_from(&t.view_dtype(tch::Kind::Int16).flatten(0, -1)).unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
            tch::Kind::Int64 => Vec::<i64>::try_from(&t.flatten(0, -1)).unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
            _ => Vec::<f32>::try_from(&t.flatten(0, -1)).unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// A tensor of `kind` and `shape` from the first of `bytes`, and the rest.
    fn tensor<'a>(bytes: &'a [u8], kind: tch::Kind, shape: &[i64]) -> (tch::Tensor, &'a [u8]) {
        let n = shape.iter().product::<i64>() as usize;
        let t = match kind {
            tch::Kind::BFloat16 => {
                let v: Vec<i16> = bytes[..2 * n].chunks(2).map(|c| i16::from_le_bytes([c[0], c[1]])).collect();
                (tch::Tensor::from_slice(&v).view_dtype(kind), &bytes[2 * n..])
            }
            _ => {
                let v: Vec<f32> = bytes[..4 * n].chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
                (tch::Tensor::from_slice(&v), &bytes[4 * n..])
            }
        };
        (t.0.reshape(shape), t.1)
    }

    /// The largest difference of `got` from `want`, relative to `want`'s largest magnitude.
    pub(super) fn max_rel(got: &tch::Tensor, want: &tch::Tensor) -> f64 {
        let (got, want) = (got.to_kind(tch::Kind::Float), want.to_kind(tch::Kind::Float));
        let scale = want.abs().max().double_value(&[]).max(f64::MIN_POSITIVE);
        (got - &want).abs().max().double_value(&[]) / scale
    }

    /// Shapes, kinds and tolerances the GELU-backward kernel is checked at, on the host and on
    /// a GPU: four columns a thread (f32 at 300 columns, and at 2 400: three blocks of threads,
    /// the last part-full) and eight (bf16 at 2 400: two blocks, the second part-full), one a
    /// thread (bf16 at 300, not a multiple of 8; a single f32 column), rows that end part-way
    /// through a block of rows.
    pub(super) const CASES: [([i64; 3], tch::Kind, f64); 5] = [
        ([3, 70, 300], tch::Kind::Float, 1e-6),
        ([2, 35, 2400], tch::Kind::Float, 1e-6),
        ([3, 70, 300], tch::Kind::BFloat16, 1e-2),
        ([2, 35, 2400], tch::Kind::BFloat16, 1e-2),
        ([130, 1, 1], tch::Kind::Float, 1e-6),
    ];

    /// `kernel` for `kind` run by the host harness over the grid a GPU gets ([`Grid::of`]) for
    /// `rows × cols`, on `inputs` (the harness's buffers are the C++ allocator's, 16-byte
    /// aligned): what it wrote, and the grid.
    fn on_the_host(kernel: super::Kernel, kind: tch::Kind, [rows, cols]: [i64; 2], inputs: &[&tch::Tensor]) -> (Vec<u8>, Grid) {
        let exe = host_harness();
        let grid = Grid::of(rows, cols, kind.elt_size_in_bytes() as i64, true);
        let (entry, _, _) = super::ENTRIES.into_iter().find(|&(_, k, t)| k == kernel && t == kind).expect("an entry for each kernel and kind tested");
        let (input, output) = (exe.with_extension(format!("{entry}.in")), exe.with_extension(format!("{entry}.out")));
        std::fs::write(&input, inputs.iter().flat_map(|t| bytes(t)).collect::<Vec<u8>>()).unwrap();
        let numbers =
            [rows, cols, grid.rows_per_block, grid.vector, grid.col_blocks.into(), grid.row_blocks.into(), grid.threads.into()].map(|n| n.to_string());
        let status = Command::new(exe).arg(entry).args(numbers).arg(&input).arg(&output).status().unwrap();
        assert!(status.success(), "{entry} {rows}×{cols}: the host harness failed: {status}");
        (std::fs::read(&output).unwrap(), grid)
    }

    /// The GELU-backward kernel on the host against torch's CPU GELU, GELU gradient and sum
    /// over rows, at [`CASES`]. Checks the kernel's indexing, its bf16 rounding and its partial
    /// sums without a GPU; `fused_gelu_backward_matches_torchs_ops` runs it on one.
    #[test]
    fn gelu_backward_on_the_host_matches_torchs_ops() {
        for (shape, kind, tol) in CASES {
            tch::manual_seed(7);
            let h = (tch::Tensor::randn(shape, (tch::Kind::Float, tch::Device::Cpu)) * 3.0).to_kind(kind);
            let grad = tch::Tensor::randn(shape, (tch::Kind::Float, tch::Device::Cpu)).to_kind(kind);
            let (rows, cols) = (shape[0] * shape[1], shape[2]);
            let (out, grid) = on_the_host(super::Kernel::GeluBackward, kind, [rows, cols], &[&h, &grad]);
            let (dh, rest) = tensor(&out, kind, &shape);
            let (act, rest) = tensor(rest, kind, &shape);
            let (partial, rest) = tensor(rest, tch::Kind::Float, &[grid.row_blocks.into(), cols]);
            assert!(rest.is_empty(), "{} bytes more than expected", rest.len());
            let want_dh = h.gelu_backward(&grad, "none");
            let want_sum = want_dh.reshape([rows, cols]).sum_dim_intlist(0, false, tch::Kind::Float);
            let got = [dh, act, partial.sum_dim_intlist(0, false, tch::Kind::Float)];
            let want = [want_dh, h.gelu("none"), want_sum];
            for (name, (got, want)) in ["dh", "gelu", "sum"].iter().zip(got.iter().zip(&want)) {
                let tol = if *name == "sum" { tol.max(1e-5) } else { tol };
                let err = max_rel(got, want);
                assert!(err <= tol, "{shape:?} {kind:?} {name}: {err:.2e}");
            }
        }
    }

    /// `[rows, vocab]`, kinds and tolerances the cross-entropy backward is checked at, on the
    /// host and on a GPU: four f32 or eight bf16 columns a thread (64 and 2 400 columns, the
    /// last block of threads part-full at 2 400), one a thread (33).
    pub(super) const LOSS_CASES: [([i64; 2], tch::Kind, f64); 5] = [
        ([70, 64], tch::Kind::Float, 1e-6),
        ([35, 2400], tch::Kind::Float, 1e-6),
        ([70, 64], tch::Kind::BFloat16, 1e-2),
        ([35, 2400], tch::Kind::BFloat16, 1e-2),
        ([130, 33], tch::Kind::Float, 1e-6),
    ];

    /// A loss case's inputs on `device`: logits of `kind`, their rows' log-sum-exp in f32, an
    /// incoming gradient a row (of either sign) and targets (the first and the last column
    /// among them, the rest spread over the lanes of a thread's columns); and the gradient
    /// torch's ops give from them in f32, `g · (softmax − onehot)`.
    pub(super) fn loss_case([rows, cols]: [i64; 2], kind: tch::Kind, device: tch::Device) -> ([tch::Tensor; 4], tch::Tensor) {
        tch::manual_seed(7);
        let x = (tch::Tensor::randn([rows, cols], (tch::Kind::Float, device)) * 4.0).to_kind(kind);
        let exact = x.to_kind(tch::Kind::Float);
        let lse = exact.logsumexp([1], true);
        let g = tch::Tensor::randn([rows, 1], (tch::Kind::Float, device));
        let targets: Vec<i64> = (0..rows).map(|r| if r == 1 { cols - 1 } else { r * 7919 % cols }).collect();
        let target = tch::Tensor::from_slice(&targets).reshape([rows, 1]).to_device(device);
        let onehot = exact.zeros_like().scatter_value(1, &target, 1.0);
        let want = (exact.softmax(1, tch::Kind::Float) - onehot) * &g;
        ([x, lse, g, target], want)
    }

    /// The cross-entropy backward on the host against torch's softmax at [`LOSS_CASES`];
    /// `fused_cross_entropy_backward_matches_torchs_ops` runs it on a GPU.
    #[test]
    fn cross_entropy_backward_on_the_host_matches_torchs_ops() {
        for (shape, kind, tol) in LOSS_CASES {
            let ([x, lse, g, target], want) = loss_case(shape, kind, tch::Device::Cpu);
            let (out, _) = on_the_host(super::Kernel::CrossEntropyBackward, kind, shape, &[&x, &lse, &g, &target]);
            let (grad, rest) = tensor(&out, kind, &shape);
            assert!(rest.is_empty(), "{} bytes more than expected", rest.len());
            let err = max_rel(&grad, &want);
            assert!(err <= tol, "{shape:?} {kind:?}: {err:.2e}");
        }
    }
}
