// Dense point-to-TSDF Gauss-Newton terms (pose refinement after RO), written once for CPU and CUDA.
//
// For a camera-frame point p at pose T = [R | t] (T_world_cam) the residual is the trilinearly interpolated
// signed distance r = trunc * D(R p + t) in metres; voxel centres sit at origin + (i + 0.5) vs. A point counts
// only if all 8 interpolation corners lie inside the volume and are observed inside the truncation band
// (|tsdf| < 1: the "unobserved / out of band" sentinel 1.0 or a clamped free-space value on any corner rejects
// it). With the right perturbation T exp(xi), xi = (rho, omega) in the camera frame, the Jacobian is
// J = [n, p x n] with n = R^T grad(r). The robust loss is Huber with threshold delta (metres): weight
// w = 1 for |r| <= delta, delta / |r| beyond; cost 0.5 r^2, resp. delta (|r| - delta / 2).
// Accumulated: H = sum w J J^T (21 upper-triangle terms, row-major), g = sum w J r, cost, count.
// Float32 operation order of the scalar path is mirrored by profusion_live/ops/_reference.py.
#pragma once
#include "common/common.h"

namespace pf {

constexpr int kRefineAcc = 29;  // 21 H terms, 6 g terms, cost, count

struct RefineParams {
    float G[12];  // grid map rows: g = G [p; 1] = (R p + t - origin) / vs - 0.5 (computed in double)
    float R[9];   // rotation of T_world_cam (row-major)
    int dim[3];
    int nb[3];
    float grad_scale;  // trunc / vs: tsdf units per voxel -> metres per metre
    float trunc;
    float huber;
    const int32_t* table = nullptr;  // sparse volume: brick -> pool slot (common.h); nullptr: dense
};

// Residual and Jacobian of one point; false if it is rejected (outside, or a corner not observed).
PF_HD PF_INLINE bool refine_point(const RefineParams& p, const uint16_t* tsdf, float x, float y, float z, float* r,
                                  float* J) {
    const float gx = ((p.G[0] * x + p.G[1] * y) + p.G[2] * z) + p.G[3];
    const float gy = ((p.G[4] * x + p.G[5] * y) + p.G[6] * z) + p.G[7];
    const float gz = ((p.G[8] * x + p.G[9] * y) + p.G[10] * z) + p.G[11];
    const float fx0 = floorf(gx), fy0 = floorf(gy), fz0 = floorf(gz);
    // 0 <= i0 and i0 + 1 < dim (NaN fails)
    if (!(fx0 >= 0.f && fx0 < (float)(p.dim[0] - 1) && fy0 >= 0.f && fy0 < (float)(p.dim[1] - 1) && fz0 >= 0.f &&
          fz0 < (float)(p.dim[2] - 1)))
        return false;
    const int i = (int)fx0, j = (int)fy0, k = (int)fz0;
    const float u = gx - fx0, v = gy - fy0, w = gz - fz0;
    float c[8];  // c[(dx << 2) | (dy << 1) | dz]
    for (int q = 0; q < 8; ++q) {
        const float val = half_to_float(tsdf[pool_voxel_index(i + (q >> 2), j + ((q >> 1) & 1), k + (q & 1),
                                                              p.nb[1], p.nb[2], p.table)]);
        if (!(fabsf(val) < 1.f)) return false;
        c[q] = val;
    }
    // along x
    const float x00 = c[0] + u * (c[4] - c[0]);  // (y0, z0)
    const float x01 = c[1] + u * (c[5] - c[1]);  // (y0, z1)
    const float x10 = c[2] + u * (c[6] - c[2]);  // (y1, z0)
    const float x11 = c[3] + u * (c[7] - c[3]);  // (y1, z1)
    const float d00 = c[4] - c[0], d01 = c[5] - c[1], d10 = c[6] - c[2], d11 = c[7] - c[3];
    // along y
    const float xy0 = x00 + v * (x10 - x00);
    const float xy1 = x01 + v * (x11 - x01);
    const float dxy0 = d00 + v * (d10 - d00);
    const float dxy1 = d01 + v * (d11 - d01);
    const float ey0 = x10 - x00, ey1 = x11 - x01;
    // along z
    const float val = xy0 + w * (xy1 - xy0);
    const float dvx = dxy0 + w * (dxy1 - dxy0);
    const float dvy = ey0 + w * (ey1 - ey0);
    const float dvz = xy1 - xy0;
    *r = p.trunc * val;
    const float nwx = p.grad_scale * dvx, nwy = p.grad_scale * dvy, nwz = p.grad_scale * dvz;
    // n = R^T n_w (world gradient -> camera frame)
    const float nx = (p.R[0] * nwx + p.R[3] * nwy) + p.R[6] * nwz;
    const float ny = (p.R[1] * nwx + p.R[4] * nwy) + p.R[7] * nwz;
    const float nz = (p.R[2] * nwx + p.R[5] * nwy) + p.R[8] * nwz;
    J[0] = nx;
    J[1] = ny;
    J[2] = nz;
    J[3] = y * nz - z * ny;
    J[4] = z * nx - x * nz;
    J[5] = x * ny - y * nx;
    return true;
}

// Huber weight and cost of residual r.
PF_HD PF_INLINE void refine_huber(float r, float delta, float* weight, float* cost) {
    const float a = fabsf(r);
    if (a <= delta) {
        *weight = 1.f;
        *cost = 0.5f * r * r;
    } else {
        *weight = delta / a;
        *cost = delta * (a - 0.5f * delta);
    }
}

// Adds one point's terms to acc[kRefineAcc] (T = float per tile or double).
template <class T>
PF_HD PF_INLINE void refine_accumulate_point(const RefineParams& p, const uint16_t* tsdf, float x, float y, float z,
                                             T* acc) {
    float r, J[6], w, cost;
    if (!refine_point(p, tsdf, x, y, z, &r, J)) return;
    refine_huber(r, p.huber, &w, &cost);
    int q = 0;
    for (int a = 0; a < 6; ++a) {
        const float wj = w * J[a];
        for (int b = a; b < 6; ++b) acc[q++] += (T)(wj * J[b]);
        acc[21 + a] += (T)(wj * r);
    }
    acc[27] += (T)cost;
    acc[28] += (T)1;
}

}  // namespace pf
