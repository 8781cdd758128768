// TSDF + colour integration kernel bodies (block-sparse over 8^3 bricks), written once for CPU and CUDA.
// Float32 operation order is spelled out and mirrored by profusion_live/ops/_reference.py, so that the
// scalar CPU build (no FMA contraction) reproduces the reference bit for bit up to the half rounding.
#pragma once
#include "common/common.h"

namespace pf {

struct IntegrateParams {
    const float* depth;
    int height, width;
    const uint8_t* color;  // nullptr: no colour update
    float fx, fy, cx, cy;
    float cw[12];   // T_cam_world rows (world -> camera)
    float wc[12];   // T_world_cam rows (camera -> world), rigid inverse computed in double
    float origin[3];
    float vs;
    int dim[3];
    int nb[3];
    float trunc;
    int max_weight;
    float depth_max;
    int mark_stride;
    int n_samples;  // ceil(2*trunc/(4*vs)) + 1
    int carve_stride = 0;  // > 0: also mark the bricks between the camera and the band (every n-th pixel)
    const float* pix_weight = nullptr;  // [H,W] per-pixel fusion weight in (0, 1]; nullptr: every pixel 1
    int weight_units = 1;    // with pix_weight: weights stored in units of 1/weight_units (cap max_weight * units)
    bool deintegrate = false;  // subtract the frame's contribution instead of adding it
};

// Fills p from the op's arguments (T_cam_world rows cam_world[16], intr fx fy cx cy, geom origin xyz + voxel
// size). The rigid inverse T_world_cam is computed in double. Runs on the host (CPU) or in one device thread
// (CUDA: the small arguments stay on the GPU).
PF_HD inline void integrate_make_params(const float* depth, int height, int width, const uint8_t* color,
                                        const float* intr, const float* cam_world, const int* dim, const float* geom,
                                        float trunc, int max_weight, float depth_max, int mark_stride,
                                        IntegrateParams* p) {
    p->depth = depth;
    p->height = height;
    p->width = width;
    p->color = color;
    p->fx = intr[0];
    p->fy = intr[1];
    p->cx = intr[2];
    p->cy = intr[3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c) p->cw[r * 4 + c] = cam_world[r * 4 + c];
    for (int r = 0; r < 3; ++r) {  // R^T, -R^T t
        double t = 0.0;
        for (int c = 0; c < 3; ++c) {
            p->wc[r * 4 + c] = cam_world[c * 4 + r];
            t -= (double)cam_world[c * 4 + r] * (double)cam_world[c * 4 + 3];
        }
        p->wc[r * 4 + 3] = (float)t;
    }
    for (int i = 0; i < 3; ++i) {
        p->origin[i] = geom[i];
        p->dim[i] = dim[i];
        p->nb[i] = dim[i] / 8;
    }
    p->vs = geom[3];
    p->trunc = trunc;
    p->max_weight = max_weight;
    p->depth_max = depth_max;
    p->mark_stride = mark_stride;
    p->n_samples = (int)ceil(2.0 * (double)trunc / (4.0 * (double)p->vs)) + 1;
}

PF_HD PF_INLINE bool depth_valid(float d, float dmax) { return d > 0.f && d <= dmax; }  // NaN -> false

// Marks the bricks crossed by the truncation band of pixel (u, v). mark(brick) is a callable.
template <class Mark>
PF_HD inline void integrate_mark_pixel(const IntegrateParams& p, int u, int v, Mark mark) {
    const float d = p.depth[(int64_t)v * p.width + u];
    if (!depth_valid(d, p.depth_max)) return;
    const float x0 = ((float)u - p.cx) / p.fx;
    const float y0 = ((float)v - p.cy) / p.fy;
    const float step = (2.f * p.trunc) / (float)(p.n_samples - 1);
    const float zstart = d - p.trunc;
    for (int s = 0; s < p.n_samples; ++s) {
        const float z = zstart + (float)s * step;
        const float X = x0 * z, Y = y0 * z;
        const float wx = ((p.wc[0] * X + p.wc[1] * Y) + p.wc[2] * z) + p.wc[3];
        const float wy = ((p.wc[4] * X + p.wc[5] * Y) + p.wc[6] * z) + p.wc[7];
        const float wz = ((p.wc[8] * X + p.wc[9] * Y) + p.wc[10] * z) + p.wc[11];
        const float bx = floorf(((wx - p.origin[0]) / p.vs) / 8.f);
        const float by = floorf(((wy - p.origin[1]) / p.vs) / 8.f);
        const float bz = floorf(((wz - p.origin[2]) / p.vs) / 8.f);
        if (!(bx >= 0.f && bx < (float)p.nb[0] && by >= 0.f && by < (float)p.nb[1] && bz >= 0.f &&
              bz < (float)p.nb[2]))
            continue;
        mark(((int64_t)bx * p.nb[1] + (int64_t)by) * p.nb[2] + (int64_t)bz);
    }
}

// Free-space carving: marks the bricks crossed by the ray of pixel (u, v) from the camera up to the start of
// its truncation band (depth d - trunc), sampled every 4 voxels of camera depth, clipped to the volume. The
// voxel update then writes those voxels too (sdf > trunc there: tsdf 1, weight + 1), as integrating the
// whole frustum does.
template <class Mark>
PF_HD inline void integrate_mark_free_pixel(const IntegrateParams& p, int u, int v, Mark mark) {
    const float d = p.depth[(int64_t)v * p.width + u];
    if (!depth_valid(d, p.depth_max)) return;
    const float x0 = ((float)u - p.cx) / p.fx;
    const float y0 = ((float)v - p.cy) / p.fy;
    const float o[3] = {p.wc[3], p.wc[7], p.wc[11]};
    const float dir[3] = {(p.wc[0] * x0 + p.wc[1] * y0) + p.wc[2], (p.wc[4] * x0 + p.wc[5] * y0) + p.wc[6],
                          (p.wc[8] * x0 + p.wc[9] * y0) + p.wc[10]};
    float t0 = 0.f, t1 = d - p.trunc;  // ray parameter = camera depth z
    for (int a = 0; a < 3; ++a) {
        const float lo = p.origin[a], hi = p.origin[a] + (float)p.dim[a] * p.vs;
        if (dir[a] == 0.f) {
            if (!(o[a] >= lo && o[a] <= hi)) return;
            continue;
        }
        float ta = (lo - o[a]) / dir[a], tb = (hi - o[a]) / dir[a];
        if (ta > tb) { const float tmp = ta; ta = tb; tb = tmp; }
        t0 = fmaxf(t0, ta);
        t1 = fminf(t1, tb);
    }
    if (!(t0 < t1)) return;
    const float step = 4.f * p.vs;
    int64_t last = -1;
    for (int s = 0;; ++s) {
        const float z = t0 + (float)s * step;
        if (!(z < t1)) break;
        const float X = x0 * z, Y = y0 * z;
        const float wx = ((p.wc[0] * X + p.wc[1] * Y) + p.wc[2] * z) + p.wc[3];
        const float wy = ((p.wc[4] * X + p.wc[5] * Y) + p.wc[6] * z) + p.wc[7];
        const float wz = ((p.wc[8] * X + p.wc[9] * Y) + p.wc[10] * z) + p.wc[11];
        const float bx = floorf(((wx - p.origin[0]) / p.vs) / 8.f);
        const float by = floorf(((wy - p.origin[1]) / p.vs) / 8.f);
        const float bz = floorf(((wz - p.origin[2]) / p.vs) / 8.f);
        if (!(bx >= 0.f && bx < (float)p.nb[0] && by >= 0.f && by < (float)p.nb[1] && bz >= 0.f &&
              bz < (float)p.nb[2]))
            continue;
        const int64_t b = ((int64_t)bx * p.nb[1] + (int64_t)by) * p.nb[2] + (int64_t)bz;
        if (b != last) mark(b);
        last = b;
    }
}

// Updates voxel (i, j, k) stored at linear index idx.
PF_HD inline void integrate_voxel(const IntegrateParams& p, int i, int j, int k, int64_t idx, uint16_t* tsdf,
                                  uint8_t* weight, uint8_t* rgb) {
    const float wx = p.origin[0] + ((float)i + 0.5f) * p.vs;
    const float wy = p.origin[1] + ((float)j + 0.5f) * p.vs;
    const float wz = p.origin[2] + ((float)k + 0.5f) * p.vs;
    const float cx = ((p.cw[0] * wx + p.cw[1] * wy) + p.cw[2] * wz) + p.cw[3];
    const float cy = ((p.cw[4] * wx + p.cw[5] * wy) + p.cw[6] * wz) + p.cw[7];
    const float cz = ((p.cw[8] * wx + p.cw[9] * wy) + p.cw[10] * wz) + p.cw[11];
    if (!(cz > 0.f)) return;
    const float uf = floorf(((p.fx * cx) / cz + p.cx) + 0.5f);
    const float vf = floorf(((p.fy * cy) / cz + p.cy) + 0.5f);
    if (!(uf >= 0.f && uf < (float)p.width && vf >= 0.f && vf < (float)p.height)) return;
    const int u = (int)uf, v = (int)vf;
    const int64_t pix = (int64_t)v * p.width + u;
    const float d = p.depth[pix];
    if (!depth_valid(d, p.depth_max)) return;
    const float a = (uf - p.cx) / p.fx;
    const float b = (vf - p.cy) / p.fy;
    const float ray = sqrtf((a * a + b * b) + 1.f);
    const float dist = sqrtf((cx * cx + cy * cy) + cz * cz);
    const float sdf = d - dist / ray;
    if (!(sdf >= -p.trunc)) return;
    const float tnew = fminf(1.f, sdf / p.trunc);
    const int wold = weight[idx];
    const float wo = (float)wold;
    const float told = half_to_float(tsdf[idx]);
    tsdf[idx] = float_to_half((told * wo + tnew) / (wo + 1.f));
    weight[idx] = (uint8_t)(wold + 1 < p.max_weight ? wold + 1 : p.max_weight);
    if (p.color != nullptr && fabsf(sdf) <= p.trunc) {
        const uint8_t* col = p.color + 3 * pix;
        uint8_t* dst = rgb + 3 * idx;
        for (int ch = 0; ch < 3; ++ch)
            dst[ch] = (uint8_t)floorf(((float)dst[ch] * wo + (float)col[ch]) / (wo + 1.f) + 0.5f);
    }
}

// integrate_voxel with per-pixel weights and/or de-integration (p.pix_weight, p.deintegrate). The weight of a
// pixel is quantised to inc = round(w * weight_units) in [1, weight_units]; the voxel keeps the weighted running
// average t = (t W + inc tnew) / (W + inc), W capped at max_weight * weight_units (max_weight without pix_weight).
// De-integration inverts it: t = (t W - inc tnew) / (W - inc); a voxel whose weight reaches 0 becomes unobserved
// again (tsdf 1, weight 0, rgb 0). Exact up to float16 rounding while no weight hit the cap.
PF_HD inline void integrate_voxel_ex(const IntegrateParams& p, int i, int j, int k, int64_t idx, uint16_t* tsdf,
                                     uint8_t* weight, uint8_t* rgb) {
    const float wx = p.origin[0] + ((float)i + 0.5f) * p.vs;
    const float wy = p.origin[1] + ((float)j + 0.5f) * p.vs;
    const float wz = p.origin[2] + ((float)k + 0.5f) * p.vs;
    const float cx = ((p.cw[0] * wx + p.cw[1] * wy) + p.cw[2] * wz) + p.cw[3];
    const float cy = ((p.cw[4] * wx + p.cw[5] * wy) + p.cw[6] * wz) + p.cw[7];
    const float cz = ((p.cw[8] * wx + p.cw[9] * wy) + p.cw[10] * wz) + p.cw[11];
    if (!(cz > 0.f)) return;
    const float uf = floorf(((p.fx * cx) / cz + p.cx) + 0.5f);
    const float vf = floorf(((p.fy * cy) / cz + p.cy) + 0.5f);
    if (!(uf >= 0.f && uf < (float)p.width && vf >= 0.f && vf < (float)p.height)) return;
    const int u = (int)uf, v = (int)vf;
    const int64_t pix = (int64_t)v * p.width + u;
    const float d = p.depth[pix];
    if (!depth_valid(d, p.depth_max)) return;
    const float a = (uf - p.cx) / p.fx;
    const float b = (vf - p.cy) / p.fy;
    const float ray = sqrtf((a * a + b * b) + 1.f);
    const float dist = sqrtf((cx * cx + cy * cy) + cz * cz);
    const float sdf = d - dist / ray;
    if (!(sdf >= -p.trunc)) return;
    int inc = 1, cap = p.max_weight;
    if (p.pix_weight != nullptr) {
        const float pw = p.pix_weight[pix];
        if (!(pw > 0.f)) return;
        inc = (int)floorf(pw * (float)p.weight_units + 0.5f);
        inc = inc < 1 ? 1 : (inc > p.weight_units ? p.weight_units : inc);
        cap = p.max_weight * p.weight_units;
        cap = cap > 255 ? 255 : cap;
    }
    const float tnew = fminf(1.f, sdf / p.trunc);
    const int wold = weight[idx];
    const float wo = (float)wold, wi = (float)inc;
    const float told = half_to_float(tsdf[idx]);
    const bool col = p.color != nullptr && fabsf(sdf) <= p.trunc;
    const uint8_t* src = col ? p.color + 3 * pix : nullptr;
    uint8_t* dst = rgb + 3 * idx;
    if (!p.deintegrate) {
        tsdf[idx] = float_to_half((told * wo + wi * tnew) / (wo + wi));
        weight[idx] = (uint8_t)(wold + inc < cap ? wold + inc : cap);
        if (col)
            for (int ch = 0; ch < 3; ++ch)
                dst[ch] = (uint8_t)floorf(((float)dst[ch] * wo + wi * (float)src[ch]) / (wo + wi) + 0.5f);
        return;
    }
    if (wold == 0) return;
    const int wn = wold - inc;
    if (wn <= 0) {
        tsdf[idx] = 0x3c00;  // 1.0: unobserved
        weight[idx] = 0;
        dst[0] = dst[1] = dst[2] = 0;
        return;
    }
    const float wnf = (float)wn;
    const float t = (told * wo - wi * tnew) / wnf;
    tsdf[idx] = float_to_half(fminf(1.f, fmaxf(-1.f, t)));
    weight[idx] = (uint8_t)wn;
    if (col)
        for (int ch = 0; ch < 3; ++ch) {
            const float c = floorf(((float)dst[ch] * wo - wi * (float)src[ch]) / wnf + 0.5f);
            dst[ch] = (uint8_t)fminf(255.f, fmaxf(0.f, c));
        }
}

}  // namespace pf
