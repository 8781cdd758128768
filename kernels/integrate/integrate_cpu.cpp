// Block-sparse TSDF integration on the CPU: mark the bricks crossed by the truncation band of every
// mark_stride-th pixel in a byte map, collect them in ascending order, update their voxels in parallel.
// Sparse volumes (a.table): the caller marks first (integrate_mark_cpu), allocates pool slots for the new
// bricks, then passes them back in a.bricks; the voxels of brick b live at table[b] * 512 (slot 0, the
// permanent empty brick, is never written). With an RO cache (a.cache) each updated brick inside its box is
// copied there in the same loop.
#include <immintrin.h>
#include <omp.h>

#include <cstdlib>
#include <cstring>

#include <cmath>
#include <vector>

#include "common/api.h"
#include "integrate/integrate_impl.h"

namespace pf {


namespace {

// AVX-512 update of one brick: 16 voxels (two z-rows) per step. Same float32 operations and order as
// integrate_voxel (mul/add kept separate: fp-contract off, no FMA), so results match the scalar path.
__attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,f16c"), optimize("fp-contract=off")))
void integrate_brick_avx512(const IntegrateParams& p, int bx, int by, int bz, int64_t base, uint16_t* tsdf,
                            uint8_t* weight, uint8_t* rgb) {
    const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512 half = _mm512_set1_ps(0.5f), one = _mm512_set1_ps(1.f), zero = _mm512_setzero_ps();
    const __m512 vs = _mm512_set1_ps(p.vs);
    const __m512 fx = _mm512_set1_ps(p.fx), fy = _mm512_set1_ps(p.fy), cx = _mm512_set1_ps(p.cx),
                 cy = _mm512_set1_ps(p.cy);
    const __m512 Wf = _mm512_set1_ps((float)p.width), Hf = _mm512_set1_ps((float)p.height);
    const __m512 dmax = _mm512_set1_ps(p.depth_max), tr = _mm512_set1_ps(p.trunc), ntr = _mm512_set1_ps(-p.trunc);
    const __m512i Wi = _mm512_set1_epi32(p.width);
    const __m512i maxw = _mm512_set1_epi32(p.max_weight);
    const __m512i kk = _mm512_add_epi32(_mm512_set1_epi32(bz * 8), _mm512_and_si512(lane, _mm512_set1_epi32(7)));
    const __m512 wz = _mm512_add_ps(_mm512_set1_ps(p.origin[2]),
                                    _mm512_mul_ps(_mm512_add_ps(_mm512_cvtepi32_ps(kk), half), vs));
    __m512 c[12];
    for (int q = 0; q < 12; ++q) c[q] = _mm512_set1_ps(p.cw[q]);
    for (int st = 0; st < 32; ++st) {
        const int i = bx * 8 + (st >> 2);
        const __m512i jj = _mm512_add_epi32(_mm512_set1_epi32(by * 8 + ((st & 3) << 1)), _mm512_srli_epi32(lane, 3));
        const __m512 wx = _mm512_set1_ps(p.origin[0] + ((float)i + 0.5f) * p.vs);
        const __m512 wy = _mm512_add_ps(_mm512_set1_ps(p.origin[1]),
                                        _mm512_mul_ps(_mm512_add_ps(_mm512_cvtepi32_ps(jj), half), vs));
#define PF_ROW(r)                                                                                                \
    _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(c[4 * r], wx), _mm512_mul_ps(c[4 * r + 1], wy)), \
                                _mm512_mul_ps(c[4 * r + 2], wz)),                                                \
                  c[4 * r + 3])
        const __m512 qx = PF_ROW(0), qy = PF_ROW(1), qz = PF_ROW(2);
#undef PF_ROW
        __mmask16 m = _mm512_cmp_ps_mask(qz, zero, _CMP_GT_OQ);
        if (!m) continue;
        const __m512 uf = _mm512_roundscale_ps(
            _mm512_add_ps(_mm512_add_ps(_mm512_div_ps(_mm512_mul_ps(fx, qx), qz), cx), half),
            _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
        const __m512 vf = _mm512_roundscale_ps(
            _mm512_add_ps(_mm512_add_ps(_mm512_div_ps(_mm512_mul_ps(fy, qy), qz), cy), half),
            _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
        m = _mm512_mask_cmp_ps_mask(m, uf, zero, _CMP_GE_OQ);
        m = _mm512_mask_cmp_ps_mask(m, uf, Wf, _CMP_LT_OQ);
        m = _mm512_mask_cmp_ps_mask(m, vf, zero, _CMP_GE_OQ);
        m = _mm512_mask_cmp_ps_mask(m, vf, Hf, _CMP_LT_OQ);
        if (!m) continue;
        const __m512i pix = _mm512_add_epi32(_mm512_mullo_epi32(_mm512_cvttps_epi32(vf), Wi), _mm512_cvttps_epi32(uf));
        const __m512 d = _mm512_mask_i32gather_ps(zero, m, pix, p.depth, 4);
        m = _mm512_mask_cmp_ps_mask(m, d, zero, _CMP_GT_OQ);
        m = _mm512_mask_cmp_ps_mask(m, d, dmax, _CMP_LE_OQ);
        if (!m) continue;
        const __m512 a = _mm512_div_ps(_mm512_sub_ps(uf, cx), fx);
        const __m512 b = _mm512_div_ps(_mm512_sub_ps(vf, cy), fy);
        const __m512 ray = _mm512_sqrt_ps(_mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(a, a), _mm512_mul_ps(b, b)), one));
        const __m512 dist = _mm512_sqrt_ps(
            _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(qx, qx), _mm512_mul_ps(qy, qy)), _mm512_mul_ps(qz, qz)));
        const __m512 sdf = _mm512_sub_ps(d, _mm512_div_ps(dist, ray));
        m = _mm512_mask_cmp_ps_mask(m, sdf, ntr, _CMP_GE_OQ);
        if (!m) continue;
        const int64_t off = base + st * 16;
        const __m512 tnew = _mm512_min_ps(_mm512_div_ps(sdf, tr), one);
        const __m512i wold = _mm512_cvtepu8_epi32(_mm_loadu_si128((const __m128i*)(weight + off)));
        const __m512 wo = _mm512_cvtepi32_ps(wold);
        const __m512 told = _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i*)(tsdf + off)));
        const __m512 tn = _mm512_div_ps(_mm512_add_ps(_mm512_mul_ps(told, wo), tnew), _mm512_add_ps(wo, one));
        _mm256_mask_storeu_epi16(tsdf + off, m, _mm512_cvtps_ph(tn, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
        const __m512i wn = _mm512_min_epi32(_mm512_add_epi32(wold, _mm512_set1_epi32(1)), maxw);
        _mm_mask_storeu_epi8(weight + off, m, _mm512_cvtepi32_epi8(wn));
        if (p.color != nullptr) {
            const __m512 asdf = _mm512_abs_ps(sdf);
            unsigned cm = (unsigned)_mm512_mask_cmp_ps_mask(m, asdf, tr, _CMP_LE_OQ);
            if (!cm) continue;
            alignas(64) float wob[16];
            alignas(64) int32_t pixb[16];
            _mm512_store_ps(wob, wo);
            _mm512_store_si512(pixb, pix);
            while (cm) {
                const int ln = __builtin_ctz(cm);
                cm &= cm - 1;
                const uint8_t* col = p.color + 3 * (int64_t)pixb[ln];
                uint8_t* dst = rgb + 3 * (off + ln);
                const float w0 = wob[ln];
                for (int ch = 0; ch < 3; ++ch)
                    dst[ch] = (uint8_t)floorf(((float)dst[ch] * w0 + (float)col[ch]) / (w0 + 1.f) + 0.5f);
            }
        }
    }
}

// AVX-512 marking of one pixel row (pixels u = 0, st, 2 st, ...; 16 per step): the operations of
// integrate_mark_pixel in the same order (no FMA), so exactly the same bricks are marked.
__attribute__((target("avx512f,avx512bw,avx512vl,avx512dq"), optimize("fp-contract=off")))
void mark_row_avx512(const IntegrateParams& p, int v, int st, uint8_t* mk) {
    const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512 zero = _mm512_setzero_ps(), eighth = _mm512_set1_ps(8.f);
    const __m512 cx = _mm512_set1_ps(p.cx), fx = _mm512_set1_ps(p.fx), dmax = _mm512_set1_ps(p.depth_max);
    const __m512 tr = _mm512_set1_ps(p.trunc), vs = _mm512_set1_ps(p.vs);
    const float y0s = ((float)v - p.cy) / p.fy;
    const __m512 y0 = _mm512_set1_ps(y0s);
    const float steps = (2.f * p.trunc) / (float)(p.n_samples - 1);
    const __m512 step = _mm512_set1_ps(steps);
    __m512 wc[12];
    for (int q = 0; q < 12; ++q) wc[q] = _mm512_set1_ps(p.wc[q]);
    const __m512 o0 = _mm512_set1_ps(p.origin[0]), o1 = _mm512_set1_ps(p.origin[1]), o2 = _mm512_set1_ps(p.origin[2]);
    const __m512 nb0 = _mm512_set1_ps((float)p.nb[0]), nb1 = _mm512_set1_ps((float)p.nb[1]),
                 nb2 = _mm512_set1_ps((float)p.nb[2]);
    const __m512i nb1i = _mm512_set1_epi32(p.nb[1]), nb2i = _mm512_set1_epi32(p.nb[2]);
    const float* row = p.depth + (int64_t)v * p.width;
    alignas(64) int32_t ids[16];
    for (int u0 = 0; u0 < p.width; u0 += 16 * st) {
        const __m512i ui = _mm512_add_epi32(_mm512_set1_epi32(u0), _mm512_mullo_epi32(lane, _mm512_set1_epi32(st)));
        const __mmask16 inrow = _mm512_cmplt_epi32_mask(ui, _mm512_set1_epi32(p.width));
        const __m512 d = _mm512_mask_i32gather_ps(zero, inrow, ui, row, 4);
        // depth_valid: d > 0 && d <= dmax (NaN compares false)
        const __mmask16 valid = _mm512_mask_cmp_ps_mask(_mm512_cmp_ps_mask(d, zero, _CMP_GT_OQ), d, dmax, _CMP_LE_OQ) &
                                inrow;
        if (!valid) continue;
        const __m512 x0 = _mm512_div_ps(_mm512_sub_ps(_mm512_cvtepi32_ps(ui), cx), fx);
        const __m512 zstart = _mm512_sub_ps(d, tr);
        for (int sidx = 0; sidx < p.n_samples; ++sidx) {
            const __m512 z = _mm512_add_ps(zstart, _mm512_mul_ps(_mm512_set1_ps((float)sidx), step));
            const __m512 X = _mm512_mul_ps(x0, z), Y = _mm512_mul_ps(y0, z);
            const __m512 wx = _mm512_add_ps(
                _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(wc[0], X), _mm512_mul_ps(wc[1], Y)), _mm512_mul_ps(wc[2], z)),
                wc[3]);
            const __m512 wy = _mm512_add_ps(
                _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(wc[4], X), _mm512_mul_ps(wc[5], Y)), _mm512_mul_ps(wc[6], z)),
                wc[7]);
            const __m512 wz = _mm512_add_ps(
                _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(wc[8], X), _mm512_mul_ps(wc[9], Y)), _mm512_mul_ps(wc[10], z)),
                wc[11]);
            const __m512 bx = _mm512_floor_ps(_mm512_div_ps(_mm512_div_ps(_mm512_sub_ps(wx, o0), vs), eighth));
            const __m512 by = _mm512_floor_ps(_mm512_div_ps(_mm512_div_ps(_mm512_sub_ps(wy, o1), vs), eighth));
            const __m512 bz = _mm512_floor_ps(_mm512_div_ps(_mm512_div_ps(_mm512_sub_ps(wz, o2), vs), eighth));
            __mmask16 m = valid;
            m = _mm512_mask_cmp_ps_mask(m, bx, zero, _CMP_GE_OQ);
            m = _mm512_mask_cmp_ps_mask(m, bx, nb0, _CMP_LT_OQ);
            m = _mm512_mask_cmp_ps_mask(m, by, zero, _CMP_GE_OQ);
            m = _mm512_mask_cmp_ps_mask(m, by, nb1, _CMP_LT_OQ);
            m = _mm512_mask_cmp_ps_mask(m, bz, zero, _CMP_GE_OQ);
            m = _mm512_mask_cmp_ps_mask(m, bz, nb2, _CMP_LT_OQ);
            if (!m) continue;
            const __m512i id = _mm512_add_epi32(
                _mm512_mullo_epi32(_mm512_add_epi32(_mm512_mullo_epi32(_mm512_cvttps_epi32(bx), nb1i),
                                                    _mm512_cvttps_epi32(by)),
                                   nb2i),
                _mm512_cvttps_epi32(bz));
            const int n = _mm_popcnt_u32((unsigned)m);
            _mm512_mask_compressstoreu_epi32(ids, m, id);
            int32_t last = -1;
            for (int q = 0; q < n; ++q)
                if (ids[q] != last) {  // neighbouring pixels mostly hit the same brick
                    last = ids[q];
                    __atomic_store_n(mk + last, (uint8_t)1, __ATOMIC_RELAXED);
                }
        }
    }
}

}  // namespace

namespace {

IntegrateParams make_params(const IntegrateArgs& a) {
    IntegrateParams p;
    integrate_make_params(a.depth, a.height, a.width, a.color, a.intr, a.cam_world, a.dim, a.geom, a.trunc,
                          a.max_weight, a.depth_max, a.mark_stride, &p);
    p.pix_weight = a.pix_weight;
    p.weight_units = a.weight_units < 1 ? 1 : a.weight_units;
    p.deintegrate = a.deintegrate;
    return p;
}

std::vector<int64_t> mark_bricks(IntegrateParams& p, const IntegrateArgs& a) {
    const int64_t nbricks = (int64_t)p.nb[0] * p.nb[1] * p.nb[2];
    std::vector<uint8_t> marks((size_t)nbricks, 0);
    uint8_t* mk = marks.data();
    const int st = p.mark_stride;
    const int rows = (p.height + st - 1) / st;
    // AVX-512 marking needs 32-bit brick ids and pixel offsets (always true for real frames and volumes).
    const bool simd_mark = cpu_simd_default() >= 2 && nbricks < (int64_t(1) << 31) && p.width < (1 << 24) &&
                           p.n_samples >= 2;
#pragma omp parallel for schedule(dynamic, 8)
    for (int r = 0; r < rows; ++r) {
        const int v = r * st;
        if (simd_mark) {
            mark_row_avx512(p, v, st, mk);
            continue;
        }
        for (int u = 0; u < p.width; u += st)
            integrate_mark_pixel(p, u, v, [mk](int64_t b) { __atomic_store_n(mk + b, (uint8_t)1, __ATOMIC_RELAXED); });
    }
    if (a.carve_stride > 0) {  // free-space carving (scalar; off by default)
        p.carve_stride = a.carve_stride;
        const int cs = a.carve_stride;
        const int crows = (p.height + cs - 1) / cs;
#pragma omp parallel for schedule(dynamic, 4)
        for (int r = 0; r < crows; ++r)
            for (int u = 0; u < p.width; u += cs)
                integrate_mark_free_pixel(p, u, r * cs,
                                          [mk](int64_t b) { __atomic_store_n(mk + b, (uint8_t)1, __ATOMIC_RELAXED); });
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
    return touched;
}

}  // namespace

std::vector<int64_t> integrate_mark_cpu(const IntegrateArgs& a) {
    IntegrateParams p = make_params(a);
    return mark_bricks(p, a);
}

std::vector<int64_t> integrate_cpu(const IntegrateArgs& a) {
    IntegrateParams p = make_params(a);
    const bool ex = p.pix_weight != nullptr || p.deintegrate;  // weighted / de-integration: scalar voxel update
    std::vector<int64_t> touched = a.bricks != nullptr ? std::vector<int64_t>(a.bricks, a.bricks + a.n_bricks)
                                                       : mark_bricks(p, a);
    const int32_t* table = a.table;
    const int64_t M = (int64_t)touched.size();
    const int nbz = p.nb[2], nby = p.nb[1];
    const bool use_simd = cpu_simd_default() >= 2 && a.width * (int64_t)a.height < (int64_t(1) << 31);
    // RO cache (sparse volumes): the box's corner and size in bricks
    const int cb[3] = {a.cache_box[0] / 8, a.cache_box[1] / 8, a.cache_box[2] / 8};
    const int cn[3] = {a.cache_box[3] / 8, a.cache_box[4] / 8, a.cache_box[5] / 8};
#pragma omp parallel for schedule(dynamic, 16)
    for (int64_t q = 0; q < M; ++q) {
        const int64_t br = touched[q];
        const int bz = (int)(br % nbz);
        const int by = (int)((br / nbz) % nby);
        const int bx = (int)(br / ((int64_t)nbz * nby));
        const int64_t slot = brick_slot(br, table);
        if (table != nullptr && slot == 0) continue;  // not allocated: the caller allocates before integrating
        const int64_t base = slot * 512;
        if (ex) {
            for (int l = 0; l < 512; ++l)
                integrate_voxel_ex(p, bx * 8 + (l >> 6), by * 8 + ((l >> 3) & 7), bz * 8 + (l & 7), base + l, a.tsdf,
                                   a.weight, a.rgb);
        } else if (use_simd) {
            integrate_brick_avx512(p, bx, by, bz, base, a.tsdf, a.weight, a.rgb);
        } else {
            for (int l = 0; l < 512; ++l)
                integrate_voxel(p, bx * 8 + (l >> 6), by * 8 + ((l >> 3) & 7), bz * 8 + (l & 7), base + l, a.tsdf,
                                a.weight, a.rgb);
        }
        if (a.cache != nullptr) {  // the brick's new tsdf into the RO cache, while it is in this core's cache
            const unsigned cx = (unsigned)(bx - cb[0]), cy = (unsigned)(by - cb[1]), cz = (unsigned)(bz - cb[2]);
            if (cx < (unsigned)cn[0] && cy < (unsigned)cn[1] && cz < (unsigned)cn[2])
                memcpy(a.cache + (((int64_t)cx * cn[1] + cy) * cn[2] + cz) * 512, a.tsdf + base, 512 * sizeof(uint16_t));
        }
    }
    return touched;
}

}  // namespace pf
