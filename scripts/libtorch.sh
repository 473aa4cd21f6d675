# LibTorch for the build, sourced by scripts/demo.sh, scripts/test.sh and bench/gpu.sh from
# the repository root. The PyPI torch==2.11.0 wheel's libtorch, unpacked once into
# .tools/libtorch (the GPU build links it), and its CPU libraries alone in .tools/libtorch-cpu
# (the CPU build links them: torch's CPU kernels serve `device = "cpu"`, flex stays the
# fallback of a plain `cargo build`). Idempotent: nothing is fetched twice.

# The cargo features of the CPU build: LibTorch in every binary that trains or evaluates.
CPU_BUILD_FEATURES=(--features sampo-trainer/tch,sampo-eval/tch,sampo-bench/tch)

# The libtorch of the PyPI torch wheel the GPU machine runs (2.11.0), unpacked once into
# .tools/libtorch.
fetch_libtorch() {
    [ -d .tools/libtorch/lib ] && return
    local tmp; tmp=$(mktemp -d)
    echo "setup: pip download torch==2.11.0 (its libtorch, about 1 GB, once)"
    python3 -m pip download -q --no-deps torch==2.11.0 -d "$tmp"
    python3 - "$tmp"/torch-2.11.0-*.whl .tools/libtorch <<'PY'
import sys, zipfile, pathlib, shutil
wheel, dest = sys.argv[1], pathlib.Path(sys.argv[2])
z = zipfile.ZipFile(wheel)
names = [n for n in z.namelist() if n.startswith(("torch/lib/", "torch/include/", "torch/share/"))]
z.extractall(dest.parent / "libtorch.tmp", names)
shutil.move(str(dest.parent / "libtorch.tmp" / "torch"), str(dest))
PY
    rm -rf "$tmp" .tools/libtorch.tmp
}

# CUDA's runtime headers (.tools/cuda-include, from PyPI's CUDA 13.0 runtime and crt wheels,
# the CUDA torch 2.11.0 was built with), which the GPU build's CUDA-graph shim compiles against.
fetch_cuda_headers() {
    export CUDA_INCLUDE="$PWD/.tools/cuda-include"
    [ -e "$CUDA_INCLUDE/crt/host_config.h" ] && [ -e "$CUDA_INCLUDE/cuda_runtime_api.h" ] && return
    local tmp; tmp=$(mktemp -d)
    python3 -m pip download -q --no-deps "nvidia-cuda-runtime==13.0.*" "nvidia-cuda-crt==13.0.*" -d "$tmp"
    python3 - "$CUDA_INCLUDE" "$tmp"/*.whl <<'PY'
import sys, zipfile, pathlib
dest, prefix = pathlib.Path(sys.argv[1]), "nvidia/cu13/include/"
for wheel in sys.argv[2:]:
    z = zipfile.ZipFile(wheel)
    for n in z.namelist():
        if n.startswith(prefix) and not n.endswith("/"):
            out = dest / n[len(prefix):]
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(z.read(n))
PY
    rm -rf "$tmp"
}

# The same libtorch for a machine without a GPU (.tools/libtorch-cpu): its CPU libraries only,
# with an empty libtorch.so (the real one pulls in libtorch_cuda and all of CUDA), plus the
# two CUDA libraries libtorch_cpu itself needs (cudart, cupti: small PyPI wheels).
cpu_libtorch() {
    fetch_libtorch
    local dir=.tools/libtorch-cpu
    if [ ! -e "$dir/lib/libtorch.so" ]; then
        mkdir -p "$dir/lib" "$dir/cuda"
        ln -sfn ../libtorch/include "$dir/include"
        ln -sfn ../libtorch/share "$dir/share"
        for lib in .tools/libtorch/lib/*; do
            case $(basename "$lib") in
            libtorch.so | libtorch_cuda* | libc10_cuda* | libcaffe2_nvrtc* | libtorch_nvshmem* | libtorch_python*) ;;
            *) ln -sfn "../../libtorch/lib/$(basename "$lib")" "$dir/lib/" ;;
            esac
        done
        wheel_libs "$dir/cuda" "nvidia-cuda-runtime==13.* nvidia-cuda-cupti==13.*" libcudart.so libcupti.so
        echo "" | cc -shared -fPIC -x c - -o "$dir/lib/libtorch.so" -Wl,-soname,libtorch.so
    fi
    export LIBTORCH="$PWD/$dir" LIBTORCH_BYPASS_VERSION_CHECK=1
    on_library_path "$PWD/$dir/lib" "$PWD/$dir/cuda"
}

# NVRTC (CUDA 13.0's, from PyPI's nvidia-cuda-nvrtc wheel) in .tools/nvrtc, on the library
# path: what compiles the fused kernels' source, which `bash bench/gpu.sh check` tests without
# a GPU. Idempotent.
fetch_nvrtc() {
    local dir=.tools/nvrtc
    if [ ! -e "$dir/libnvrtc.so.13" ]; then
        echo "setup: pip download nvidia-cuda-nvrtc==13.0.* (NVRTC, about 90 MB, once)"
        wheel_libs "$dir" "nvidia-cuda-nvrtc==13.0.*" libnvrtc.so.13 libnvrtc-builtins.so.13.0
    fi
    on_library_path "$PWD/$dir"
}

# The files named PREFIX… (or longer names starting so) from the PyPI wheels SPECS (one
# requirement a word), copied flat into DEST: a CUDA wheel's shared libraries, not installed.
#   wheel_libs DEST "SPEC …" PREFIX…
wheel_libs() {
    local dest=$1 specs=$2; shift 2
    local tmp; tmp=$(mktemp -d)
    # shellcheck disable=SC2086 # one requirement a word
    python3 -m pip download -q --no-deps $specs -d "$tmp"
    python3 - "$dest" "$tmp" "$@" <<'PY'
import sys, zipfile, pathlib
dest, wheels, prefixes = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), tuple(sys.argv[3:])
dest.mkdir(parents=True, exist_ok=True)
for wheel in sorted(wheels.glob("*.whl")):
    z = zipfile.ZipFile(wheel)
    for n in z.namelist():
        if pathlib.Path(n).name.startswith(prefixes):
            (dest / pathlib.Path(n).name).write_bytes(z.read(n))
PY
    rm -rf "$tmp"
}

# DIR… put first on LD_LIBRARY_PATH, once per shell: a second call (demo then tests, or a
# script sourcing another) finds the first DIR there and leaves the path as it is.
on_library_path() {
    case ":${LD_LIBRARY_PATH:-}:" in
    *":$1:"*) ;;
    *) export LD_LIBRARY_PATH="$(IFS=:; echo "$*")${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
    esac
}
