// RO point sampling body (METHOD.md section 3), written once for the CPU (ro_sample_cpu.cpp) and CUDA
// (ro_sample_cuda.cu): the pixels of the sub-grid (v0 + i*stride, v0 + j*stride) whose depth and 4-neighbour
// depths are valid, back-projected in raster order. Float32 order of the numpy oracle
// (FramePoints.sample_numpy in profusion_live/tracking/ro.py): x = (u - cx) / fx * z, y = (v - cy) / fy * z.
#pragma once
#include "common/common.h"

namespace pf {

PF_HOST_DEVICE PF_INLINE bool ro_depth_ok(const float* depth, int width, int v, int u, float depth_min,
                                          float depth_max) {
    const float d = depth[(int64_t)v * width + u];
    return d > depth_min && d <= depth_max;  // NaN compares false
}

// Pixel (u, v) is usable: its depth and its 4 neighbours' are valid (the caller keeps 1 <= u < W-1, 1 <= v < H-1).
PF_HOST_DEVICE PF_INLINE bool ro_pixel_usable(const float* depth, int width, int v, int u, float depth_min,
                                              float depth_max) {
    return ro_depth_ok(depth, width, v, u, depth_min, depth_max) &&
           ro_depth_ok(depth, width, v - 1, u, depth_min, depth_max) &&
           ro_depth_ok(depth, width, v + 1, u, depth_min, depth_max) &&
           ro_depth_ok(depth, width, v, u - 1, depth_min, depth_max) &&
           ro_depth_ok(depth, width, v, u + 1, depth_min, depth_max);
}

// Grid positions v0, v0 + stride, ... below extent - 1 (the last row/column has no lower/right neighbour).
PF_HOST_DEVICE PF_INLINE int ro_grid_count(int extent, int stride, int v0) {
    return v0 <= extent - 2 ? (extent - 2 - v0) / stride + 1 : 0;
}

PF_HOST_DEVICE PF_INLINE void ro_backproject(const float* depth, int width, int v, int u, float fx, float fy, float cx,
                                             float cy, float* out) {
    const float z = depth[(int64_t)v * width + u];
    out[0] = ((float)u - cx) / fx * z;
    out[1] = ((float)v - cy) / fy * z;
    out[2] = z;
}

}  // namespace pf
