// Depth -> colour registration (software D2C), kernel bodies written once for host and device.
//
// Every valid depth pixel is back-projected with the depth camera's pinhole intrinsics, moved into the colour
// camera by T_color_depth and projected there. The projected samples form a triangle mesh over the depth
// grid (two triangles per 2x2 quad); each triangle whose depths differ by at most max_rel_jump (relative) is
// rasterised into the colour grid (pixel centres inside, inverse depth interpolated: exact for planes) with a
// z-buffer (the nearest surface wins). Triangles across a depth discontinuity are not drawn, so occluded
// colour pixels stay empty (0) instead of being bridged. Samples in no drawn triangle (isolated points)
// are splatted to their nearest colour pixel where no triangle landed. No torch headers (also for .cu).
#pragma once
#include <cstdint>
#include <cmath>

#include "common/common.h"

namespace pf {

struct RegisterParams {
    const float* depth;  // [hd, wd] metres, pinhole (undistorted), 0 / NaN / inf = invalid
    int hd, wd;
    float dfx, dfy, dcx, dcy;  // depth camera
    float T[12];               // row-major 3x4 colour-from-depth
    float cfx, cfy, ccx, ccy;  // colour camera (pinhole)
    int hc, wc;
    float max_rel_jump;
    int max_extent;  // triangles whose pixel bounding box is larger than this are skipped (grazing / near 0)
};

// z-buffer entries are the float bits of positive depths: for positive floats, integer order = float order.
constexpr uint32_t kZEmpty = 0x7f800000u;  // +inf

PF_HD PF_INLINE void register_project(const RegisterParams& p, int idx, float* pu, float* pv, float* pz) {
    const float d = p.depth[idx];
    if (!(d > 0.f) || !(d < INFINITY)) {
        pz[idx] = 0.f;
        return;
    }
    const int r = idx / p.wd, c = idx - r * p.wd;
    const float x = ((float)c - p.dcx) / p.dfx * d, y = ((float)r - p.dcy) / p.dfy * d;
    const float X = ((p.T[0] * x + p.T[1] * y) + p.T[2] * d) + p.T[3];
    const float Y = ((p.T[4] * x + p.T[5] * y) + p.T[6] * d) + p.T[7];
    const float Z = ((p.T[8] * x + p.T[9] * y) + p.T[10] * d) + p.T[11];
    if (!(Z > 1e-6f)) {
        pz[idx] = 0.f;
        return;
    }
    pu[idx] = p.cfx * X / Z + p.ccx;
    pv[idx] = p.cfy * Y / Z + p.ccy;
    pz[idx] = Z;
}

template <class AtomicMin>
PF_HD PF_INLINE bool register_triangle(const RegisterParams& p, const float* pu, const float* pv, const float* pz,
                                       int i0, int i1, int i2, uint32_t* zbuf, AtomicMin amin) {
    const float z0 = pz[i0], z1 = pz[i1], z2 = pz[i2];
    if (!(z0 > 0.f) || !(z1 > 0.f) || !(z2 > 0.f)) return false;
    // depth jump on the raw depths (same surface?)
    const float d0 = p.depth[i0], d1 = p.depth[i1], d2 = p.depth[i2];
    const float dmin = fminf(d0, fminf(d1, d2)), dmax = fmaxf(d0, fmaxf(d1, d2));
    if (dmax - dmin > p.max_rel_jump * dmin) return false;
    const float u0 = pu[i0], v0 = pv[i0], u1 = pu[i1], v1 = pv[i1], u2 = pu[i2], v2 = pv[i2];
    const float area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0);
    if (!(fabsf(area) > 1e-12f)) return true;  // degenerate (edge-on): part of the surface, nothing to draw
    const float umin = fminf(u0, fminf(u1, u2)), umax = fmaxf(u0, fmaxf(u1, u2));
    const float vmin = fminf(v0, fminf(v1, v2)), vmax = fmaxf(v0, fmaxf(v1, v2));
    if (umax - umin > (float)p.max_extent || vmax - vmin > (float)p.max_extent) return false;
    int x0 = (int)ceilf(umin), x1 = (int)floorf(umax), y0 = (int)ceilf(vmin), y1 = (int)floorf(vmax);
    if (x0 < 0) x0 = 0;
    if (y0 < 0) y0 = 0;
    if (x1 > p.wc - 1) x1 = p.wc - 1;
    if (y1 > p.hc - 1) y1 = p.hc - 1;
    const float inv_area = 1.f / area;
    const float iz0 = 1.f / z0, iz1 = 1.f / z1, iz2 = 1.f / z2;
    const float eps = -1e-5f;
    for (int y = y0; y <= y1; ++y) {
        for (int x = x0; x <= x1; ++x) {
            const float fx = (float)x, fy = (float)y;
            const float w0 = ((u1 - fx) * (v2 - fy) - (u2 - fx) * (v1 - fy)) * inv_area;
            const float w1 = ((u2 - fx) * (v0 - fy) - (u0 - fx) * (v2 - fy)) * inv_area;
            const float w2 = 1.f - w0 - w1;
            if (w0 < eps || w1 < eps || w2 < eps) continue;
            const float iz = (w0 * iz0 + w1 * iz1) + w2 * iz2;
            if (!(iz > 0.f)) continue;
            amin(zbuf + (int64_t)y * p.wc + x, float_bits(1.f / iz));
        }
    }
    return true;
}

// Quad (r, c) .. (r + 1, c + 1): triangles (a, b, c) and (b, d, c). Marks the samples of drawn triangles.
template <class AtomicMin>
PF_HD PF_INLINE void register_quad(const RegisterParams& p, const float* pu, const float* pv, const float* pz,
                                   int r, int c, uint32_t* zbuf, uint8_t* used, AtomicMin amin) {
    const int a = r * p.wd + c, b = a + 1, cc = a + p.wd, d = cc + 1;
    if (register_triangle(p, pu, pv, pz, a, b, cc, zbuf, amin)) used[a] = used[b] = used[cc] = 1;
    if (register_triangle(p, pu, pv, pz, b, d, cc, zbuf, amin)) used[b] = used[d] = used[cc] = 1;
}

// An isolated sample: nearest colour pixel, only where no triangle landed (covered = zbuf after the mesh).
template <class AtomicMin>
PF_HD PF_INLINE void register_splat(const RegisterParams& p, const float* pu, const float* pv, const float* pz,
                                    const uint8_t* used, const uint8_t* covered, int idx, uint32_t* zbuf,
                                    AtomicMin amin) {
    if (used[idx] || !(pz[idx] > 0.f)) return;
    const float uf = floorf(pu[idx] + 0.5f), vf = floorf(pv[idx] + 0.5f);
    if (!(uf >= 0.f && uf < (float)p.wc && vf >= 0.f && vf < (float)p.hc)) return;
    const int64_t o = (int64_t)vf * p.wc + (int64_t)uf;
    if (covered[o]) return;
    amin(zbuf + o, float_bits(pz[idx]));
}

}  // namespace pf
