// RO fitness, point sampling and one RO iteration on CUDA: the kernel bodies of ro_fitness_impl.h,
// ro_sample_impl.h and ro_step_impl.h (via ro_cuda.cuh), raw device pointers only, no torch headers
// (compiles with nvcc in seconds; the torch binding is kernels/bindings_cuda.cpp).
#include <cuda_runtime.h>

#include "common/api_cuda.h"
#include "ro/ro_cuda.cuh"

namespace pf {
namespace {

__global__ void __launch_bounds__(kFitThreads) ro_fitness_kernel(RoFitnessArgs a, float* sum, int32_t* count) {
    const int64_t k = blockIdx.x;
    fitness_block(ro_ref_of(a), a.particles + 6 * k, a.scale, a.pose, a.points, a.n_points, sum + k, count + k);
}

__global__ void __launch_bounds__(kBlockThreads) ro_sample_kernel(const float* depth, int height, int width, int stride, int v0, float fx, float fy,
                                 float cx, float cy, float depth_min, float depth_max, float* out, int32_t* n_out) {
    const int n = sample_block(depth, height, width, stride, v0, fx, fy, cx, cy, depth_min, depth_max, out);
    if (threadIdx.x == 0) *n_out = n;
}

// The kernel scores candidates with float32 copies of scale and pose (as ro_step_cpu).
__global__ void to_float_kernel(const double* scale, const double* pose, float* f) {
    const int i = threadIdx.x;
    if (i < 6) f[i] = (float)scale[i];
    if (i < 16) f[6 + i] = (float)pose[i];
}

__global__ void __launch_bounds__(kStepThreads) ro_update_kernel(const float* sums, const int32_t* counts, int64_t K, const float* particles,
                                 const double* scale, const double* pose, int max_advantage, double* out) {
    __shared__ RoStep st;
    update_block(sums, counts, K, particles, scale, pose, max_advantage, &st);
    if (threadIdx.x == 0) ro_step_pack(st, out);
}

}  // namespace

cudaError_t ro_fitness_cuda(const RoFitnessArgs& a, float* sum, int32_t* count, cudaStream_t stream) {
    if (a.n_particles == 0) return cudaSuccess;
    ro_fitness_kernel<<<(unsigned)a.n_particles, kFitThreads, 0, stream>>>(a, sum, count);
    return cudaGetLastError();
}

int64_t ro_sample_capacity(int height, int width, int stride, int v0) {
    if (stride < 1 || v0 < 1) return 0;
    return (int64_t)ro_grid_count(width, stride, v0) * ro_grid_count(height, stride, v0);
}

cudaError_t ro_sample_points_cuda(const float* depth, int height, int width, int stride, int v0, float fx, float fy,
                                  float cx, float cy, float depth_min, float depth_max, float* out, int32_t* n_out,
                                  cudaStream_t stream) {
    ro_sample_kernel<<<1, kBlockThreads, 0, stream>>>(depth, height, width, stride, v0, fx, fy, cx, cy, depth_min,
                                                      depth_max, out, n_out);
    return cudaGetLastError();
}

cudaError_t ro_step_cuda(const RoFitnessArgs& a0, const double* scale, const double* pose, int max_advantage,
                            float* scratch_f, int32_t* scratch_i, double* out, cudaStream_t stream) {
    const int64_t K = a0.n_particles;
    float* sums = scratch_f;
    float* sp = scratch_f + K;  // scale (6) then pose (16), float32
    to_float_kernel<<<1, 32, 0, stream>>>(scale, pose, sp);
    RoFitnessArgs a = a0;
    a.scale = sp;
    a.pose = sp + 6;
    if (K > 0) ro_fitness_kernel<<<(unsigned)K, kFitThreads, 0, stream>>>(a, sums, scratch_i);
    ro_update_kernel<<<1, kStepThreads, 0, stream>>>(sums, scratch_i, K, a.particles, scale, pose, max_advantage,
                                                      out);
    return cudaGetLastError();
}

}  // namespace pf
