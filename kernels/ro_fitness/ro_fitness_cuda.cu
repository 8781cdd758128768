// RO fitness on CUDA: the same kernel body as the CPU build (ro_fitness_impl.h), raw pointers only,
// no torch headers (compiles with nvcc in ~1.5 s; the torch binding would live in a .cpp).
// Launch layout: blockIdx.y = particle, blockIdx.x * blockDim.x + threadIdx.x = point; each block
// reduces its partial sum/count in shared memory and adds it with one atomic per block.
// Not built by setup.py on CPU-only torch; compile-checked by tests/test_cuda_sources.py.
#include <cuda_runtime.h>

#include "common/api.h"
#include "ro_fitness/ro_fitness_impl.h"

namespace pf {

constexpr int kMapFloatsCuda = 24;
constexpr int kThreads = 256;

__global__ void ro_maps_kernel(RoFitnessArgs a, float* maps) {
    const int64_t k = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= a.n_particles) return;
    ro_particle_maps(a.particles + 6 * k, a.scale, a.pose, a.ref_cam_world, a.ref_intr, a.geom,
                     maps + kMapFloatsCuda * k);
}

__global__ void ro_fitness_kernel(RoFitnessArgs a, const float* maps, float* sum, int32_t* count) {
    __shared__ float s_sum[kThreads];
    __shared__ int s_cnt[kThreads];
    const int64_t k = blockIdx.y;
    const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    float v = 0.f;
    int n = 0;
    if (i < a.n_points) {
        const float* M = maps + kMapFloatsCuda * k;
        float val;
        if (ro_point_lookup(M, a.points[3 * i], a.points[3 * i + 1], a.points[3 * i + 2], a.tsdf, a.dim[0], a.dim[1],
                            a.dim[2], a.dim[1] / 8, a.dim[2] / 8, (float)a.ref_width, (float)a.ref_height, &val)) {
            v = val;
            n = 1;
        }
    }
    s_sum[threadIdx.x] = v;
    s_cnt[threadIdx.x] = n;
    __syncthreads();
    for (int off = kThreads / 2; off > 0; off >>= 1) {
        if (threadIdx.x < off) {
            s_sum[threadIdx.x] += s_sum[threadIdx.x + off];
            s_cnt[threadIdx.x] += s_cnt[threadIdx.x + off];
        }
        __syncthreads();
    }
    if (threadIdx.x == 0) {
        atomicAdd(sum + k, s_sum[0]);
        atomicAdd(count + k, s_cnt[0]);
    }
}

// All pointers are device pointers; maps is scratch of n_particles * 24 floats; sum/count are zeroed here.
cudaError_t ro_fitness_cuda(const RoFitnessArgs& a, float* maps, float* sum, int32_t* count, cudaStream_t stream) {
    if (a.n_particles == 0) return cudaSuccess;
    cudaMemsetAsync(sum, 0, sizeof(float) * a.n_particles, stream);
    cudaMemsetAsync(count, 0, sizeof(int32_t) * a.n_particles, stream);
    ro_maps_kernel<<<(unsigned)((a.n_particles + kThreads - 1) / kThreads), kThreads, 0, stream>>>(a, maps);
    if (a.n_points == 0) return cudaGetLastError();
    const dim3 grid((unsigned)((a.n_points + kThreads - 1) / kThreads), (unsigned)a.n_particles);
    ro_fitness_kernel<<<grid, kThreads, 0, stream>>>(a, maps, sum, count);
    return cudaGetLastError();
}

}  // namespace pf
