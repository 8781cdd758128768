// RO point sampling on the CPU: the body of ro_sample_impl.h over the sub-grid in raster order.
#include <cstddef>
#include <cstdint>
#include <vector>

#include "common/api.h"
#include "ro/ro_sample_impl.h"

namespace pf {

std::vector<float> ro_sample_points_cpu(const float* depth, int height, int width, int stride, int v0, float fx,
                                        float fy, float cx, float cy, float depth_min, float depth_max) {
    std::vector<float> out;
    if (stride < 1 || v0 < 1) return out;
    out.reserve((size_t)3 * ((height / stride) + 1) * ((width / stride) + 1));
    for (int v = v0; v < height - 1; v += stride) {
        for (int u = v0; u < width - 1; u += stride) {
            if (!ro_pixel_usable(depth, width, v, u, depth_min, depth_max)) continue;
            float p[3];
            ro_backproject(depth, width, v, u, fx, fy, cx, cy, p);
            out.insert(out.end(), p, p + 3);
        }
    }
    return out;
}

}  // namespace pf
