// Software depth -> colour registration on CUDA: the kernel bodies of register_impl.h, raw device pointers
// only, no torch headers. Projection (one thread per depth pixel), triangle rasterisation (one thread per
// 2x2 quad; z-buffer by atomicMin on the float bits), coverage, isolated-sample splats, output. The z-buffer
// minimum does not depend on the order, so the result equals the CPU's.
#include <cuda_runtime.h>

#include "register/register_cuda_api.h"
#include "register/register_impl.h"

namespace pf {
namespace {

struct DeviceAtomicMin {
    __device__ void operator()(uint32_t* addr, uint32_t v) const { atomicMin(reinterpret_cast<unsigned int*>(addr), v); }
};

__global__ void __launch_bounds__(256) project_kernel(RegisterParams p, float* pu, float* pv, float* pz) {
    const int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < p.hd * p.wd) register_project(p, i, pu, pv, pz);
}

__global__ void __launch_bounds__(256) zfill_kernel(uint32_t* zbuf, uint8_t* used, int64_t nc, int nd) {
    const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (i < nc) zbuf[i] = kZEmpty;
    if (i < nd) used[i] = 0;
}

__global__ void __launch_bounds__(256) quad_kernel(RegisterParams p, const float* pu, const float* pv, const float* pz,
                                                   uint32_t* zbuf, uint8_t* used) {
    const int q = blockIdx.x * blockDim.x + threadIdx.x;
    const int nq = (p.hd - 1) * (p.wd - 1);
    if (q >= nq) return;
    const int r = q / (p.wd - 1), c = q - r * (p.wd - 1);
    register_quad(p, pu, pv, pz, r, c, zbuf, used, DeviceAtomicMin());  // used[] bytes: racing stores of 1
}

__global__ void __launch_bounds__(256) covered_kernel(const uint32_t* zbuf, uint8_t* covered, int64_t nc) {
    const int64_t o = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (o < nc) covered[o] = zbuf[o] != kZEmpty;
}

__global__ void __launch_bounds__(256) splat_kernel(RegisterParams p, const float* pu, const float* pv, const float* pz,
                                                    const uint8_t* used, const uint8_t* covered, uint32_t* zbuf) {
    const int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < p.hd * p.wd) register_splat(p, pu, pv, pz, used, covered, i, zbuf, DeviceAtomicMin());
}

__global__ void __launch_bounds__(256) output_kernel(const uint32_t* zbuf, float* out, int64_t nc) {
    const int64_t o = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (o < nc) out[o] = zbuf[o] == kZEmpty ? 0.f : bits_float(zbuf[o]);
}

unsigned blocks(int64_t n) { return (unsigned)((n + 255) / 256); }

}  // namespace

size_t register_scratch_bytes(int hd, int wd, int hc, int wc) {
    const size_t nd = (size_t)hd * wd, nc = (size_t)hc * wc;
    return 3 * nd * sizeof(float) + nc * sizeof(uint32_t) + nd + nc + 64;
}

cudaError_t register_depth_cuda(const RegisterParams& p, void* scratch, float* out, cudaStream_t stream) {
    const int nd = p.hd * p.wd;
    const int64_t nc = (int64_t)p.hc * p.wc;
    char* base = static_cast<char*>(scratch);
    float* pu = reinterpret_cast<float*>(base);
    float* pv = pu + nd;
    float* pz = pv + nd;
    uint32_t* zbuf = reinterpret_cast<uint32_t*>(pz + nd);
    uint8_t* used = reinterpret_cast<uint8_t*>(zbuf + nc);
    uint8_t* covered = used + nd;
    const int64_t nmax = nc > nd ? nc : nd;
    if (nd > 0) project_kernel<<<blocks(nd), 256, 0, stream>>>(p, pu, pv, pz);
    if (nmax > 0) zfill_kernel<<<blocks(nmax), 256, 0, stream>>>(zbuf, used, nc, nd);
    if (p.hd > 1 && p.wd > 1)
        quad_kernel<<<blocks((int64_t)(p.hd - 1) * (p.wd - 1)), 256, 0, stream>>>(p, pu, pv, pz, zbuf, used);
    if (nc > 0) covered_kernel<<<blocks(nc), 256, 0, stream>>>(zbuf, covered, nc);
    if (nd > 0) splat_kernel<<<blocks(nd), 256, 0, stream>>>(p, pu, pv, pz, used, covered, zbuf);
    if (nc > 0) output_kernel<<<blocks(nc), 256, 0, stream>>>(zbuf, out, nc);
    return cudaGetLastError();
}

}  // namespace pf
