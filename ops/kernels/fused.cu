// SAMPO's fused kernels: elementwise chains torch would run as several kernels, in one pass.
// Compiled at run time by NVRTC (ops/src/torch/kernels.rs), and on the host by
// host_harness.cpp for the tests. bf16 travels as its bits, so NVRTC needs no CUDA header:
// widened to f32 by a shift, narrowed back rounding to nearest, ties to even (as torch's
// conversion does).
typedef unsigned short bf16;

__device__ __forceinline__ float widen(float x) { return x; }
__device__ __forceinline__ float widen(bf16 x) { return __uint_as_float(((unsigned int)x) << 16); }

// Stores v at p in p's type; returns the value stored.
__device__ __forceinline__ float store(float *p, float v) { *p = v; return v; }
__device__ __forceinline__ float store(bf16 *p, float v) {
    unsigned int u = __float_as_uint(v);
    bf16 b = (u & 0x7fffffffu) > 0x7f800000u ? (bf16)((u >> 16) | 0x0040u)
                                             : (bf16)((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
    *p = b;
    return widen(b);
}

// The feed-forward layer's backward past fc2, for h = fc1(x) and grad = dL/d gelu(h), both
// [rows, cols] row-major: grad becomes dL/dh = grad * gelu'(h) in place, act gets gelu(h) (for
// fc2's weight gradient), and partial[blockIdx.y][col] the sum of dL/dh over the block's rows
// as stored (fc1's bias gradient, once the partials are summed). Exact, erf GELU, in f32 as
// torch computes it. One thread a column; consecutive threads read consecutive columns. The
// four buffers never overlap, which lets the unrolled loop issue a row's loads before the
// previous row's stores.
template <typename T>
__device__ void gelu_backward(const T *__restrict__ h, T *__restrict__ grad, T *__restrict__ act,
                              float *__restrict__ partial, long long rows, long long cols,
                              long long rows_per_block) {
    long long col = (long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (col >= cols) return;
    long long first = (long long)blockIdx.y * rows_per_block;
    long long last = first + rows_per_block < rows ? first + rows_per_block : rows;
    float sum = 0.0f;
#pragma unroll 4
    for (long long r = first; r < last; ++r) {
        long long i = r * cols + col;
        float x = widen(h[i]);
        float cdf = 0.5f * (1.0f + erff(x * 0.70710678118654752f));
        float pdf = expf(-0.5f * x * x) * 0.39894228040143268f;
        store(act + i, x * cdf);
        sum += store(grad + i, widen(grad[i]) * (cdf + x * pdf));
    }
    partial[(long long)blockIdx.y * cols + col] = sum;
}

extern "C" __global__ void gelu_backward_f32(const float *h, float *grad, float *act, float *partial,
                                             long long rows, long long cols, long long rows_per_block) {
    gelu_backward(h, grad, act, partial, rows, cols, rows_per_block);
}

extern "C" __global__ void gelu_backward_bf16(const bf16 *h, bf16 *grad, bf16 *act, float *partial,
                                              long long rows, long long cols, long long rows_per_block) {
    gelu_backward(h, grad, act, partial, rows, cols, rows_per_block);
}
