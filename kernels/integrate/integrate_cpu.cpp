// Block-sparse TSDF integration on the CPU: mark the bricks crossed by the truncation band of every
// mark_stride-th pixel in a byte map, collect them in ascending order, update their voxels in parallel.
#include <omp.h>

#include <cmath>
#include <vector>

#include "common/api.h"
#include "integrate/integrate_impl.h"

namespace pf {

std::vector<int64_t> integrate_cpu(const IntegrateArgs& a) {
    IntegrateParams p;
    p.depth = a.depth;
    p.height = a.height;
    p.width = a.width;
    p.color = a.color;
    p.fx = a.intr[0];
    p.fy = a.intr[1];
    p.cx = a.intr[2];
    p.cy = a.intr[3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c) p.cw[r * 4 + c] = a.cam_world[r * 4 + c];
    // Rigid inverse in double: R^T, -R^T t.
    for (int r = 0; r < 3; ++r) {
        double t = 0.0;
        for (int c = 0; c < 3; ++c) {
            p.wc[r * 4 + c] = a.cam_world[c * 4 + r];
            t -= (double)a.cam_world[c * 4 + r] * (double)a.cam_world[c * 4 + 3];
        }
        p.wc[r * 4 + 3] = (float)t;
    }
    for (int i = 0; i < 3; ++i) {
        p.origin[i] = a.geom[i];
        p.dim[i] = a.dim[i];
        p.nb[i] = a.dim[i] / 8;
    }
    p.vs = a.geom[3];
    p.trunc = a.trunc;
    p.max_weight = a.max_weight;
    p.depth_max = a.depth_max;
    p.mark_stride = a.mark_stride;
    p.n_samples = (int)std::ceil(2.0 * (double)a.trunc / (4.0 * (double)p.vs)) + 1;

    const int64_t nbricks = (int64_t)p.nb[0] * p.nb[1] * p.nb[2];
    std::vector<uint8_t> marks((size_t)nbricks, 0);
    uint8_t* mk = marks.data();
    const int st = p.mark_stride;
    const int rows = (p.height + st - 1) / st;
#pragma omp parallel for schedule(static)
    for (int r = 0; r < rows; ++r) {
        const int v = r * st;
        for (int u = 0; u < p.width; u += st)
            integrate_mark_pixel(p, u, v, [mk](int64_t b) { __atomic_store_n(mk + b, (uint8_t)1, __ATOMIC_RELAXED); });
    }
    std::vector<int64_t> touched;
    touched.reserve(4096);
    // Scan 8 bytes at a time; marked bricks are sparse.
    int64_t b = 0;
    for (; b + 8 <= nbricks; b += 8) {
        uint64_t w;
        memcpy(&w, mk + b, 8);
        if (!w) continue;
        for (int q = 0; q < 8; ++q)
            if (mk[b + q]) touched.push_back(b + q);
    }
    for (; b < nbricks; ++b)
        if (mk[b]) touched.push_back(b);

    const int64_t M = (int64_t)touched.size();
    const int nbz = p.nb[2], nby = p.nb[1];
#pragma omp parallel for schedule(dynamic, 16)
    for (int64_t q = 0; q < M; ++q) {
        const int64_t br = touched[q];
        const int bz = (int)(br % nbz);
        const int by = (int)((br / nbz) % nby);
        const int bx = (int)(br / ((int64_t)nbz * nby));
        const int64_t base = br * 512;
        for (int l = 0; l < 512; ++l)
            integrate_voxel(p, bx * 8 + (l >> 6), by * 8 + ((l >> 3) & 7), bz * 8 + (l & 7), base + l, a.tsdf,
                            a.weight, a.rgb);
    }
    return touched;
}

}  // namespace pf
