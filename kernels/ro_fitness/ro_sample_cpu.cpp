// RO point sampling (METHOD.md section 3): the pixels of the sub-grid (v0 + i*stride, v0 + j*stride) whose
// depth and 4-neighbour depths are valid, back-projected to camera-frame points in raster order. Float32
// arithmetic in the order of the numpy oracle (FramePoints.sample_numpy in profusion_live/tracking/ro.py):
// x = (u - cx) / fx * z, y = (v - cy) / fy * z.
#include <cstddef>
#include <cstdint>
#include <vector>

#include "common/api.h"

namespace pf {

std::vector<float> ro_sample_points_cpu(const float* depth, int height, int width, int stride, int v0, float fx,
                                        float fy, float cx, float cy, float depth_min, float depth_max) {
    std::vector<float> out;
    if (stride < 1 || v0 < 1) return out;
    out.reserve((size_t)3 * ((height / stride) + 1) * ((width / stride) + 1));
    auto ok = [&](int v, int u) {
        const float d = depth[(int64_t)v * width + u];
        return d > depth_min && d <= depth_max;  // NaN compares false
    };
    for (int v = v0; v < height - 1; v += stride) {
        for (int u = v0; u < width - 1; u += stride) {
            if (!ok(v, u) || !ok(v - 1, u) || !ok(v + 1, u) || !ok(v, u - 1) || !ok(v, u + 1)) continue;
            const float z = depth[(int64_t)v * width + u];
            out.push_back(((float)u - cx) / fx * z);
            out.push_back(((float)v - cy) / fy * z);
            out.push_back(z);
        }
    }
    return out;
}

}  // namespace pf
