// Dense refinement terms on the CPU (see refine_impl.h): OpenMP over points (from 64k points on), each thread walks tiles of
// kTile points and accumulates the 29 sums (H upper triangle, g, cost, count) in float32 lanes per tile,
// added into a double per thread. SIMD: AVX-512 (16 points per step, 8 dword gathers of f16 bits) and
// AVX2 (8 points per step), chosen at run time; the scalar path is the kernel body of refine_impl.h.
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <vector>

#include "common/api.h"
#include "refine/refine_impl.h"

namespace pf {
namespace {

constexpr int kTile = 256;
constexpr int64_t kParallelMin = 65536;

#define PF_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,fma,f16c")))
#define PF_AVX2 __attribute__((target("avx2,fma,f16c")))

void range_scalar(const RefineParams& p, const float* pts, const uint16_t* tsdf, int64_t i0, int64_t i1,
                  double* acc) {
    for (int64_t t0 = i0; t0 < i1; t0 += kTile) {
        float a[kRefineAcc] = {0};
        const int64_t t1 = t0 + kTile < i1 ? t0 + kTile : i1;
        for (int64_t i = t0; i < t1; ++i) refine_accumulate_point(p, tsdf, pts[3 * i], pts[3 * i + 1], pts[3 * i + 2], a);
        for (int q = 0; q < kRefineAcc; ++q) acc[q] += (double)a[q];
    }
}

// Index pieces of one axis: brick part (i >> 3) * brick_stride, local part (i & 7) << local_shift. The voxel's
// index is (brick << 9) + local, the brick through the brick table for a sparse volume.
PF_AVX512 inline __m512i axisb512(__m512i i, __m512i bs) { return _mm512_mullo_epi32(_mm512_srli_epi32(i, 3), bs); }
PF_AVX512 inline __m512i axisl512(__m512i i, int ls_shift) {
    return _mm512_slli_epi32(_mm512_and_si512(i, _mm512_set1_epi32(7)), ls_shift);
}

PF_AVX512 inline __m512 lerp512(__m512 a, __m512 b, __m512 t) { return _mm512_fmadd_ps(t, _mm512_sub_ps(b, a), a); }

PF_AVX512 void range_avx512(const RefineParams& p, const float* pts, const uint16_t* tsdf, int64_t i0, int64_t i1,
                            double* acc) {
    __m512 G[12], R[9];
    for (int q = 0; q < 12; ++q) G[q] = _mm512_set1_ps(p.G[q]);
    for (int q = 0; q < 9; ++q) R[q] = _mm512_set1_ps(p.R[q]);
    const __m512i lim0 = _mm512_set1_epi32(p.dim[0] - 1), lim1 = _mm512_set1_epi32(p.dim[1] - 1),
                  lim2 = _mm512_set1_epi32(p.dim[2] - 1);
    const __m512i bsx = _mm512_set1_epi32(p.nb[1] * p.nb[2]), bsy = _mm512_set1_epi32(p.nb[2]),
                  bsz = _mm512_set1_epi32(1);
    const __m512i one_i = _mm512_set1_epi32(1);
    const __m512 one = _mm512_set1_ps(1.f), half = _mm512_set1_ps(0.5f);
    const __m512 gs = _mm512_set1_ps(p.grad_scale), tr = _mm512_set1_ps(p.trunc), delta = _mm512_set1_ps(p.huber);
    const __m512 half_delta = _mm512_set1_ps(0.5f * p.huber);
    const __m512i idx3 = _mm512_mullo_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                                            _mm512_set1_epi32(3));
    for (int64_t t0 = i0; t0 < i1; t0 += kTile) {
        const int64_t t1 = t0 + kTile < i1 ? t0 + kTile : i1;
        __m512 A[kRefineAcc];
        for (int q = 0; q < kRefineAcc; ++q) A[q] = _mm512_setzero_ps();
        for (int64_t i = t0; i < t1; i += 16) {
            const int64_t rem = t1 - i;
            __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
            const float* base = pts + 3 * i;
            const __m512 x = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx3, base, 4);
            const __m512 y = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx3, base + 1, 4);
            const __m512 z = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx3, base + 2, 4);
            const __m512 gx = _mm512_fmadd_ps(G[2], z, _mm512_fmadd_ps(G[1], y, _mm512_fmadd_ps(G[0], x, G[3])));
            const __m512 gy = _mm512_fmadd_ps(G[6], z, _mm512_fmadd_ps(G[5], y, _mm512_fmadd_ps(G[4], x, G[7])));
            const __m512 gz = _mm512_fmadd_ps(G[10], z, _mm512_fmadd_ps(G[9], y, _mm512_fmadd_ps(G[8], x, G[11])));
            const __m512 fx0 = _mm512_roundscale_ps(gx, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
            const __m512 fy0 = _mm512_roundscale_ps(gy, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
            const __m512 fz0 = _mm512_roundscale_ps(gz, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
            // NaN / out of int range -> INT_MIN: a huge unsigned value, rejected by the unsigned compare.
            const __m512i ix = _mm512_cvtps_epi32(fx0), iy = _mm512_cvtps_epi32(fy0), iz = _mm512_cvtps_epi32(fz0);
            m = _mm512_mask_cmplt_epu32_mask(m, ix, lim0);
            m = _mm512_mask_cmplt_epu32_mask(m, iy, lim1);
            m = _mm512_mask_cmplt_epu32_mask(m, iz, lim2);
            if (!m) continue;
            const __m512i ix1 = _mm512_add_epi32(ix, one_i), iy1 = _mm512_add_epi32(iy, one_i),
                          iz1 = _mm512_add_epi32(iz, one_i);
            const __m512i bx[2] = {axisb512(ix, bsx), axisb512(ix1, bsx)}, lx[2] = {axisl512(ix, 6), axisl512(ix1, 6)};
            const __m512i by[2] = {axisb512(iy, bsy), axisb512(iy1, bsy)}, ly[2] = {axisl512(iy, 3), axisl512(iy1, 3)};
            const __m512i bz[2] = {axisb512(iz, bsz), axisb512(iz1, bsz)}, lz[2] = {axisl512(iz, 0), axisl512(iz1, 0)};
            __m512 c[8];
            for (int q = 0; q < 8; ++q) {
                const int qx = q >> 2, qy = (q >> 1) & 1, qz = q & 1;
                __m512i b = _mm512_add_epi32(_mm512_add_epi32(bx[qx], by[qy]), bz[qz]);
                if (p.table != nullptr) b = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, b, p.table, 4);
                const __m512i idx =
                    _mm512_add_epi32(_mm512_slli_epi32(b, 9), _mm512_add_epi32(_mm512_add_epi32(lx[qx], ly[qy]), lz[qz]));
                const __m512i raw = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, idx, tsdf, 2);
                c[q] = _mm512_cvtph_ps(_mm512_cvtepi32_epi16(raw));
                m = _mm512_mask_cmp_ps_mask(m, _mm512_abs_ps(c[q]), one, _CMP_LT_OQ);
            }
            if (!m) continue;
            const __m512 u = _mm512_sub_ps(gx, fx0), v = _mm512_sub_ps(gy, fy0), w = _mm512_sub_ps(gz, fz0);
            const __m512 x00 = lerp512(c[0], c[4], u), x01 = lerp512(c[1], c[5], u), x10 = lerp512(c[2], c[6], u),
                         x11 = lerp512(c[3], c[7], u);
            const __m512 d00 = _mm512_sub_ps(c[4], c[0]), d01 = _mm512_sub_ps(c[5], c[1]),
                         d10 = _mm512_sub_ps(c[6], c[2]), d11 = _mm512_sub_ps(c[7], c[3]);
            const __m512 xy0 = lerp512(x00, x10, v), xy1 = lerp512(x01, x11, v);
            const __m512 dxy0 = lerp512(d00, d10, v), dxy1 = lerp512(d01, d11, v);
            const __m512 val = lerp512(xy0, xy1, w);
            const __m512 dvx = lerp512(dxy0, dxy1, w);
            const __m512 dvy = lerp512(_mm512_sub_ps(x10, x00), _mm512_sub_ps(x11, x01), w);
            const __m512 dvz = _mm512_sub_ps(xy1, xy0);
            const __m512 r = _mm512_maskz_mul_ps(m, tr, val);
            const __m512 nwx = _mm512_mul_ps(gs, dvx), nwy = _mm512_mul_ps(gs, dvy), nwz = _mm512_mul_ps(gs, dvz);
            __m512 J[6];
            J[0] = _mm512_maskz_mov_ps(m, _mm512_fmadd_ps(R[6], nwz, _mm512_fmadd_ps(R[3], nwy, _mm512_mul_ps(R[0], nwx))));
            J[1] = _mm512_maskz_mov_ps(m, _mm512_fmadd_ps(R[7], nwz, _mm512_fmadd_ps(R[4], nwy, _mm512_mul_ps(R[1], nwx))));
            J[2] = _mm512_maskz_mov_ps(m, _mm512_fmadd_ps(R[8], nwz, _mm512_fmadd_ps(R[5], nwy, _mm512_mul_ps(R[2], nwx))));
            J[3] = _mm512_fmsub_ps(y, J[2], _mm512_mul_ps(z, J[1]));
            J[4] = _mm512_fmsub_ps(z, J[0], _mm512_mul_ps(x, J[2]));
            J[5] = _mm512_fmsub_ps(x, J[1], _mm512_mul_ps(y, J[0]));
            const __m512 ar = _mm512_abs_ps(r);
            const __mmask16 inl = _mm512_cmp_ps_mask(ar, delta, _CMP_LE_OQ);
            const __m512 wt = _mm512_maskz_mov_ps(
                m, _mm512_mask_blend_ps(inl, _mm512_div_ps(delta, _mm512_max_ps(ar, delta)), one));
            const __m512 cost = _mm512_mask_blend_ps(inl, _mm512_mul_ps(delta, _mm512_sub_ps(ar, half_delta)),
                                                     _mm512_mul_ps(_mm512_mul_ps(half, r), r));
            int q = 0;
            for (int a = 0; a < 6; ++a) {
                const __m512 wj = _mm512_mul_ps(wt, J[a]);
                for (int b = a; b < 6; ++b, ++q) A[q] = _mm512_fmadd_ps(wj, J[b], A[q]);
                A[21 + a] = _mm512_fmadd_ps(wj, r, A[21 + a]);
            }
            A[27] = _mm512_add_ps(A[27], _mm512_maskz_mov_ps(m, cost));
            A[28] = _mm512_add_ps(A[28], _mm512_maskz_mov_ps(m, one));
        }
        for (int q = 0; q < kRefineAcc; ++q) acc[q] += (double)_mm512_reduce_add_ps(A[q]);
    }
}

PF_AVX2 inline __m256i axisb256(__m256i i, __m256i bs) { return _mm256_mullo_epi32(_mm256_srli_epi32(i, 3), bs); }
PF_AVX2 inline __m256i axisl256(__m256i i, int ls_shift) {
    return _mm256_slli_epi32(_mm256_and_si256(i, _mm256_set1_epi32(7)), ls_shift);
}

PF_AVX2 inline __m256 lerp256(__m256 a, __m256 b, __m256 t) { return _mm256_fmadd_ps(t, _mm256_sub_ps(b, a), a); }

PF_AVX2 inline double hsum256(__m256 v) {
    __m128 s4 = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s4 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    s4 = _mm_add_ss(s4, _mm_movehdup_ps(s4));
    return (double)_mm_cvtss_f32(s4);
}

PF_AVX2 void range_avx2(const RefineParams& p, const float* pts, const uint16_t* tsdf, int64_t i0, int64_t i1,
                        double* acc) {
    __m256 G[12], R[9];
    for (int q = 0; q < 12; ++q) G[q] = _mm256_set1_ps(p.G[q]);
    for (int q = 0; q < 9; ++q) R[q] = _mm256_set1_ps(p.R[q]);
    const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.f), half = _mm256_set1_ps(0.5f);
    const __m256 lim0 = _mm256_set1_ps((float)(p.dim[0] - 1)), lim1 = _mm256_set1_ps((float)(p.dim[1] - 1)),
                 lim2 = _mm256_set1_ps((float)(p.dim[2] - 1));
    const __m256i bsx = _mm256_set1_epi32(p.nb[1] * p.nb[2]), bsy = _mm256_set1_epi32(p.nb[2]),
                  bsz = _mm256_set1_epi32(1);
    const __m256i one_i = _mm256_set1_epi32(1);
    const __m256 gs = _mm256_set1_ps(p.grad_scale), tr = _mm256_set1_ps(p.trunc), delta = _mm256_set1_ps(p.huber);
    const __m256 half_delta = _mm256_set1_ps(0.5f * p.huber);
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256i shuf = _mm256_setr_epi8(0, 1, 4, 5, 8, 9, 12, 13, -1, -1, -1, -1, -1, -1, -1, -1, 0, 1, 4, 5, 8, 9,
                                          12, 13, -1, -1, -1, -1, -1, -1, -1, -1);
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256i idx3 = _mm256_mullo_epi32(lane, _mm256_set1_epi32(3));
    for (int64_t t0 = i0; t0 < i1; t0 += kTile) {
        const int64_t t1 = t0 + kTile < i1 ? t0 + kTile : i1;
        __m256 A[kRefineAcc];
        for (int q = 0; q < kRefineAcc; ++q) A[q] = _mm256_setzero_ps();
        for (int64_t i = t0; i < t1; i += 8) {
            const int64_t rem = t1 - i;
            __m256 m = rem >= 8 ? _mm256_castsi256_ps(_mm256_set1_epi32(-1))
                                : _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((int)rem), lane));
            const float* base = pts + 3 * i;
            const __m256 x = _mm256_mask_i32gather_ps(zero, base, idx3, m, 4);
            const __m256 y = _mm256_mask_i32gather_ps(zero, base + 1, idx3, m, 4);
            const __m256 z = _mm256_mask_i32gather_ps(zero, base + 2, idx3, m, 4);
            const __m256 gx = _mm256_fmadd_ps(G[2], z, _mm256_fmadd_ps(G[1], y, _mm256_fmadd_ps(G[0], x, G[3])));
            const __m256 gy = _mm256_fmadd_ps(G[6], z, _mm256_fmadd_ps(G[5], y, _mm256_fmadd_ps(G[4], x, G[7])));
            const __m256 gz = _mm256_fmadd_ps(G[10], z, _mm256_fmadd_ps(G[9], y, _mm256_fmadd_ps(G[8], x, G[11])));
            const __m256 fx0 = _mm256_floor_ps(gx), fy0 = _mm256_floor_ps(gy), fz0 = _mm256_floor_ps(gz);
            m = _mm256_and_ps(m, _mm256_cmp_ps(fx0, zero, _CMP_GE_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(fx0, lim0, _CMP_LT_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(fy0, zero, _CMP_GE_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(fy0, lim1, _CMP_LT_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(fz0, zero, _CMP_GE_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(fz0, lim2, _CMP_LT_OQ));
            if (!_mm256_movemask_ps(m)) continue;
            // masked-out lanes: any index (never loaded); clamp to 0 so the integer math stays defined
            const __m256i mi = _mm256_castps_si256(m);
            const __m256i ix = _mm256_and_si256(_mm256_cvttps_epi32(fx0), mi);
            const __m256i iy = _mm256_and_si256(_mm256_cvttps_epi32(fy0), mi);
            const __m256i iz = _mm256_and_si256(_mm256_cvttps_epi32(fz0), mi);
            const __m256i ix1 = _mm256_add_epi32(ix, one_i), iy1 = _mm256_add_epi32(iy, one_i),
                          iz1 = _mm256_add_epi32(iz, one_i);
            const __m256i bx[2] = {axisb256(ix, bsx), axisb256(ix1, bsx)}, lx[2] = {axisl256(ix, 6), axisl256(ix1, 6)};
            const __m256i by[2] = {axisb256(iy, bsy), axisb256(iy1, bsy)}, ly[2] = {axisl256(iy, 3), axisl256(iy1, 3)};
            const __m256i bz[2] = {axisb256(iz, bsz), axisb256(iz1, bsz)}, lz[2] = {axisl256(iz, 0), axisl256(iz1, 0)};
            __m256 c[8];
            for (int q = 0; q < 8; ++q) {
                const int qx = q >> 2, qy = (q >> 1) & 1, qz = q & 1;
                __m256i b = _mm256_add_epi32(_mm256_add_epi32(bx[qx], by[qy]), bz[qz]);
                if (p.table != nullptr)
                    b = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), p.table, b, _mm256_castps_si256(m), 4);
                const __m256i idx =
                    _mm256_add_epi32(_mm256_slli_epi32(b, 9), _mm256_add_epi32(_mm256_add_epi32(lx[qx], ly[qy]), lz[qz]));
                const __m256i raw = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), (const int*)tsdf, idx,
                                                                _mm256_castps_si256(m), 2);
                const __m256i packed = _mm256_permute4x64_epi64(_mm256_shuffle_epi8(raw, shuf), 0x08);
                c[q] = _mm256_cvtph_ps(_mm256_castsi256_si128(packed));
                m = _mm256_and_ps(m, _mm256_cmp_ps(_mm256_and_ps(c[q], absmask), one, _CMP_LT_OQ));
            }
            if (!_mm256_movemask_ps(m)) continue;
            const __m256 u = _mm256_sub_ps(gx, fx0), v = _mm256_sub_ps(gy, fy0), w = _mm256_sub_ps(gz, fz0);
            const __m256 x00 = lerp256(c[0], c[4], u), x01 = lerp256(c[1], c[5], u), x10 = lerp256(c[2], c[6], u),
                         x11 = lerp256(c[3], c[7], u);
            const __m256 d00 = _mm256_sub_ps(c[4], c[0]), d01 = _mm256_sub_ps(c[5], c[1]),
                         d10 = _mm256_sub_ps(c[6], c[2]), d11 = _mm256_sub_ps(c[7], c[3]);
            const __m256 xy0 = lerp256(x00, x10, v), xy1 = lerp256(x01, x11, v);
            const __m256 dxy0 = lerp256(d00, d10, v), dxy1 = lerp256(d01, d11, v);
            const __m256 val = lerp256(xy0, xy1, w);
            const __m256 dvx = lerp256(dxy0, dxy1, w);
            const __m256 dvy = lerp256(_mm256_sub_ps(x10, x00), _mm256_sub_ps(x11, x01), w);
            const __m256 dvz = _mm256_sub_ps(xy1, xy0);
            const __m256 r = _mm256_and_ps(m, _mm256_mul_ps(tr, val));
            const __m256 nwx = _mm256_mul_ps(gs, dvx), nwy = _mm256_mul_ps(gs, dvy), nwz = _mm256_mul_ps(gs, dvz);
            __m256 J[6];
            J[0] = _mm256_and_ps(m, _mm256_fmadd_ps(R[6], nwz, _mm256_fmadd_ps(R[3], nwy, _mm256_mul_ps(R[0], nwx))));
            J[1] = _mm256_and_ps(m, _mm256_fmadd_ps(R[7], nwz, _mm256_fmadd_ps(R[4], nwy, _mm256_mul_ps(R[1], nwx))));
            J[2] = _mm256_and_ps(m, _mm256_fmadd_ps(R[8], nwz, _mm256_fmadd_ps(R[5], nwy, _mm256_mul_ps(R[2], nwx))));
            J[3] = _mm256_fmsub_ps(y, J[2], _mm256_mul_ps(z, J[1]));
            J[4] = _mm256_fmsub_ps(z, J[0], _mm256_mul_ps(x, J[2]));
            J[5] = _mm256_fmsub_ps(x, J[1], _mm256_mul_ps(y, J[0]));
            const __m256 ar = _mm256_and_ps(r, absmask);
            const __m256 inl = _mm256_cmp_ps(ar, delta, _CMP_LE_OQ);
            const __m256 wt = _mm256_and_ps(m, _mm256_blendv_ps(_mm256_div_ps(delta, _mm256_max_ps(ar, delta)), one, inl));
            const __m256 cost = _mm256_blendv_ps(_mm256_mul_ps(delta, _mm256_sub_ps(ar, half_delta)),
                                                 _mm256_mul_ps(_mm256_mul_ps(half, r), r), inl);
            int q = 0;
            for (int a = 0; a < 6; ++a) {
                const __m256 wj = _mm256_mul_ps(wt, J[a]);
                for (int b = a; b < 6; ++b, ++q) A[q] = _mm256_fmadd_ps(wj, J[b], A[q]);
                A[21 + a] = _mm256_fmadd_ps(wj, r, A[21 + a]);
            }
            A[27] = _mm256_add_ps(A[27], _mm256_and_ps(m, cost));
            A[28] = _mm256_add_ps(A[28], _mm256_and_ps(m, one));
        }
        for (int q = 0; q < kRefineAcc; ++q) acc[q] += hsum256(A[q]);
    }
}

}  // namespace

void refine_accumulate_cpu(const RefineArgs& a, int simd, double* out) {
    if (simd < 0) simd = cpu_simd_default();
    if (simd > cpu_simd_max()) throw std::runtime_error("requested SIMD level not supported by this CPU");
    RefineParams p;
    const double inv_vs = 1.0 / (double)a.geom[3];
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) {
            p.G[r * 4 + c] = (float)(a.pose[r * 4 + c] * inv_vs);
            p.R[r * 3 + c] = (float)a.pose[r * 4 + c];
        }
        p.G[r * 4 + 3] = (float)((a.pose[r * 4 + 3] - (double)a.geom[r]) * inv_vs - 0.5);
        p.dim[r] = a.dim[r];
        p.nb[r] = a.dim[r] / 8;
    }
    p.grad_scale = (float)((double)a.trunc * inv_vs);
    p.trunc = a.trunc;
    p.huber = a.huber;
    p.table = a.table;
    for (int q = 0; q < kRefineAcc; ++q) out[q] = 0.0;
    const int64_t N = a.n_points;
    if (N == 0) return;
    // One call is short (~0.1 ms for 20k points with AVX-512): below kParallelMin points a single thread is
    // faster and, on a loaded machine, far more predictable than waking the OpenMP team for every iteration.
    const int nt = N < kParallelMin ? 1
                                    : (int)std::max<int64_t>(1, std::min<int64_t>(omp_get_max_threads(),
                                                                                  (N + kTile - 1) / kTile));
    std::vector<double> part((size_t)nt * kRefineAcc, 0.0);
#pragma omp parallel num_threads(nt)
    {
        const int t = omp_get_thread_num(), T = omp_get_num_threads();
        // contiguous tile-aligned chunks in raster order (the lookups of neighbouring points share bricks)
        const int64_t tiles = (N + kTile - 1) / kTile;
        const int64_t i0 = std::min(N, tiles * t / T * kTile), i1 = std::min(N, tiles * (t + 1) / T * kTile);
        double* acc = part.data() + (size_t)t * kRefineAcc;
        if (i1 > i0) {
            if (simd == 2)
                range_avx512(p, a.points, a.tsdf, i0, i1, acc);
            else if (simd == 1)
                range_avx2(p, a.points, a.tsdf, i0, i1, acc);
            else
                range_scalar(p, a.points, a.tsdf, i0, i1, acc);
        }
    }
    for (int t = 0; t < nt; ++t)  // fixed order: the same sums for the same thread count
        for (int q = 0; q < kRefineAcc; ++q) out[q] += part[(size_t)t * kRefineAcc + q];
}

}  // namespace pf
