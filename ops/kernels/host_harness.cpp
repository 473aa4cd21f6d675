// fused.cu run on the host, one thread after another, for the tests (ops/src/torch/kernels.rs):
// what the kernels compute, checked against torch's CPU ops without a GPU. Valid because no
// kernel of fused.cu shares memory between its threads or waits on another.
//
//   host_harness KERNEL ROWS COLS ROWS_PER_BLOCK VECTOR COL_BLOCKS ROW_BLOCKS THREADS IN OUT
//
// KERNEL is gelu_backward_f32 or gelu_backward_bf16. IN holds h, then grad (ROWS × COLS
// elements each); OUT gets grad as the kernel left it, act, then partial (ROW_BLOCKS × COLS f32).
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

#define __device__
#define __global__
#define __forceinline__ inline

struct Dim3 {
    unsigned int x, y, z;
};
static Dim3 blockIdx, blockDim, threadIdx;

static inline float __uint_as_float(unsigned int u) {
    float f;
    std::memcpy(&f, &u, sizeof f);
    return f;
}
static inline unsigned int __float_as_uint(float f) {
    unsigned int u;
    std::memcpy(&u, &f, sizeof u);
    return u;
}

#include "fused.cu"

template <typename T>
static int run(void (*kernel)(const T *, T *, T *, float *, long long, long long, long long, long long), char **argv) {
    long long rows = atoll(argv[2]), cols = atoll(argv[3]), rows_per_block = atoll(argv[4]), vector = atoll(argv[5]);
    unsigned col_blocks = atoi(argv[6]), row_blocks = atoi(argv[7]), threads = atoi(argv[8]);
    size_t n = (size_t)(rows * cols);
    std::vector<T> h(n), grad(n), act(n);
    std::vector<float> partial((size_t)row_blocks * cols);
    FILE *in = fopen(argv[9], "rb");
    if (!in || fread(h.data(), sizeof(T), n, in) != n || fread(grad.data(), sizeof(T), n, in) != n) return 2;
    fclose(in);
    blockDim = {threads, 1, 1};
    for (unsigned by = 0; by < row_blocks; ++by)
        for (unsigned bx = 0; bx < col_blocks; ++bx)
            for (unsigned t = 0; t < threads; ++t) {
                blockIdx = {bx, by, 0};
                threadIdx = {t, 0, 0};
                kernel(h.data(), grad.data(), act.data(), partial.data(), rows, cols, rows_per_block, vector);
            }
    FILE *out = fopen(argv[10], "wb");
    if (!out) return 3;
    fwrite(grad.data(), sizeof(T), n, out);
    fwrite(act.data(), sizeof(T), n, out);
    fwrite(partial.data(), sizeof(float), partial.size(), out);
    return fclose(out) == 0 ? 0 : 3;
}

int main(int argc, char **argv) {
    if (argc != 11) return 1;
    if (strcmp(argv[1], "gelu_backward_f32") == 0) return run<float>(gelu_backward_f32, argv);
    if (strcmp(argv[1], "gelu_backward_bf16") == 0) return run<bf16>(gelu_backward_bf16, argv);
    return 1;
}
