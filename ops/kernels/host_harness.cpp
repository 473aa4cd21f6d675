// fused.cu run on the host, one thread after another, for the tests (ops/src/torch/kernels.rs):
// what the kernels compute, checked against torch's CPU ops without a GPU. Valid because no
// kernel of fused.cu shares memory between its threads or waits on another.
//
//   host_harness KERNEL ROWS COLS ROWS_PER_BLOCK VECTOR COL_BLOCKS ROW_BLOCKS THREADS IN OUT
//
// KERNEL is gelu_backward_f32 or _bf16: IN holds h, then grad (ROWS × COLS elements each);
// OUT gets grad as the kernel left it, act, then partial (ROW_BLOCKS × COLS f32). Or
// cross_entropy_backward_f32 or _bf16: IN holds x (ROWS × COLS), then lse and g (ROWS f32
// each) and target (ROWS int64); OUT gets grad (ROWS × COLS).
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

// The launch's numbers from argv[2..9], in the order the usage line gives them.
struct Launch {
    long long rows, cols, rows_per_block, vector;
    unsigned col_blocks, row_blocks, threads;
    size_t elements() const { return (size_t)(rows * cols); }
};

static Launch launch_of(char **argv) {
    return {atoll(argv[2]), atoll(argv[3]), atoll(argv[4]), atoll(argv[5]), (unsigned)atoi(argv[6]), (unsigned)atoi(argv[7]),
            (unsigned)atoi(argv[8])};
}

// Runs `thread` once for every thread of the launch's grid, one after another.
template <typename F> static void each_thread(const Launch &l, F thread) {
    blockDim = {l.threads, 1, 1};
    for (unsigned by = 0; by < l.row_blocks; ++by)
        for (unsigned bx = 0; bx < l.col_blocks; ++bx)
            for (unsigned t = 0; t < l.threads; ++t) {
                blockIdx = {bx, by, 0};
                threadIdx = {t, 0, 0};
                thread();
            }
}

template <typename T> static bool read(FILE *in, std::vector<T> &v) { return fread(v.data(), sizeof(T), v.size(), in) == v.size(); }
template <typename T> static void write(FILE *out, const std::vector<T> &v) { fwrite(v.data(), sizeof(T), v.size(), out); }

template <typename T>
static int gelu(void (*kernel)(const T *, T *, T *, float *, long long, long long, long long, long long), char **argv) {
    Launch l = launch_of(argv);
    std::vector<T> h(l.elements()), grad(l.elements()), act(l.elements());
    std::vector<float> partial((size_t)l.row_blocks * l.cols);
    FILE *in = fopen(argv[9], "rb");
    if (!in || !read(in, h) || !read(in, grad)) return 2;
    fclose(in);
    each_thread(l, [&] { kernel(h.data(), grad.data(), act.data(), partial.data(), l.rows, l.cols, l.rows_per_block, l.vector); });
    FILE *out = fopen(argv[10], "wb");
    if (!out) return 3;
    write(out, grad);
    write(out, act);
    write(out, partial);
    return fclose(out) == 0 ? 0 : 3;
}

template <typename T>
static int cross_entropy(void (*kernel)(const T *, const float *, const float *, const long long *, T *, long long, long long,
                                        long long, long long),
                         char **argv) {
    Launch l = launch_of(argv);
    std::vector<T> x(l.elements()), grad(l.elements());
    std::vector<float> lse((size_t)l.rows), g((size_t)l.rows);
    std::vector<long long> target((size_t)l.rows);
    FILE *in = fopen(argv[9], "rb");
    if (!in || !read(in, x) || !read(in, lse) || !read(in, g) || !read(in, target)) return 2;
    fclose(in);
    each_thread(l, [&] { kernel(x.data(), lse.data(), g.data(), target.data(), grad.data(), l.rows, l.cols, l.rows_per_block, l.vector); });
    FILE *out = fopen(argv[10], "wb");
    if (!out) return 3;
    write(out, grad);
    return fclose(out) == 0 ? 0 : 3;
}

int main(int argc, char **argv) {
    if (argc != 11) return 1;
    if (strcmp(argv[1], "gelu_backward_f32") == 0) return gelu<float>(gelu_backward_f32, argv);
    if (strcmp(argv[1], "gelu_backward_bf16") == 0) return gelu<bf16>(gelu_backward_bf16, argv);
    if (strcmp(argv[1], "cross_entropy_backward_f32") == 0) return cross_entropy<float>(cross_entropy_backward_f32, argv);
    if (strcmp(argv[1], "cross_entropy_backward_bf16") == 0) return cross_entropy<bf16>(cross_entropy_backward_bf16, argv);
    return 1;
}
