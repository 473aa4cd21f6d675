// SAMPO's fused kernels: elementwise chains torch would run as several kernels, in one pass.
// Compiled at run time by NVRTC (ops/src/torch/kernels.rs), and on the host by
// host_harness.cpp for the tests. bf16 travels as its bits, so NVRTC needs no CUDA header:
// widened to f32 by a shift, narrowed back rounding to nearest, ties to even (as torch's
// conversion does).
typedef unsigned short bf16;

__device__ __forceinline__ float widen(float x) { return x; }
__device__ __forceinline__ float widen(bf16 x) { return __uint_as_float(((unsigned int)x) << 16); }

// v in T: as it is for f32; for bf16 rounded to nearest, ties to even, a NaN kept quiet.
template <typename T> __device__ __forceinline__ T narrow(float v);
template <> __device__ __forceinline__ float narrow<float>(float v) { return v; }
template <> __device__ __forceinline__ bf16 narrow<bf16>(float v) {
    unsigned int u = __float_as_uint(v);
    return (u & 0x7fffffffu) > 0x7f800000u ? (bf16)((u >> 16) | 0x0040u) : (bf16)((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
}

// V adjacent elements, moved as one load or store (16 bytes for 8 bf16 or 4 f32).
template <typename T, int V> struct alignas(sizeof(T) * V) Pack {
    T v[V];
};

// Where a thread of Grid::of's grid works: the first of its V adjacent columns, and its
// block's rows, first to last (exclusive).
struct Span {
    long long col, first, last;
};
template <int V> __device__ __forceinline__ Span span_of(long long rows, long long rows_per_block) {
    long long first = (long long)blockIdx.y * rows_per_block;
    long long last = first + rows_per_block < rows ? first + rows_per_block : rows;
    return {((long long)blockIdx.x * blockDim.x + threadIdx.x) * V, first, last};
}

// The feed-forward layer's backward past fc2, for h = fc1(x) and grad = dL/d gelu(h), both
// [rows, cols] row-major: grad becomes dL/dh = grad * gelu'(h) in place, act gets gelu(h) (for
// fc2's weight gradient), and partial[blockIdx.y][col] the sum of dL/dh over the block's rows
// as stored (fc1's bias gradient, once the partials are summed). Exact, erf GELU, in f32 as
// torch computes it. Each thread takes V adjacent columns, consecutive threads consecutive
// groups, so a warp's loads of a row are one contiguous span (512 bytes at 16 bytes a thread:
// a memory-bound kernel needs wide requests to keep the bus busy). V > 1 needs cols to be a
// multiple of V and the buffers to start on 16 bytes, so that every row's groups stay
// aligned. The four buffers never overlap, which lets the unrolled loop issue a row's loads
// before the previous row's stores.
template <typename T, int V>
__device__ void gelu_backward(const T *__restrict__ h, T *__restrict__ grad, T *__restrict__ act,
                              float *__restrict__ partial, long long rows, long long cols,
                              long long rows_per_block) {
    typedef Pack<T, V> P;
    const Span s = span_of<V>(rows, rows_per_block);
    if (s.col >= cols) return;
    float sum[V];
#pragma unroll
    for (int k = 0; k < V; ++k) sum[k] = 0.0f;
#pragma unroll 4
    for (long long r = s.first; r < s.last; ++r) {
        long long i = r * cols + s.col;
        P x = *reinterpret_cast<const P *>(h + i), g = *reinterpret_cast<const P *>(grad + i), a, d;
#pragma unroll
        for (int k = 0; k < V; ++k) {
            float xk = widen(x.v[k]);
            float cdf = 0.5f * (1.0f + erff(xk * 0.70710678118654752f));
            float pdf = expf(-0.5f * xk * xk) * 0.39894228040143268f;
            a.v[k] = narrow<T>(xk * cdf);
            d.v[k] = narrow<T>(widen(g.v[k]) * (cdf + xk * pdf));
            sum[k] += widen(d.v[k]);
        }
        *reinterpret_cast<P *>(act + i) = a;
        *reinterpret_cast<P *>(grad + i) = d;
    }
#pragma unroll
    for (int k = 0; k < V; ++k) partial[(long long)blockIdx.y * cols + s.col + k] = sum[k];
}

// `vector`: the columns a thread takes, 8 (bf16) or 4 (f32) where cols is a multiple of it
// and the buffers start on 16 bytes, else 1. Grid::of (ops/src/torch/kernels.rs) decides it
// and sizes the grid by it.
extern "C" __global__ void gelu_backward_f32(const float *h, float *grad, float *act, float *partial,
                                             long long rows, long long cols, long long rows_per_block, long long vector) {
    if (vector == 4) gelu_backward<float, 4>(h, grad, act, partial, rows, cols, rows_per_block);
    else gelu_backward<float, 1>(h, grad, act, partial, rows, cols, rows_per_block);
}

extern "C" __global__ void gelu_backward_bf16(const bf16 *h, bf16 *grad, bf16 *act, float *partial,
                                              long long rows, long long cols, long long rows_per_block, long long vector) {
    if (vector == 8) gelu_backward<bf16, 8>(h, grad, act, partial, rows, cols, rows_per_block);
    else gelu_backward<bf16, 1>(h, grad, act, partial, rows, cols, rows_per_block);
}

// The cross-entropy's backward from the logits x [rows, cols] (row-major) and each row's
// log-sum-exp lse, incoming gradient g and target column: grad = g * (exp(x - lse) - 1 at the
// target), in x's kind, computed in f32. One pass over x where going through the f32
// log-probabilities takes three (exponentiate, scale, cast). The grid and the columns a
// thread takes (V) are gelu_backward's; rows_per_block rows a block.
template <typename T, int V>
__device__ void cross_entropy_backward(const T *__restrict__ x, const float *__restrict__ lse, const float *__restrict__ g,
                                       const long long *__restrict__ target, T *__restrict__ grad, long long rows,
                                       long long cols, long long rows_per_block) {
    typedef Pack<T, V> P;
    const Span s = span_of<V>(rows, rows_per_block);
    if (s.col >= cols) return;
#pragma unroll 4
    for (long long r = s.first; r < s.last; ++r) {
        long long i = r * cols + s.col;
        float l = lse[r], scale = g[r];
        long long hit = target[r] - s.col;
        P in = *reinterpret_cast<const P *>(x + i), out;
#pragma unroll
        for (int k = 0; k < V; ++k) {
            float p = expf(widen(in.v[k]) - l);
            out.v[k] = narrow<T>(scale * (k == hit ? p - 1.0f : p));
        }
        *reinterpret_cast<P *>(grad + i) = out;
    }
}

extern "C" __global__ void cross_entropy_backward_f32(const float *x, const float *lse, const float *g, const long long *target,
                                                      float *grad, long long rows, long long cols, long long rows_per_block,
                                                      long long vector) {
    if (vector == 4) cross_entropy_backward<float, 4>(x, lse, g, target, grad, rows, cols, rows_per_block);
    else cross_entropy_backward<float, 1>(x, lse, g, target, grad, rows, cols, rows_per_block);
}

extern "C" __global__ void cross_entropy_backward_bf16(const bf16 *x, const float *lse, const float *g, const long long *target,
                                                       bf16 *grad, long long rows, long long cols, long long rows_per_block,
                                                       long long vector) {
    if (vector == 8) cross_entropy_backward<bf16, 8>(x, lse, g, target, grad, rows, cols, rows_per_block);
    else cross_entropy_backward<bf16, 1>(x, lse, g, target, grad, rows, cols, rows_per_block);
}
