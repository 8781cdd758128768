// Torch-free entry points of the CUDA kernels (raw device pointers, plain structs). Implemented in
// kernels/*/*_cuda.cu, called from kernels/bindings_cuda.cpp after the tensor checks. Every launcher is
// asynchronous on `stream` and returns the first CUDA error (cudaSuccess when all launches were accepted).
#pragma once
#include <cuda_runtime_api.h>

#include <cstdint>

#include "common/api.h"

namespace pf {

constexpr int kRoMaxLevelsCuda = 8;  // RO levels ro_loop_cuda supports (= kRoMaxLevels)

// RO fitness: a's pointers (points, particles, scale, pose, ref_cam_world, ref_intr, tsdf, geom) are device
// pointers. One thread block per particle; sums are reduced in a fixed order (deterministic).
cudaError_t ro_fitness_cuda(const RoFitnessArgs& a, float* sum, int32_t* count, cudaStream_t stream);

// Points of the sub-grid (v0 + i*stride, v0 + j*stride) with valid depth and 4-neighbour depths, in raster
// order: out [capacity, 3] with capacity = ro_sample_capacity(...); the count goes to *n_out (device int32).
int64_t ro_sample_capacity(int height, int width, int stride, int v0);
cudaError_t ro_sample_points_cuda(const float* depth, int height, int width, int stride, int v0, float fx, float fy,
                                  float cx, float cy, float depth_min, float depth_max, float* out, int32_t* n_out,
                                  cudaStream_t stream);

// One RO iteration (fitness + update, as ro_step_cpu): a.scale / a.pose are ignored; scale [6] and pose [16]
// are device float64. scratch_f: K + 22 floats, scratch_i: K int32. out: device float64 [27] laid out as the op's.
cudaError_t ro_step_cuda(const RoFitnessArgs& a, const double* scale, const double* pose, int max_advantage,
                            float* scratch_f, int32_t* scratch_i, double* out, cudaStream_t stream);

// The RO loop after the first sweep (as ro_loop_cpu), entirely on the device: L's pointers (depth, sets, the
// fitness reference camera / volume / geom, pose, delta) are device pointers; out: device float64 [21] laid out
// as the op's. budget_s is measured with the GPU's global timer. The iterations are captured once per
// (volume, particle sets, frame size, schedule) in a CUDA graph and replayed (PROFUSION_CUDA_GRAPH=0: plain
// launches); at most one loop per volume may be in flight at a time (the tracker is sequential).
cudaError_t ro_loop_cuda(const RoLoopArgs& L, double* out, cudaStream_t stream);

// Block-sparse integration (as integrate_cpu): a's pointers are device pointers (color may be nullptr).
// scratch: integrate_scratch_bytes(...) bytes of device memory; touched: n_bricks int64 (ascending brick ids
// are written there); *n_touched (device int64) receives their number.
// Sparse volumes: a.table (device) maps bricks to pool slots; with a.bricks (device, a.n_bricks ids from
// integrate_mark_cuda, allocated by the caller) the marking is skipped and touched / n_touched are not written.
size_t integrate_scratch_bytes(const int* dim);
cudaError_t integrate_cuda(const IntegrateArgs& a, void* scratch, int64_t* touched, int64_t* n_touched,
                           cudaStream_t stream);
// The marking half of integrate_cuda: the touched bricks (ascending) into touched / *n_touched, no voxel update.
cudaError_t integrate_mark_cuda(const IntegrateArgs& a, void* scratch, int64_t* touched, int64_t* n_touched,
                                cudaStream_t stream);

}  // namespace pf
