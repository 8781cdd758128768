// CUDA kernels of the RO ops, built from the shared bodies (ro_fitness_impl.h, ro_sample_impl.h,
// ro_step_impl.h). Torch-free; included by ro_fitness_cuda.cu and ro_loop_cuda.cu (internal linkage, so each
// translation unit keeps its own copy and no relocatable device code is needed).
//
// Layout: fitness = one block per particle (thread 0 computes the particle's maps into shared memory, the
// block walks all points, fixed-order tree reduction: deterministic); sampling = one block of 1024 threads, the update
// step = one block of 256 threads (block-wide scans keep raster / set order, as on the CPU).
#pragma once
#include <cuda_runtime.h>

#include <cstdint>

#include "common/cuda_scan.cuh"
#include "common/api.h"
#include "ro/ro_fitness_impl.h"
#include "ro/ro_sample_impl.h"
#include "ro/ro_step_impl.h"

namespace pf {
namespace {

constexpr int kFitThreads = 256;
constexpr int kBlockThreads = 1024;  // sampling blocks (and the size of the shared scan buffers)
constexpr int kStepThreads = 256;    // update blocks: <= 255 registers per thread without spills

struct RoRef {
    const float* ref_cw;    // [16] T_cam_world of the reference camera
    const float* ref_intr;  // fx fy cx cy
    int ref_w, ref_h;
    const uint16_t* tsdf;
    int dim[3];
    const float* geom;
    const int32_t* table;  // sparse volume: brick -> pool slot (common.h); nullptr: dense
};

__device__ __forceinline__ RoRef ro_ref_of(const RoFitnessArgs& a) {
    RoRef r;
    r.ref_cw = a.ref_cam_world;
    r.ref_intr = a.ref_intr;
    r.ref_w = a.ref_width;
    r.ref_h = a.ref_height;
    r.tsdf = a.tsdf;
    r.dim[0] = a.dim[0];
    r.dim[1] = a.dim[1];
    r.dim[2] = a.dim[2];
    r.geom = a.geom;
    r.table = a.table;
    return r;
}

// Sum and kept count of one particle over n points (AoS [n,3]); whole block, result written by thread 0.
__device__ void fitness_block(const RoRef& r, const float* particle, const float* scale, const float* pose,
                              const float* pts, int64_t n, float* sum_out, int32_t* cnt_out) {
    __shared__ float M[24];
    __shared__ float s_sum[kFitThreads];
    __shared__ int s_cnt[kFitThreads];
    if (threadIdx.x == 0) ro_particle_maps(particle, scale, pose, r.ref_cw, r.ref_intr, r.geom, M);
    __syncthreads();
    const int nby = r.dim[1] / 8, nbz = r.dim[2] / 8;
    const float W = (float)r.ref_w, H = (float)r.ref_h;
    float acc = 0.f;
    int c = 0;
    for (int64_t i = threadIdx.x; i < n; i += blockDim.x) {
        float v;
        if (ro_point_lookup(M, pts[3 * i], pts[3 * i + 1], pts[3 * i + 2], r.tsdf, r.dim[0], r.dim[1], r.dim[2], nby,
                            nbz, W, H, &v, r.table)) {
            acc += v;
            ++c;
        }
    }
    s_sum[threadIdx.x] = acc;
    s_cnt[threadIdx.x] = c;
    __syncthreads();
    for (int off = kFitThreads / 2; off > 0; off >>= 1) {
        if ((int)threadIdx.x < off) {
            s_sum[threadIdx.x] += s_sum[threadIdx.x + off];
            s_cnt[threadIdx.x] += s_cnt[threadIdx.x + off];
        }
        __syncthreads();
    }
    if (threadIdx.x == 0) {
        *sum_out = s_sum[0];
        *cnt_out = s_cnt[0];
    }
}

// Sub-grid sampling by one block: returns the number of points (in every thread).
__device__ int sample_block(const float* depth, int height, int width, int stride, int v0, float fx, float fy,
                            float cx, float cy, float depth_min, float depth_max, float* out) {
    __shared__ int s_scan[kBlockThreads];
    const int nu = stride >= 1 && v0 >= 1 ? ro_grid_count(width, stride, v0) : 0;
    const int nv = stride >= 1 && v0 >= 1 ? ro_grid_count(height, stride, v0) : 0;
    const int64_t total = (int64_t)nu * nv;
    const int64_t chunk = (total + blockDim.x - 1) / blockDim.x;
    const int64_t i0 = (int64_t)threadIdx.x * chunk;
    const int64_t i1 = i0 + chunk < total ? i0 + chunk : total;
    int mine = 0;
    for (int64_t i = i0; i < i1; ++i) {
        const int v = v0 + (int)(i / nu) * stride, u = v0 + (int)(i % nu) * stride;
        mine += ro_pixel_usable(depth, width, v, u, depth_min, depth_max) ? 1 : 0;
    }
    int n_all;
    int o = block_exclusive_scan(mine, s_scan, &n_all);
    for (int64_t i = i0; i < i1; ++i) {
        const int v = v0 + (int)(i / nu) * stride, u = v0 + (int)(i % nu) * stride;
        if (!ro_pixel_usable(depth, width, v, u, depth_min, depth_max)) continue;
        ro_backproject(depth, width, v, u, fx, fy, cx, cy, out + 3 * (int64_t)o);
        ++o;
    }
    return n_all;
}

__device__ __forceinline__ double warp_sum(double v) {
    for (int off = 16; off > 0; off >>= 1) v += __shfl_down_sync(0xffffffffu, v, off);
    return v;
}

// The RO update by one block (as ro_step_cpu after the fitness): advantage set = the first max_advantage
// improving particles in set order (block scan), weighted sums in double. *r (shared memory) is valid in every
// thread on return. Summation order differs from the CPU's sequential sums only in the last bits.
__device__ void update_block(const float* sums, const int32_t* counts, int64_t K, const float* particles,
                             const double* scale, const double* pose, int max_advantage, RoStep* r) {
    __shared__ int s_scan[kBlockThreads];
    __shared__ double s_red[9][kBlockThreads / 32];
    const double f0 = K > 0 ? ro_fit_value(sums[0], counts[0]) : 1.0;
    const double half_c0 = K > 0 ? (double)counts[0] / 2.0 : 0.0;
    const int64_t chunk = (K + blockDim.x - 1) / blockDim.x;
    const int64_t k0 = (int64_t)threadIdx.x * chunk;
    const int64_t k1 = k0 + chunk < K ? k0 + chunk : K;
    int mine = 0;
    for (int64_t k = k0 > 1 ? k0 : 1; k < k1; ++k) {
        const double f = ro_fit_value(sums[k], counts[k]);
        mine += (f < f0 && (double)counts[k] > half_c0) ? 1 : 0;
    }
    int n_all;
    int rank = block_exclusive_scan(mine, s_scan, &n_all);
    double acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};  // wsum, wfit, dt[3], qv[3], qw
    for (int64_t k = k0 > 1 ? k0 : 1; k < k1 && rank < max_advantage; ++k) {
        const double f = ro_fit_value(sums[k], counts[k]);
        if (!(f < f0) || !((double)counts[k] > half_c0)) continue;
        ++rank;
        const double w = f0 - f;
        double dt[3], q[3], qw;
        ro_particle_delta(particles + 6 * k, scale, dt, q, &qw);
        acc[0] += w;
        acc[1] += w * f;
        for (int j = 0; j < 3; ++j) {
            acc[2 + j] += w * dt[j];
            acc[5 + j] += w * q[j];
        }
        acc[8] += w * qw;
    }
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, n_warps = (blockDim.x + 31) >> 5;
    for (int j = 0; j < 9; ++j) {
        const double v = warp_sum(acc[j]);
        if (lane == 0) s_red[j][warp] = v;
    }
    __syncthreads();
    if (threadIdx.x == 0) {
        double tot[9];
        for (int j = 0; j < 9; ++j) {
            tot[j] = 0.0;
            for (int w = 0; w < n_warps; ++w) tot[j] += s_red[j][w];
        }
        RoStep st{};
        for (int i = 0; i < 16; ++i) st.pose[i] = pose[i];
        st.fit = st.fit0 = f0;
        st.count0 = K > 0 ? counts[0] : 0;
        st.n_better = n_all < max_advantage ? n_all : max_advantage;
        if (st.n_better > 0) ro_apply_update(pose, tot[0], tot + 2, tot + 5, tot[8], tot[1], &st);
        *r = st;
    }
    __syncthreads();
}

}  // namespace
}  // namespace pf
