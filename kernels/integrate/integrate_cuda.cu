// Block-sparse TSDF integration on CUDA: the same kernel bodies as the CPU build (integrate_impl.h), raw
// device pointers only, no torch headers. (1) one thread builds the parameters from the device-resident small
// arguments (integrate_make_params, as the CPU does on the host); (2) marking: one thread per sampled pixel
// walks its truncation band and sets the byte of every brick it crosses; (3) compaction in ascending order
// (per-chunk counts, one-block scan, per-chunk block scans: deterministic, same list as the CPU); (4) update:
// one block per touched brick, 512 threads = its voxels.
#include <cuda_runtime.h>

#include "common/cuda_scan.cuh"
#include "common/api_cuda.h"
#include "integrate/integrate_impl.h"

namespace pf {
namespace {

constexpr int kScanThreads = 1024;
constexpr int kChunk = 4 * kScanThreads;  // bricks per compaction block

struct Scratch {
    IntegrateParams* params;
    uint8_t* marked;    // n_bricks
    int64_t* offsets;   // n_chunks
};

int64_t n_bricks_of(const int* dim) { return (int64_t)(dim[0] / 8) * (dim[1] / 8) * (dim[2] / 8); }
size_t align256(size_t x) { return (x + 255) & ~(size_t)255; }

Scratch scratch_layout(void* mem, const int* dim) {
    const int64_t nb = n_bricks_of(dim);
    char* base = static_cast<char*>(mem);
    Scratch s;
    s.params = reinterpret_cast<IntegrateParams*>(base);
    s.marked = reinterpret_cast<uint8_t*>(base + align256(sizeof(IntegrateParams)));
    s.offsets = reinterpret_cast<int64_t*>(base + align256(sizeof(IntegrateParams)) + align256((size_t)nb));
    return s;
}

__global__ void params_kernel(IntegrateArgs a, IntegrateParams* p) {
    integrate_make_params(a.depth, a.height, a.width, a.color, a.intr, a.cam_world, a.dim, a.geom, a.trunc,
                          a.max_weight, a.depth_max, a.mark_stride, p);
}

__global__ void __launch_bounds__(256) mark_kernel(const IntegrateParams* pp, uint8_t* marked) {
    const IntegrateParams p = *pp;
    const int s = p.mark_stride;
    const int nu = (p.width + s - 1) / s, nv = (p.height + s - 1) / s;
    const int64_t t = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
    if (t >= (int64_t)nu * nv) return;
    const int u = (int)(t % nu) * s, v = (int)(t / nu) * s;
    integrate_mark_pixel(p, u, v, [&](int64_t b) { marked[b] = 1; });
}

// Marked bricks per chunk of kChunk bricks (4 contiguous per thread).
__global__ void __launch_bounds__(kScanThreads) count_kernel(const uint8_t* marked, int64_t n_bricks, int64_t* counts) {
    __shared__ int s[kScanThreads];
    const int64_t b0 = (int64_t)blockIdx.x * kChunk + 4 * threadIdx.x;
    int c = 0;
    for (int q = 0; q < 4; ++q) c += (b0 + q < n_bricks && marked[b0 + q]) ? 1 : 0;
    int total;
    block_exclusive_scan(c, s, &total);
    if (threadIdx.x == 0) counts[blockIdx.x] = total;
}

// In place: chunk counts -> exclusive offsets; the total goes to *n_total. One block, chunks split in ranges.
__global__ void __launch_bounds__(kScanThreads) offsets_kernel(int64_t* counts, int64_t n_chunks, int64_t* n_total) {
    __shared__ long long s[kScanThreads];
    const int64_t per = (n_chunks + blockDim.x - 1) / blockDim.x;
    const int64_t c0 = (int64_t)threadIdx.x * per, c1 = c0 + per < n_chunks ? c0 + per : n_chunks;
    long long mine = 0;
    for (int64_t c = c0; c < c1; ++c) mine += counts[c];
    const int t = threadIdx.x;
    s[t] = mine;
    __syncthreads();
    for (int off = 1; off < (int)blockDim.x; off <<= 1) {
        const long long add = t >= off ? s[t - off] : 0;
        __syncthreads();
        s[t] += add;
        __syncthreads();
    }
    long long run = s[t] - mine;
    if (t == (int)blockDim.x - 1) *n_total = s[t];
    for (int64_t c = c0; c < c1; ++c) {
        const long long n = counts[c];
        counts[c] = run;
        run += n;
    }
}

__global__ void __launch_bounds__(kScanThreads) compact_kernel(const uint8_t* marked, int64_t n_bricks, const int64_t* offsets, int64_t* touched) {
    __shared__ int s[kScanThreads];
    const int64_t b0 = (int64_t)blockIdx.x * kChunk + 4 * threadIdx.x;
    int c = 0;
    for (int q = 0; q < 4; ++q) c += (b0 + q < n_bricks && marked[b0 + q]) ? 1 : 0;
    int total;
    int64_t o = offsets[blockIdx.x] + block_exclusive_scan(c, s, &total);
    for (int q = 0; q < 4; ++q)
        if (b0 + q < n_bricks && marked[b0 + q]) touched[o++] = b0 + q;
}

// One block per touched brick (n_touched: device count, or nullptr: n_fixed). Sparse volumes (table): the
// brick's voxels live at its pool slot; bricks on slot 0 (not allocated) are not written.
__global__ void __launch_bounds__(512) update_kernel(const IntegrateParams* pp, const int64_t* touched, const int64_t* n_touched,
                              int64_t n_fixed, const int32_t* table, uint16_t* tsdf, uint8_t* weight, uint8_t* rgb) {
    if ((int64_t)blockIdx.x >= (n_touched != nullptr ? *n_touched : n_fixed)) return;
    const IntegrateParams& p = *pp;
    const int64_t b = touched[blockIdx.x];
    const int64_t slot = brick_slot(b, table);
    if (table != nullptr && slot == 0) return;
    const int l = threadIdx.x;  // 0..511
    const int nby = p.nb[1], nbz = p.nb[2];
    const int bx = (int)(b / ((int64_t)nby * nbz)), by = (int)((b / nbz) % nby), bz = (int)(b % nbz);
    const int i = bx * 8 + (l >> 6), j = by * 8 + ((l >> 3) & 7), k = bz * 8 + (l & 7);
    integrate_voxel(p, i, j, k, slot * 512 + l, tsdf, weight, rgb);
}

}  // namespace

size_t integrate_scratch_bytes(const int* dim) {
    const int64_t nb = n_bricks_of(dim);
    const int64_t n_chunks = (nb + kChunk - 1) / kChunk;
    return align256(sizeof(IntegrateParams)) + align256((size_t)nb) + align256(sizeof(int64_t) * (size_t)n_chunks);
}

cudaError_t integrate_mark_cuda(const IntegrateArgs& a, void* scratch, int64_t* touched, int64_t* n_touched,
                                cudaStream_t stream) {
    const Scratch s = scratch_layout(scratch, a.dim);
    const int64_t nb = n_bricks_of(a.dim);
    const int64_t n_chunks = (nb + kChunk - 1) / kChunk;
    const int st = a.mark_stride;
    const int64_t n_pix = (int64_t)((a.width + st - 1) / st) * ((a.height + st - 1) / st);
    cudaMemsetAsync(s.marked, 0, (size_t)nb, stream);
    params_kernel<<<1, 1, 0, stream>>>(a, s.params);
    if (n_pix > 0) mark_kernel<<<(unsigned)((n_pix + 255) / 256), 256, 0, stream>>>(s.params, s.marked);
    count_kernel<<<(unsigned)n_chunks, kScanThreads, 0, stream>>>(s.marked, nb, s.offsets);
    offsets_kernel<<<1, kScanThreads, 0, stream>>>(s.offsets, n_chunks, n_touched);
    compact_kernel<<<(unsigned)n_chunks, kScanThreads, 0, stream>>>(s.marked, nb, s.offsets, touched);
    return cudaGetLastError();
}

cudaError_t integrate_cuda(const IntegrateArgs& a, void* scratch, int64_t* touched, int64_t* n_touched,
                           cudaStream_t stream) {
    const Scratch s = scratch_layout(scratch, a.dim);
    if (a.bricks != nullptr) {  // marked (and allocated) by the caller
        params_kernel<<<1, 1, 0, stream>>>(a, s.params);
        if (a.n_bricks > 0)
            update_kernel<<<(unsigned)a.n_bricks, 512, 0, stream>>>(s.params, a.bricks, nullptr, a.n_bricks, a.table,
                                                                    a.tsdf, a.weight, a.rgb);
        return cudaGetLastError();
    }
    const cudaError_t e = integrate_mark_cuda(a, scratch, touched, n_touched, stream);
    if (e != cudaSuccess) return e;
    const int64_t nb = n_bricks_of(a.dim);
    update_kernel<<<(unsigned)nb, 512, 0, stream>>>(s.params, touched, n_touched, 0, a.table, a.tsdf, a.weight,
                                                    a.rgb);
    return cudaGetLastError();
}

}  // namespace pf
