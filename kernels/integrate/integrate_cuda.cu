// Block-sparse TSDF integration on CUDA: the same kernel bodies as the CPU build (integrate_impl.h),
// raw pointers only, no torch headers. Pass 1 marks the bricks crossed by each pixel's truncation
// band (byte map), pass 2 updates every voxel of the marked bricks (one thread block per brick,
// 512 threads = its voxels). The caller compacts the byte map into the touched-brick list if needed.
// Not built by setup.py on CPU-only torch; compile-checked by tests/test_cuda_sources.py.
#include <cuda_runtime.h>

#include "integrate/integrate_impl.h"

namespace pf {

__global__ void integrate_mark_kernel(IntegrateParams p, uint8_t* marked) {
    const int s = p.mark_stride;
    const int nu = (p.width + s - 1) / s, nv = (p.height + s - 1) / s;
    const int64_t t = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (t >= (int64_t)nu * nv) return;
    const int u = (int)(t % nu) * s, v = (int)(t / nu) * s;
    integrate_mark_pixel(p, u, v, [&](int64_t b) { marked[b] = 1; });
}

__global__ void integrate_update_kernel(IntegrateParams p, const uint8_t* marked, uint16_t* tsdf, uint8_t* weight,
                                        uint8_t* rgb) {
    const int64_t b = blockIdx.x;
    if (!marked[b]) return;
    const int l = threadIdx.x;  // 0..511
    const int nby = p.nb[1], nbz = p.nb[2];
    const int bx = (int)(b / ((int64_t)nby * nbz)), by = (int)((b / nbz) % nby), bz = (int)(b % nbz);
    const int i = bx * 8 + (l >> 6), j = by * 8 + ((l >> 3) & 7), k = bz * 8 + (l & 7);
    integrate_voxel(p, i, j, k, b * 512 + l, tsdf, weight, rgb);
}

// All pointers in p and the arrays are device pointers; marked has nb[0]*nb[1]*nb[2] bytes.
cudaError_t integrate_cuda(const IntegrateParams& p, uint8_t* marked, uint16_t* tsdf, uint8_t* weight, uint8_t* rgb,
                           cudaStream_t stream) {
    const int64_t n_bricks = (int64_t)p.nb[0] * p.nb[1] * p.nb[2];
    cudaMemsetAsync(marked, 0, (size_t)n_bricks, stream);
    const int s = p.mark_stride;
    const int64_t n_pix = (int64_t)((p.width + s - 1) / s) * ((p.height + s - 1) / s);
    integrate_mark_kernel<<<(unsigned)((n_pix + 255) / 256), 256, 0, stream>>>(p, marked);
    integrate_update_kernel<<<(unsigned)n_bricks, 512, 0, stream>>>(p, marked, tsdf, weight, rgb);
    return cudaGetLastError();
}

}  // namespace pf
