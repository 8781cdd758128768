// RO fitness kernel body, written once for CPU (scalar reference path of ro_fitness_cpu.cpp) and CUDA.
// Per candidate k two 3x4 affine maps of the camera-frame point p are precomputed:
//   G_k: grid coordinates g = (R' p + t' - origin) / vs      (nearest voxel = floor(g))
//   P_k: projective coordinates of the reference camera, rows (fx*c_x + cx*c_z, fy*c_y + cy*c_z, c_z)
//        with c = R_ref (R' p + t') + t_ref, so the frustum test is linear: z > 0, 0 <= u' < W z, 0 <= v' < H z.
#pragma once
#include "common/common.h"

namespace pf {

// Maps of one particle, computed in double and rounded to float. out[0..11] = G, out[12..23] = P.
PF_HD inline void ro_particle_maps(const float* particle, const float* scale, const float* pose,
                                   const float* ref_cw, const float* intr, const float* geom, float* out) {
    const double dt0 = (double)particle[0] * scale[0], dt1 = (double)particle[1] * scale[1],
                 dt2 = (double)particle[2] * scale[2];
    double qx = (double)particle[3] * scale[3], qy = (double)particle[4] * scale[4],
           qz = (double)particle[5] * scale[5];
    const double n2 = qx * qx + qy * qy + qz * qz;
    double qw;
    if (n2 > 1.0) {
        const double inv = 1.0 / sqrt(n2);
        qx *= inv; qy *= inv; qz *= inv;
        qw = 0.0;
    } else {
        qw = sqrt(1.0 - n2);
    }
    double dR[9];
    quat_to_rot_d(qx, qy, qz, qw, dR);
    double R[9], t[3];
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c)
            R[r * 3 + c] = dR[r * 3 + 0] * pose[0 * 4 + c] + dR[r * 3 + 1] * pose[1 * 4 + c] +
                           dR[r * 3 + 2] * pose[2 * 4 + c];
    }
    t[0] = pose[3] + dt0;
    t[1] = pose[7] + dt1;
    t[2] = pose[11] + dt2;
    const double inv_vs = 1.0 / (double)geom[3];
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) out[r * 4 + c] = (float)(R[r * 3 + c] * inv_vs);
        out[r * 4 + 3] = (float)((t[r] - (double)geom[r]) * inv_vs);
    }
    // C = R_ref [R' | t'] + [0 | t_ref]
    double C[12];
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c)
            C[r * 4 + c] = ref_cw[r * 4 + 0] * R[0 * 3 + c] + ref_cw[r * 4 + 1] * R[1 * 3 + c] +
                           ref_cw[r * 4 + 2] * R[2 * 3 + c];
        C[r * 4 + 3] = ref_cw[r * 4 + 0] * t[0] + ref_cw[r * 4 + 1] * t[1] + ref_cw[r * 4 + 2] * t[2] +
                       ref_cw[r * 4 + 3];
    }
    const double fx = intr[0], fy = intr[1], cx = intr[2], cy = intr[3];
    for (int c = 0; c < 4; ++c) {
        out[12 + 0 * 4 + c] = (float)(fx * C[0 * 4 + c] + cx * C[2 * 4 + c]);
        out[12 + 1 * 4 + c] = (float)(fy * C[1 * 4 + c] + cy * C[2 * 4 + c]);
        out[12 + 2 * 4 + c] = (float)C[2 * 4 + c];
    }
}

// Grid part of one lookup (the point is known to be inside the reference frustum): true and |tsdf| in *val if
// its nearest voxel is inside the volume (grid window). table: brick table of a sparse volume (nullptr: dense).
PF_HD PF_INLINE bool ro_grid_lookup(const float* M, float x, float y, float z, const uint16_t* tsdf, int dx, int dy,
                                    int dz, int nby, int nbz, float* val, const int32_t* table = nullptr) {
    const float gx = ((M[0] * x + M[1] * y) + M[2] * z) + M[3];
    const float gy = ((M[4] * x + M[5] * y) + M[6] * z) + M[7];
    const float gz = ((M[8] * x + M[9] * y) + M[10] * z) + M[11];
    if (!(gx >= 0.f) || !(gx < (float)dx) || !(gy >= 0.f) || !(gy < (float)dy) || !(gz >= 0.f) ||
        !(gz < (float)dz))
        return false;
    const int64_t idx = pool_voxel_index((int)gx, (int)gy, (int)gz, nby, nbz, table);
    *val = fabsf(half_to_float(tsdf[idx]));
    return true;
}

// One point against one particle's maps: returns true and |tsdf| in *val if the point is kept.
// Float order: ((m0*x + m1*y) + m2*z) + m3 (no FMA on the scalar CPU build; the reference uses the same).
PF_HD PF_INLINE bool ro_point_lookup(const float* M, float x, float y, float z, const uint16_t* tsdf,
                                     int dx, int dy, int dz, int nby, int nbz, float W, float H, float* val,
                                     const int32_t* table = nullptr) {
    const float pu = ((M[12] * x + M[13] * y) + M[14] * z) + M[15];
    const float pv = ((M[16] * x + M[17] * y) + M[18] * z) + M[19];
    const float pz = ((M[20] * x + M[21] * y) + M[22] * z) + M[23];
    if (!(pz > 0.f) || !(pu >= 0.f) || !(pu < W * pz) || !(pv >= 0.f) || !(pv < H * pz)) return false;
    return ro_grid_lookup(M, x, y, z, tsdf, dx, dy, dz, nby, nbz, val, table);
}

}  // namespace pf
