// Shared helpers for profusion kernels: host/device macro, portable float<->half conversion,
// small math structs and the bricked volume index. No torch headers (also used by *.cu files).
#pragma once
#include <cstdint>
#include <cstring>
#include <cmath>

#if defined(__CUDACC__)
#define PF_HD __host__ __device__
#define PF_INLINE __forceinline__
#else
#define PF_HD
#define PF_INLINE inline __attribute__((always_inline))
#endif
// The name the kernel bodies (*_impl.h) use: __host__ __device__ under nvcc, empty on the CPU.
#define PF_HOST_DEVICE PF_HD

namespace pf {

PF_HD PF_INLINE uint32_t float_bits(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    return u;
}
PF_HD PF_INLINE float bits_float(uint32_t u) {
    float f;
    memcpy(&f, &u, 4);
    return f;
}

// IEEE binary16 -> binary32 (exact, handles subnormals / inf / nan).
PF_HD PF_INLINE float half_to_float(uint16_t h) {
    const uint32_t sign = (uint32_t)(h & 0x8000u) << 16;
    uint32_t e = (h >> 10) & 0x1fu;
    uint32_t m = h & 0x3ffu;
    if (e == 0x1f) return bits_float(sign | 0x7f800000u | (m << 13));
    if (e == 0) {
        if (m == 0) return bits_float(sign);
        uint32_t ef = 113;  // exponent of 2^-14 in float bias
        while (!(m & 0x400u)) { m <<= 1; --ef; }
        return bits_float(sign | (ef << 23) | ((m & 0x3ffu) << 13));
    }
    return bits_float(sign | ((e + 112u) << 23) | (m << 13));
}

// IEEE binary32 -> binary16, round to nearest even (same as torch .half() / vcvtps2ph imm 0).
PF_HD PF_INLINE uint16_t float_to_half(float f) {
    const uint32_t x = float_bits(f);
    const uint32_t sign = (x >> 16) & 0x8000u;
    const uint32_t ax = x & 0x7fffffffu;
    if (ax >= 0x7f800000u) return (uint16_t)(sign | 0x7c00u | (ax > 0x7f800000u ? 0x200u : 0u));
    if (ax >= 0x477ff000u) return (uint16_t)(sign | 0x7c00u);  // >= 65520 rounds to inf
    if (ax < 0x38800000u) {                                       // below 2^-14: subnormal half
        if (ax < 0x33000000u) return (uint16_t)sign;             // <= 2^-25 rounds to zero
        const uint32_t e = ax >> 23;
        const uint32_t m = (ax & 0x7fffffu) | 0x800000u;
        const uint32_t shift = 126u - e;
        uint32_t r = m >> shift;
        const uint32_t rem = m & ((1u << shift) - 1u);
        const uint32_t halfway = 1u << (shift - 1u);
        if (rem > halfway || (rem == halfway && (r & 1u))) ++r;
        return (uint16_t)(sign | r);
    }
    const uint32_t r = ax - 0x38000000u;  // rebias exponent 127 -> 15
    return (uint16_t)(sign | ((r + 0xfffu + ((r >> 13) & 1u)) >> 13));
}

// Row-major 3x4 affine map y = A x + b.
struct Affine34 {
    float m[12];
};

// Volume geometry shared by the kernels. Grid dims are multiples of 8 (8^3 bricks).
struct VolumeGeom {
    int dim[3];
    int nb[3];  // bricks per axis = dim/8
    float origin[3];
    float voxel_size;
};

// Rotation matrix (row-major) of the unit quaternion (x, y, z, w), Hamilton convention, in double.
PF_HD PF_INLINE void quat_to_rot_d(double qx, double qy, double qz, double qw, double* R) {
    R[0] = 1 - 2 * (qy * qy + qz * qz);
    R[1] = 2 * (qx * qy - qz * qw);
    R[2] = 2 * (qx * qz + qy * qw);
    R[3] = 2 * (qx * qy + qz * qw);
    R[4] = 1 - 2 * (qx * qx + qz * qz);
    R[5] = 2 * (qy * qz - qx * qw);
    R[6] = 2 * (qx * qz - qy * qw);
    R[7] = 2 * (qy * qz + qx * qw);
    R[8] = 1 - 2 * (qx * qx + qy * qy);
}

// Bricked linear voxel index: b = (bx*nby + by)*nbz + bz; l = (lx*8 + ly)*8 + lz; idx = b*512 + l.
PF_HD PF_INLINE int64_t brick_voxel_index(int i, int j, int k, int nby, int nbz) {
    const int64_t b = ((int64_t)(i >> 3) * nby + (j >> 3)) * nbz + (k >> 3);
    return b * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7));
}

// Sparse volumes (brick pool): the voxels live in a pool of 8^3 bricks; table[b] (int32, one entry per brick
// b of the grid window) is the pool slot of brick b. Slot 0 is a permanent empty brick (tsdf 1, weight 0,
// rgb 0) that every unallocated brick maps to, so a read needs no branch and unobserved space reads exactly
// as in a dense grid; writes only go to allocated slots (>= 1). table == nullptr: the dense grid (slot = b).
PF_HD PF_INLINE int64_t brick_slot(int64_t b, const int32_t* table) { return table != nullptr ? (int64_t)table[b] : b; }

// brick_voxel_index through the brick table (pool index of voxel (i, j, k) of the window).
PF_HD PF_INLINE int64_t pool_voxel_index(int i, int j, int k, int nby, int nbz, const int32_t* table) {
    const int64_t b = ((int64_t)(i >> 3) * nby + (j >> 3)) * nbz + (k >> 3);
    return brick_slot(b, table) * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7));
}

}  // namespace pf
