// RO fitness on the CPU: OpenMP over particles; each thread walks point tiles of kTile points x all of
// its particles (the particles of one point hit one brick neighbourhood, so tiles keep it in cache).
// SIMD: AVX-512 (16 points/step, dword gather of f16 bits) and AVX2 (8 points/step), chosen at run time.
// Accumulation: float32 per (particle, tile), added into a double per particle.
//
// Points are split once per call into "inner" points, whose every candidate position (any particle of the
// set at this search size) lies well inside the reference frustum and the volume, and "edge" points. The
// split is exact: a candidate moves a point by at most 2|qv||p| + |dt| (chord of the rotation plus the
// translation), and a point counts as inner only if that ball, plus a margin far above float rounding,
// is inside all 5 frustum half-spaces and the volume box. Inner points skip every bounds test and are
// always kept (~94 % of the points once the search size has shrunk); edge points get the full test.
// Counts are identical to testing every point; sums differ only by float summation order.
//
// Sparse volumes (a.table != nullptr, see common/common.h): every lookup first gathers the brick's pool slot
// from the brick table (one extra dword gather per 16 lookups), then the voxel; unallocated bricks map to the
// empty slot 0 and read 1.0, exactly as the unobserved voxels of a dense grid.
//
// RO cache (sparse, AVX2 / AVX-512; a.cache, see api.h): on this CPU a 16-lane gather costs the same whatever its mask,
// so the table gather costs ~35 % of an inner lookup. The cache is a dense float16 copy of the pool's TSDF over
// a box around the reference camera's view, kept in step by the volume (fusion/ro_cache.py). A point whose every
// candidate position lies inside that box (same exact bound as the volume box) is "cached"; a group of 16 points
// (inner or edge) that are all cached reads the cache with the dense index (the index of the box's corner brick
// subtracted in integers), the other groups go through the table. Same values, same points, same order: counts and sums are bit-identical
// to the table path (and to a dense grid holding the same voxels).
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <stdexcept>
#include <vector>

#include "common/api.h"
#include "ro/ro_fitness_impl.h"

namespace pf {
namespace {

constexpr int kTile = 256;
constexpr int kMapFloats = 24;

struct RoCtx {
    const float* px;
    const float* py;
    const float* pz;
    const uint16_t* tsdf;
    int dx, dy, dz, nby, nbz;
    float W, H;
    const int32_t* table;  // sparse volume: brick -> pool slot; nullptr: dense
};

// The vpmaddwd index paths pack grid coordinates (ix, iy) as 16-bit lanes and multiply by nby*nbz in 16 bits:
// they need dx, dy < 2^15 and nby*nbz < 2^15 (every real volume); otherwise the 32-bit multiply path runs.
// Both paths compute the same indices.
inline bool small_bricks(const RoCtx& c) { return (int64_t)c.nby * c.nbz < 32768 && c.dx < 32768 && c.dy < 32768; }

template <bool kFrustum>
void tile_scalar(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum, int32_t* cnt) {
    float s = 0.f;
    int32_t n = 0;
    (void)end;  // scalar loops stop at i1 <= end
    for (int64_t i = i0; i < i1; ++i) {
        float v;
        const bool kept =
            kFrustum ? ro_point_lookup(M, c.px[i], c.py[i], c.pz[i], c.tsdf, c.dx, c.dy, c.dz, c.nby, c.nbz, c.W, c.H, &v,
                                       c.table)
                     : ro_grid_lookup(M, c.px[i], c.py[i], c.pz[i], c.tsdf, c.dx, c.dy, c.dz, c.nby, c.nbz, &v, c.table);
        if (kept) {
            s += v;
            ++n;
        }
    }
    *sum += s;
    *cnt += n;
}

#define PF_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,fma,f16c,popcnt")))
#define PF_AVX2 __attribute__((target("avx2,fma,f16c,popcnt")))

// The RO cache of a sparse volume as the AVX-512 paths read it (ro_fitness_cpu below).
struct CacheCtx {
    const uint16_t* tsdf;
    int boff;              // the index of its corner brick (cx, cy, cz) under its strides: (cx * nby + cy) * nbz + cz
    int nby, nbz;          // its bricks along y and z
    const uint8_t* group;  // per group of 16 points of a section (SoA order): 1 = all of them inside the box
};

// kFrustum: also test the reference frustum (edge points); the volume bounds are always tested.
// kTable: sparse volume (brick slot from c.table). cache: the groups of 16 points from gbase flagged in
// cache->group read the RO cache (masked lanes, outside the window or the frustum, read nothing).
template <bool kFrustum, bool kTable>
PF_AVX512 void tile_avx512_cached(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum,
                                  int32_t* cnt, const CacheCtx* cache, int64_t gbase) {
    const __m512 g00 = _mm512_set1_ps(M[0]), g01 = _mm512_set1_ps(M[1]), g02 = _mm512_set1_ps(M[2]),
                 g03 = _mm512_set1_ps(M[3]);
    const __m512 g10 = _mm512_set1_ps(M[4]), g11 = _mm512_set1_ps(M[5]), g12 = _mm512_set1_ps(M[6]),
                 g13 = _mm512_set1_ps(M[7]);
    const __m512 g20 = _mm512_set1_ps(M[8]), g21 = _mm512_set1_ps(M[9]), g22 = _mm512_set1_ps(M[10]),
                 g23 = _mm512_set1_ps(M[11]);
    const __m512 p00 = _mm512_set1_ps(M[12]), p01 = _mm512_set1_ps(M[13]), p02 = _mm512_set1_ps(M[14]),
                 p03 = _mm512_set1_ps(M[15]);
    const __m512 p10 = _mm512_set1_ps(M[16]), p11 = _mm512_set1_ps(M[17]), p12 = _mm512_set1_ps(M[18]),
                 p13 = _mm512_set1_ps(M[19]);
    const __m512 p20 = _mm512_set1_ps(M[20]), p21 = _mm512_set1_ps(M[21]), p22 = _mm512_set1_ps(M[22]),
                 p23 = _mm512_set1_ps(M[23]);
    const __m512 zero = _mm512_setzero_ps();
    const __m512 Wv = _mm512_set1_ps(c.W), Hv = _mm512_set1_ps(c.H);
    const __m512i nbyv = _mm512_set1_epi32(c.nby), nbzv = _mm512_set1_epi32(c.nbz), seven = _mm512_set1_epi32(7);
    const __m512i dxi = _mm512_set1_epi32(c.dx), dyi = _mm512_set1_epi32(c.dy), dzi = _mm512_set1_epi32(c.dz);
    const bool packed16 = small_bricks(c);
    const __m512i mulv = _mm512_set1_epi32((int32_t)(((uint32_t)c.nbz << 16) | (uint32_t)(c.nby * c.nbz & 0xffff)));
    __m512i cmulv = mulv, cnbyv = nbyv, cnbzv = nbzv, boffv = _mm512_setzero_si512();
    if (cache) {  // the RO cache's strides (nby * nbz < 32768: ro_fitness_cpu) and its corner brick's index
        cmulv = _mm512_set1_epi32((int32_t)(((uint32_t)cache->nbz << 16) | (uint32_t)(cache->nby * cache->nbz)));
        cnbyv = _mm512_set1_epi32(cache->nby);
        cnbzv = _mm512_set1_epi32(cache->nbz);
        boffv = _mm512_set1_epi32(cache->boff);
    }
    __m512 acc = _mm512_setzero_ps();
    __m512i cntv = _mm512_setzero_si512();
    const __m512i minus1 = _mm512_set1_epi32(-1);
    for (int64_t i = i0; i < i1; i += 16) {
        const int64_t rem = end - i;
        __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
        const __m512 x = _mm512_loadu_ps(c.px + i), y = _mm512_loadu_ps(c.py + i), z = _mm512_loadu_ps(c.pz + i);
        if (kFrustum) {
            const __m512 pz = _mm512_fmadd_ps(p22, z, _mm512_fmadd_ps(p21, y, _mm512_fmadd_ps(p20, x, p23)));
            const __m512 pu = _mm512_fmadd_ps(p02, z, _mm512_fmadd_ps(p01, y, _mm512_fmadd_ps(p00, x, p03)));
            const __m512 pv = _mm512_fmadd_ps(p12, z, _mm512_fmadd_ps(p11, y, _mm512_fmadd_ps(p10, x, p13)));
            m = _mm512_mask_cmp_ps_mask(m, pz, zero, _CMP_GT_OQ);
            m = _mm512_mask_cmp_ps_mask(m, pu, zero, _CMP_GE_OQ);
            m = _mm512_mask_cmp_ps_mask(m, pu, _mm512_mul_ps(Wv, pz), _CMP_LT_OQ);
            m = _mm512_mask_cmp_ps_mask(m, pv, zero, _CMP_GE_OQ);
            m = _mm512_mask_cmp_ps_mask(m, pv, _mm512_mul_ps(Hv, pz), _CMP_LT_OQ);
        }
        const __m512 gx = _mm512_fmadd_ps(g02, z, _mm512_fmadd_ps(g01, y, _mm512_fmadd_ps(g00, x, g03)));
        const __m512 gy = _mm512_fmadd_ps(g12, z, _mm512_fmadd_ps(g11, y, _mm512_fmadd_ps(g10, x, g13)));
        const __m512 gz = _mm512_fmadd_ps(g22, z, _mm512_fmadd_ps(g21, y, _mm512_fmadd_ps(g20, x, g23)));
        // floor() then one unsigned compare per axis: 0 <= g < dim <=> (unsigned)floor(g) < dim
        // (NaN / out-of-range convert to INT_MIN, i.e. a huge unsigned value, and are rejected).
        const __m512i ix = _mm512_cvt_roundps_epi32(gx, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
        const __m512i iy = _mm512_cvt_roundps_epi32(gy, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
        const __m512i iz = _mm512_cvt_roundps_epi32(gz, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
        m = _mm512_mask_cmplt_epu32_mask(m, ix, dxi);
        m = _mm512_mask_cmplt_epu32_mask(m, iy, dyi);
        m = _mm512_mask_cmplt_epu32_mask(m, iz, dzi);
        // The brick index from the window coordinates (lanes outside the window are masked off, so they are
        // >= 0); in the RO cache the same formula with its strides, its corner brick's index subtracted.
        const bool hit = kTable && cache && cache->group[(i - gbase) >> 4];
        const uint16_t* base = hit ? cache->tsdf : c.tsdf;
        __m512i b;
        if (packed16) {  // bx*(nby*nbz) + by*nbz in one vpmaddwd on packed 16-bit (bx, by)
            const __m512i packed = _mm512_or_si512(_mm512_srli_epi32(ix, 3), _mm512_slli_epi32(_mm512_srli_epi32(iy, 3), 16));
            b = _mm512_add_epi32(_mm512_madd_epi16(packed, hit ? cmulv : mulv), _mm512_srli_epi32(iz, 3));
        } else {
            b = _mm512_add_epi32(_mm512_mullo_epi32(_mm512_srli_epi32(ix, 3), hit ? cnbyv : nbyv), _mm512_srli_epi32(iy, 3));
            b = _mm512_add_epi32(_mm512_mullo_epi32(b, hit ? cnbzv : nbzv), _mm512_srli_epi32(iz, 3));
        }
        if (hit) b = _mm512_sub_epi32(b, boffv);
        if (kTable && !hit) b = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, b, c.table, 4);
        const __m512i l = _mm512_or_si512(
            _mm512_or_si512(_mm512_slli_epi32(_mm512_and_si512(ix, seven), 6),
                            _mm512_slli_epi32(_mm512_and_si512(iy, seven), 3)),
            _mm512_and_si512(iz, seven));
        const __m512i idx = _mm512_or_si512(_mm512_slli_epi32(b, 9), l);
        const __m512i raw = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, idx, base, 2);
        const __m512 v = _mm512_cvtph_ps(_mm512_cvtepi32_epi16(_mm512_and_si512(raw, _mm512_set1_epi32(0x7fff))));
        acc = _mm512_add_ps(acc, v);
        cntv = _mm512_mask_sub_epi32(cntv, m, cntv, minus1);
    }
    *sum += (double)_mm512_reduce_add_ps(acc);
    *cnt += _mm512_reduce_add_epi32(cntv);
}

template <bool kFrustum, bool kTable>
PF_AVX512 void tile_avx512(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum,
                           int32_t* cnt) {
    tile_avx512_cached<kFrustum, kTable>(c, M, i0, i1, end, sum, cnt, nullptr, 0);
}

struct GridMap512 {
    __m512 m[12];
};

PF_AVX512 inline GridMap512 grid_map512(const float* M) {
    GridMap512 g;
    for (int i = 0; i < 12; ++i) g.m[i] = _mm512_set1_ps(M[i]);
    return g;
}

// Bricked index of the nearest voxel of 16 points under one grid map (no bounds test: inner points).
// kTable: through the brick table (lanes outside mask m, the zero padding, read no table entry).
// kOff: the index in a dense box (the RO cache) whose corner is brick (cx, cy, cz) of the window, `mulb` holding
// the box's strides: the brick index from the window coordinates minus boff = (cx * nby + cy) * nbz + cz, in
// integers (the voxel is the same one bit for bit; one subtraction a lookup).
template <bool kTable, bool kOff = false>
PF_AVX512 inline __m512i inner_index512(const GridMap512& G, __m512 x, __m512 y, __m512 z, __m512i mulb, __m512i mull,
                                        __m512i seven2, __m512i seven, __mmask16 m, const int32_t* table,
                                        __m512i boff = _mm512_setzero_si512()) {
    const __m512 gx = _mm512_fmadd_ps(G.m[2], z, _mm512_fmadd_ps(G.m[1], y, _mm512_fmadd_ps(G.m[0], x, G.m[3])));
    const __m512 gy = _mm512_fmadd_ps(G.m[6], z, _mm512_fmadd_ps(G.m[5], y, _mm512_fmadd_ps(G.m[4], x, G.m[7])));
    const __m512 gz = _mm512_fmadd_ps(G.m[10], z, _mm512_fmadd_ps(G.m[9], y, _mm512_fmadd_ps(G.m[8], x, G.m[11])));
    const __m512i ix = _mm512_cvt_roundps_epi32(gx, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    const __m512i iy = _mm512_cvt_roundps_epi32(gy, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    const __m512i iz = _mm512_cvt_roundps_epi32(gz, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    const __m512i p = _mm512_or_si512(ix, _mm512_slli_epi32(iy, 16));
    __m512i b = _mm512_add_epi32(_mm512_madd_epi16(_mm512_srli_epi16(p, 3), mulb), _mm512_srli_epi32(iz, 3));
    if (kOff) b = _mm512_sub_epi32(b, boff);
    if (kTable) b = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, b, table, 4);
    const __m512i l = _mm512_madd_epi16(_mm512_and_si512(p, seven2), mull);
    return _mm512_ternarylogic_epi32(_mm512_slli_epi32(b, 9), l, _mm512_and_si512(iz, seven), 0xfe);
}

// Inner points (every candidate position inside the reference frustum and the volume, see ro_fitness_cpu):
// no bounds tests, every lookup is kept. The bricked index from packed 16-bit (ix, iy) pairs: one vpsrlw and
// one vpmaddwd give bx*(nby*nbz) + by*nbz, one vpand and one vpmaddwd give lx*64 + ly*8.
// NP particles per step: the point loads, the tail mask and the f16 unpacking are shared, and NP independent
// gathers are in flight at once. cache (sparse volumes with an RO cache, else nullptr): the groups of 16 points
// flagged in cache->group read the cache instead of going through the table.
template <int NP, bool kTable>
PF_AVX512 void tile_avx512_inner_n(const RoCtx& c, const float* const* Ms, int64_t i0, int64_t i1, int64_t end,
                                   double* const* sums, int32_t* const* cnts, const CacheCtx* cache = nullptr) {
    GridMap512 G[NP];
    for (int q = 0; q < NP; ++q) G[q] = grid_map512(Ms[q]);
    const __m512i mulb = _mm512_set1_epi32((int32_t)(((uint32_t)c.nbz << 16) | (uint32_t)(c.nby * c.nbz)));
    __m512i cmulb = mulb, boff = _mm512_setzero_si512();
    if (cache) {
        cmulb = _mm512_set1_epi32((int32_t)(((uint32_t)cache->nbz << 16) | (uint32_t)(cache->nby * cache->nbz)));
        boff = _mm512_set1_epi32(cache->boff);
    }
    const __m512i mull = _mm512_set1_epi32((int32_t)((8u << 16) | 64u));
    const __m512i seven2 = _mm512_set1_epi32(0x00070007), seven = _mm512_set1_epi32(7);
    const __m512i pairwords = _mm512_set_epi16(62, 60, 58, 56, 54, 52, 50, 48, 46, 44, 42, 40, 38, 36, 34, 32, 30, 28,
                                               26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i absmask = _mm512_set1_epi16(0x7fff);
    __m512 acc[NP];
    for (int q = 0; q < NP; ++q) acc[q] = _mm512_setzero_ps();
    const int64_t stop = std::min(i1, end);
    for (int64_t i = i0; i < stop; i += 16) {
        const __m512 x = _mm512_loadu_ps(c.px + i), y = _mm512_loadu_ps(c.py + i), z = _mm512_loadu_ps(c.pz + i);
        const __mmask16 m = stop - i >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << (stop - i)) - 1u);
        __m512i raw[NP];
        if (kTable && cache && cache->group[i >> 4]) {
            for (int q = 0; q < NP; ++q)
                raw[q] = _mm512_mask_i32gather_epi32(
                    _mm512_setzero_si512(), m,
                    inner_index512<false, true>(G[q], x, y, z, cmulb, mull, seven2, seven, m, nullptr, boff),
                    cache->tsdf, 2);
        } else {
            for (int q = 0; q < NP; ++q)
                raw[q] = _mm512_mask_i32gather_epi32(
                    _mm512_setzero_si512(), m,
                    inner_index512<kTable>(G[q], x, y, z, mulb, mull, seven2, seven, m, c.table), c.tsdf, 2);
        }
        for (int q = 0; q + 1 < NP; q += 2) {  // the low words (f16 bits) of two gathers in one vector
            const __m512i h = _mm512_and_si512(_mm512_permutex2var_epi16(raw[q], pairwords, raw[q + 1]), absmask);
            acc[q] = _mm512_add_ps(acc[q], _mm512_cvtph_ps(_mm512_castsi512_si256(h)));
            acc[q + 1] = _mm512_add_ps(acc[q + 1], _mm512_cvtph_ps(_mm512_extracti64x4_epi64(h, 1)));
        }
        if (NP % 2) {
            const __m512i h = _mm512_and_si512(_mm512_permutexvar_epi16(pairwords, raw[NP - 1]), absmask);
            acc[NP - 1] = _mm512_add_ps(acc[NP - 1], _mm512_cvtph_ps(_mm512_castsi512_si256(h)));
        }
    }
    const int32_t n = (int32_t)std::max<int64_t>(0, stop - i0);
    for (int q = 0; q < NP; ++q) {
        *sums[q] += (double)_mm512_reduce_add_ps(acc[q]);
        *cnts[q] += n;
    }
}

template <bool kTable>
PF_AVX512 void tile_avx512_inner(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum,
                                 int32_t* cnt) {
    tile_avx512_inner_n<1, kTable>(c, &M, i0, i1, end, &sum, &cnt);
}

template <bool kFrustum, bool kTable>
PF_AVX2 void tile_avx2_cached(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum,
                              int32_t* cnt, const CacheCtx* cache) {
    const __m256 g00 = _mm256_set1_ps(M[0]), g01 = _mm256_set1_ps(M[1]), g02 = _mm256_set1_ps(M[2]),
                 g03 = _mm256_set1_ps(M[3]);
    const __m256 g10 = _mm256_set1_ps(M[4]), g11 = _mm256_set1_ps(M[5]), g12 = _mm256_set1_ps(M[6]),
                 g13 = _mm256_set1_ps(M[7]);
    const __m256 g20 = _mm256_set1_ps(M[8]), g21 = _mm256_set1_ps(M[9]), g22 = _mm256_set1_ps(M[10]),
                 g23 = _mm256_set1_ps(M[11]);
    const __m256 p00 = _mm256_set1_ps(M[12]), p01 = _mm256_set1_ps(M[13]), p02 = _mm256_set1_ps(M[14]),
                 p03 = _mm256_set1_ps(M[15]);
    const __m256 p10 = _mm256_set1_ps(M[16]), p11 = _mm256_set1_ps(M[17]), p12 = _mm256_set1_ps(M[18]),
                 p13 = _mm256_set1_ps(M[19]);
    const __m256 p20 = _mm256_set1_ps(M[20]), p21 = _mm256_set1_ps(M[21]), p22 = _mm256_set1_ps(M[22]),
                 p23 = _mm256_set1_ps(M[23]);
    const __m256 zero = _mm256_setzero_ps();
    const __m256 Wv = _mm256_set1_ps(c.W), Hv = _mm256_set1_ps(c.H);
    const __m256 dxv = _mm256_set1_ps((float)c.dx), dyv = _mm256_set1_ps((float)c.dy),
                 dzv = _mm256_set1_ps((float)c.dz);
    const __m256i nbyv = _mm256_set1_epi32(c.nby), nbzv = _mm256_set1_epi32(c.nbz), seven = _mm256_set1_epi32(7);
    __m256i cnbyv = nbyv, cnbzv = nbzv, boffv = _mm256_setzero_si256();
    if (cache) {  // the RO cache's strides and its corner brick's index
        cnbyv = _mm256_set1_epi32(cache->nby);
        cnbzv = _mm256_set1_epi32(cache->nbz);
        boffv = _mm256_set1_epi32(cache->boff);
    }
    const __m256i absmask = _mm256_set1_epi32(0x7fff);
    // bytes 0,1,4,5,8,9,12,13 of each 128-bit lane -> low 8 bytes of the lane
    const __m256i shuf = _mm256_setr_epi8(0, 1, 4, 5, 8, 9, 12, 13, -1, -1, -1, -1, -1, -1, -1, -1, 0, 1, 4, 5, 8, 9,
                                          12, 13, -1, -1, -1, -1, -1, -1, -1, -1);
    const __m256i lane_idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    __m256 acc = _mm256_setzero_ps();
    int32_t n = 0;
    for (int64_t i = i0; i < i1; i += 8) {
        const int64_t rem = end - i;
        __m256 m = rem >= 8 ? _mm256_castsi256_ps(_mm256_set1_epi32(-1))
                            : _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((int)rem), lane_idx));
        const __m256 x = _mm256_loadu_ps(c.px + i), y = _mm256_loadu_ps(c.py + i), z = _mm256_loadu_ps(c.pz + i);
        if (kFrustum) {
            const __m256 pz = _mm256_fmadd_ps(p22, z, _mm256_fmadd_ps(p21, y, _mm256_fmadd_ps(p20, x, p23)));
            const __m256 pu = _mm256_fmadd_ps(p02, z, _mm256_fmadd_ps(p01, y, _mm256_fmadd_ps(p00, x, p03)));
            const __m256 pv = _mm256_fmadd_ps(p12, z, _mm256_fmadd_ps(p11, y, _mm256_fmadd_ps(p10, x, p13)));
            m = _mm256_and_ps(m, _mm256_cmp_ps(pz, zero, _CMP_GT_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(pu, zero, _CMP_GE_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(pu, _mm256_mul_ps(Wv, pz), _CMP_LT_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(pv, zero, _CMP_GE_OQ));
            m = _mm256_and_ps(m, _mm256_cmp_ps(pv, _mm256_mul_ps(Hv, pz), _CMP_LT_OQ));
        }
        const __m256 gx = _mm256_fmadd_ps(g02, z, _mm256_fmadd_ps(g01, y, _mm256_fmadd_ps(g00, x, g03)));
        const __m256 gy = _mm256_fmadd_ps(g12, z, _mm256_fmadd_ps(g11, y, _mm256_fmadd_ps(g10, x, g13)));
        const __m256 gz = _mm256_fmadd_ps(g22, z, _mm256_fmadd_ps(g21, y, _mm256_fmadd_ps(g20, x, g23)));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gx, zero, _CMP_GE_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gx, dxv, _CMP_LT_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gy, zero, _CMP_GE_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gy, dyv, _CMP_LT_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gz, zero, _CMP_GE_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(gz, dzv, _CMP_LT_OQ));
        const int bits = _mm256_movemask_ps(m);
        if (!bits) continue;
        const __m256i ix = _mm256_cvttps_epi32(gx), iy = _mm256_cvttps_epi32(gy), iz = _mm256_cvttps_epi32(gz);
        // as in tile_avx512_cached: the window's formula (masked lanes aside, ix, iy, iz >= 0), in the RO cache
        // with its strides and its corner brick's index subtracted
        const bool hit = kTable && cache && cache->group[i >> 4];  // groups of 16 points: both halves share it
        const int* base = (const int*)(hit ? cache->tsdf : c.tsdf);
        __m256i b = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_srli_epi32(ix, 3), hit ? cnbyv : nbyv),
                                     _mm256_srli_epi32(iy, 3));
        b = _mm256_add_epi32(_mm256_mullo_epi32(b, hit ? cnbzv : nbzv), _mm256_srli_epi32(iz, 3));
        if (hit) b = _mm256_sub_epi32(b, boffv);
        if (kTable && !hit)
            b = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), c.table, b, _mm256_castps_si256(m), 4);
        const __m256i l = _mm256_or_si256(
            _mm256_or_si256(_mm256_slli_epi32(_mm256_and_si256(ix, seven), 6),
                            _mm256_slli_epi32(_mm256_and_si256(iy, seven), 3)),
            _mm256_and_si256(iz, seven));
        const __m256i idx = _mm256_or_si256(_mm256_slli_epi32(b, 9), l);
        const __m256i raw = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), base, idx, _mm256_castps_si256(m), 2);
        const __m256i packed =
            _mm256_permute4x64_epi64(_mm256_shuffle_epi8(_mm256_and_si256(raw, absmask), shuf), 0x08);
        const __m256 v = _mm256_cvtph_ps(_mm256_castsi256_si128(packed));
        acc = _mm256_add_ps(acc, v);
        n += _mm_popcnt_u32((unsigned)bits);
    }
    __m128 s4 = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1));
    s4 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    s4 = _mm_add_ss(s4, _mm_movehdup_ps(s4));
    *sum += (double)_mm_cvtss_f32(s4);
    *cnt += n;
}

template <bool kFrustum, bool kTable>
PF_AVX2 void tile_avx2(const RoCtx& c, const float* M, int64_t i0, int64_t i1, int64_t end, double* sum,
                       int32_t* cnt) {
    tile_avx2_cached<kFrustum, kTable>(c, M, i0, i1, end, sum, cnt, nullptr);
}

// ro_particle_maps for 8 particles at once in AVX-512 double lanes. The same operations in the same order
// with no FMA contraction, so the maps are bit-identical to the scalar function.
__attribute__((target("avx512f,avx512dq"), optimize("fp-contract=off")))
void particle_maps8(const RoFitnessArgs& a, int64_t k, float* out) {
    alignas(64) double p[6][8];
    for (int j = 0; j < 8; ++j)
        for (int d = 0; d < 6; ++d) p[d][j] = (double)a.particles[6 * (k + j) + d];
    const __m512d one = _mm512_set1_pd(1.0), two = _mm512_set1_pd(2.0), zero = _mm512_setzero_pd();
    const __m512d dt0 = _mm512_mul_pd(_mm512_load_pd(p[0]), _mm512_set1_pd((double)a.scale[0]));
    const __m512d dt1 = _mm512_mul_pd(_mm512_load_pd(p[1]), _mm512_set1_pd((double)a.scale[1]));
    const __m512d dt2 = _mm512_mul_pd(_mm512_load_pd(p[2]), _mm512_set1_pd((double)a.scale[2]));
    __m512d qx = _mm512_mul_pd(_mm512_load_pd(p[3]), _mm512_set1_pd((double)a.scale[3]));
    __m512d qy = _mm512_mul_pd(_mm512_load_pd(p[4]), _mm512_set1_pd((double)a.scale[4]));
    __m512d qz = _mm512_mul_pd(_mm512_load_pd(p[5]), _mm512_set1_pd((double)a.scale[5]));
    const __m512d n2 = _mm512_add_pd(_mm512_add_pd(_mm512_mul_pd(qx, qx), _mm512_mul_pd(qy, qy)), _mm512_mul_pd(qz, qz));
    const __mmask8 big = _mm512_cmp_pd_mask(n2, one, _CMP_GT_OQ);
    const __m512d inv = _mm512_div_pd(one, _mm512_sqrt_pd(n2));
    qx = _mm512_mask_mul_pd(qx, big, qx, inv);
    qy = _mm512_mask_mul_pd(qy, big, qy, inv);
    qz = _mm512_mask_mul_pd(qz, big, qz, inv);
    const __m512d qw = _mm512_mask_mov_pd(_mm512_sqrt_pd(_mm512_sub_pd(one, n2)), big, zero);
#define M_(x, y) _mm512_mul_pd(x, y)
#define A_(x, y) _mm512_add_pd(x, y)
#define S_(x, y) _mm512_sub_pd(x, y)
    const __m512d dR[9] = {S_(one, M_(two, A_(M_(qy, qy), M_(qz, qz)))), M_(two, S_(M_(qx, qy), M_(qz, qw))),
                           M_(two, A_(M_(qx, qz), M_(qy, qw))),         M_(two, A_(M_(qx, qy), M_(qz, qw))),
                           S_(one, M_(two, A_(M_(qx, qx), M_(qz, qz)))), M_(two, S_(M_(qy, qz), M_(qx, qw))),
                           M_(two, S_(M_(qx, qz), M_(qy, qw))),         M_(two, A_(M_(qy, qz), M_(qx, qw))),
                           S_(one, M_(two, A_(M_(qx, qx), M_(qy, qy))))};
    __m512d R[9], t[3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            R[r * 3 + c] = A_(A_(M_(dR[r * 3 + 0], _mm512_set1_pd((double)a.pose[0 * 4 + c])),
                                 M_(dR[r * 3 + 1], _mm512_set1_pd((double)a.pose[1 * 4 + c]))),
                              M_(dR[r * 3 + 2], _mm512_set1_pd((double)a.pose[2 * 4 + c])));
    t[0] = A_(_mm512_set1_pd((double)a.pose[3]), dt0);
    t[1] = A_(_mm512_set1_pd((double)a.pose[7]), dt1);
    t[2] = A_(_mm512_set1_pd((double)a.pose[11]), dt2);
    const double inv_vs_s = 1.0 / (double)a.geom[3];
    const __m512d inv_vs = _mm512_set1_pd(inv_vs_s);
    alignas(64) float o[24][8];
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) _mm256_store_ps(o[r * 4 + c], _mm512_cvtpd_ps(M_(R[r * 3 + c], inv_vs)));
        _mm256_store_ps(o[r * 4 + 3], _mm512_cvtpd_ps(M_(S_(t[r], _mm512_set1_pd((double)a.geom[r])), inv_vs)));
    }
    const float* rc = a.ref_cam_world;
    __m512d C[12];
    for (int r = 0; r < 3; ++r) {
        const __m512d c0 = _mm512_set1_pd((double)rc[r * 4 + 0]), c1 = _mm512_set1_pd((double)rc[r * 4 + 1]),
                      c2 = _mm512_set1_pd((double)rc[r * 4 + 2]), c3 = _mm512_set1_pd((double)rc[r * 4 + 3]);
        for (int c = 0; c < 3; ++c) C[r * 4 + c] = A_(A_(M_(c0, R[0 * 3 + c]), M_(c1, R[1 * 3 + c])), M_(c2, R[2 * 3 + c]));
        C[r * 4 + 3] = A_(A_(A_(M_(c0, t[0]), M_(c1, t[1])), M_(c2, t[2])), c3);
    }
    const __m512d fx = _mm512_set1_pd((double)a.ref_intr[0]), fy = _mm512_set1_pd((double)a.ref_intr[1]),
                  cx = _mm512_set1_pd((double)a.ref_intr[2]), cy = _mm512_set1_pd((double)a.ref_intr[3]);
    for (int c = 0; c < 4; ++c) {
        _mm256_store_ps(o[12 + c], _mm512_cvtpd_ps(A_(M_(fx, C[0 * 4 + c]), M_(cx, C[2 * 4 + c]))));
        _mm256_store_ps(o[16 + c], _mm512_cvtpd_ps(A_(M_(fy, C[1 * 4 + c]), M_(cy, C[2 * 4 + c]))));
        _mm256_store_ps(o[20 + c], _mm512_cvtpd_ps(C[2 * 4 + c]));
    }
#undef M_
#undef A_
#undef S_
    for (int j = 0; j < 8; ++j)
        for (int e = 0; e < 24; ++e) out[kMapFloats * (k + j) + e] = o[e][j];
}

using TileFn = void (*)(const RoCtx&, const float*, int64_t, int64_t, int64_t, double*, int32_t*);

// Marks the inner points (see the top of the file): bit 0 of inner[i]; bit 1 (when `cached`): every candidate
// position inside the RO cache box. Returns how many are inner. Candidate k maps camera point p to
// dR_k R p + t + dt_k, at most 2|qv_k||p| + |dt_k| from the base R p + t (|dR v - v| = 2 sin(theta/2)|v|).
int64_t classify_inner(const RoFitnessArgs& a, uint8_t* inner, bool cached) {
    const int64_t N = a.n_points, K = a.n_particles;
    double dt_max = 0.0, qv_max = 0.0;
    for (int64_t k = 0; k < K; ++k) {
        const float* P = a.particles + 6 * k;
        double t2 = 0.0, q2 = 0.0;
        for (int j = 0; j < 3; ++j) {
            const double t = (double)P[j] * a.scale[j], q = (double)P[3 + j] * a.scale[3 + j];
            t2 += t * t;
            q2 += q * q;
        }
        dt_max = std::max(dt_max, std::sqrt(t2));
        qv_max = std::max(qv_max, std::sqrt(q2));
    }
    qv_max = std::min(qv_max, 1.0);
    const double fx = a.ref_intr[0], fy = a.ref_intr[1], cx = a.ref_intr[2], cy = a.ref_intr[3];
    const double W = a.ref_width, H = a.ref_height;
    // Unit normals of the 5 half-spaces of the frustum in the reference camera frame.
    double nrm[5][3] = {{0, 0, 1}, {fx, 0, cx}, {-fx, 0, W - cx}, {0, fy, cy}, {0, -fy, H - cy}};
    for (auto& nv : nrm) {
        const double l = std::sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2]);
        for (double& x : nv) x /= l;
    }
    double C[12];  // reference camera <- base candidate camera
    for (int r = 0; r < 3; ++r) {
        for (int cc = 0; cc < 4; ++cc) {
            double v = 0.0;
            for (int j = 0; j < 3; ++j) v += (double)a.ref_cam_world[r * 4 + j] * a.pose[j * 4 + cc];
            C[r * 4 + cc] = v + (cc == 3 ? (double)a.ref_cam_world[r * 4 + 3] : 0.0);
        }
    }
    int64_t n_inner = 0;
    for (int64_t i = 0; i < N; ++i) {
        const double x = a.points[3 * i], y = a.points[3 * i + 1], z = a.points[3 * i + 2];
        double c0[3];
        for (int r = 0; r < 3; ++r) c0[r] = C[r * 4] * x + C[r * 4 + 1] * y + C[r * 4 + 2] * z + C[r * 4 + 3];
        const double pn = std::sqrt(x * x + y * y + z * z), cn = std::sqrt(c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]);
        const double need = 2.0 * qv_max * pn + dt_max + 1e-4 * (1.0 + cn);
        bool in = true;
        for (auto& nv : nrm) in = in && (nv[0] * c0[0] + nv[1] * c0[1] + nv[2] * c0[2] > need);
        bool in_cache = cached;  // every candidate position inside the RO cache box (whatever the frustum)
        for (int r = 0; r < 3 && (in || in_cache); ++r) {  // volume box and cache box, same bound
            const double w = (double)a.pose[r * 4] * x + (double)a.pose[r * 4 + 1] * y + (double)a.pose[r * 4 + 2] * z +
                             (double)a.pose[r * 4 + 3] - (double)a.geom[r];
            const double ext = (double)a.dim[r] * a.geom[3];
            const double needw = 2.0 * qv_max * pn + dt_max + 1e-4 * (1.0 + std::fabs(w) + ext);
            in = in && w > needw && ext - w > needw;
            if (in_cache) {
                const double wc = w - (double)a.cache_box[r] * a.geom[3], extc = (double)a.cache_box[3 + r] * a.geom[3];
                const double needc = 2.0 * qv_max * pn + dt_max + 1e-4 * (1.0 + std::fabs(w) + std::fabs(wc) + ext + extc);
                in_cache = wc > needc && extc - wc > needc;
            }
        }
        inner[i] = (uint8_t)((in ? 1 : 0) | (in_cache ? 2 : 0));
        n_inner += in;
    }
    return n_inner;
}

}  // namespace

int cpu_simd_max() {
    static const int level = [] {
        __builtin_cpu_init();
        if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
            __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq") &&
            __builtin_cpu_supports("fma") && __builtin_cpu_supports("f16c"))
            return 2;
        if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("f16c"))
            return 1;
        return 0;
    }();
    return level;
}

int cpu_simd_default() {
    const int hw = cpu_simd_max();
    const char* env = std::getenv("PROFUSION_SIMD_MAX");  // read per call: tests and benchmarks may cap it
    if (env == nullptr || *env == 0) return hw;
    const int cap = std::atoi(env);
    return cap < 0 ? 0 : (cap < hw ? cap : hw);
}

void ro_fitness_cpu(const RoFitnessArgs& a, int simd, float* sum_out, int32_t* count_out) {
    if (simd < 0) simd = cpu_simd_default();
    if (simd > cpu_simd_max()) throw std::runtime_error("requested SIMD level not supported by this CPU");
    const int64_t N = a.n_points, K = a.n_particles;
    if (K == 0) return;
    thread_local std::vector<uint8_t> inner;
    inner.resize((size_t)N);
    // The RO cache serves the AVX-512 and AVX2 paths of a sparse volume, inner and edge (the AVX-512 inner one packs
    // its indices in 16-bit pairs: the box must be small enough).
    const bool cached = a.cache != nullptr && a.table != nullptr && simd >= 1 && a.cache_box[3] < 32768 &&
                        a.cache_box[4] < 32768 && (int64_t)(a.cache_box[4] / 8) * (a.cache_box[5] / 8) < 32768;
    const int64_t n_inner = classify_inner(a, inner.data(), cached);
    const int64_t n_edge = N - n_inner;
    const int64_t e0 = (n_inner + 15) / 16 * 16;  // edge points start here (inner section padded)
    const int64_t Npad = e0 + (n_edge + 15) / 16 * 16;
    // SoA copy of the points, inner first then edge, each in raster order, padded with zeros. Scratch buffers
    // are kept per thread between calls (no page faults on the hot path).
    thread_local std::vector<float> soa;
    soa.assign((size_t)(3 * Npad + 48), 0.f);
    float* px = soa.data();
    float* py = px + Npad + 16;
    float* pz = py + Npad + 16;
    // RO cache: per group of 16 points (inner groups from 0, edge groups from e0), all of them inside the box
    thread_local std::vector<uint8_t> group;
    group.assign((size_t)(Npad / 16 + 1), 1);
    {
        int64_t ii = 0, ie = e0;
        for (int64_t i = 0; i < N; ++i) {
            const uint8_t f = inner[(size_t)i];
            const int64_t o = (f & 1) ? ii++ : ie++;
            if (!(f & 2)) group[(size_t)(o >> 4)] = 0;
            px[o] = a.points[3 * i];
            py[o] = a.points[3 * i + 1];
            pz[o] = a.points[3 * i + 2];
        }
    }
    const int cnby = a.cache_box[4] / 8, cnbz = a.cache_box[5] / 8;
    const CacheCtx cache_ctx{a.cache, ((a.cache_box[0] / 8) * cnby + a.cache_box[1] / 8) * cnbz + a.cache_box[2] / 8,
                             cnby, cnbz, group.data()};
    const CacheCtx* cache = cached ? &cache_ctx : nullptr;
    RoCtx c{px, py, pz, a.tsdf, a.dim[0], a.dim[1], a.dim[2], a.dim[1] / 8, a.dim[2] / 8,
            (float)a.ref_width, (float)a.ref_height, a.table};
    const bool packed16 = small_bricks(c);
    const bool sparse = a.table != nullptr;
    TileFn fn_in, fn_edge;
    if (sparse) {
        fn_in = simd == 2 ? (packed16 ? tile_avx512_inner<true> : tile_avx512<false, true>)
                          : simd == 1 ? tile_avx2<false, true> : tile_scalar<false>;
        fn_edge = simd == 2 ? tile_avx512<true, true> : simd == 1 ? tile_avx2<true, true> : tile_scalar<true>;
    } else {
        fn_in = simd == 2 ? (packed16 ? tile_avx512_inner<false> : tile_avx512<false, false>)
                          : simd == 1 ? tile_avx2<false, false> : tile_scalar<false>;
        fn_edge = simd == 2 ? tile_avx512<true, false> : simd == 1 ? tile_avx2<true, false> : tile_scalar<true>;
    }
    const bool pairs = simd == 2 && packed16;
    // A tile whose every group of 16 points reads the RO cache runs the dense kernels on the cache itself (cc: the
    // cache's strides, its base moved back by its corner brick's index, so that the window's coordinates index
    // it): the dense grid's code, hence its speed. Other tiles pick the cache or the table per group.
    RoCtx cc = c;
    const int64_t n_in_tiles = (n_inner + kTile - 1) / kTile, n_tiles = n_in_tiles + (n_edge + kTile - 1) / kTile;
    thread_local std::vector<uint8_t> tile_direct;
    tile_direct.assign((size_t)n_tiles, 0);
    if (cache) {
        const int64_t bmax = ((int64_t)(c.dx / 8 - 1) * cnby + (c.dy / 8 - 1)) * cnbz + (c.dz / 8 - 1);
        if ((bmax + 1) * 512 < (int64_t(1) << 31)) {  // int32 gather indices
            cc.tsdf = reinterpret_cast<const uint16_t*>(reinterpret_cast<intptr_t>(a.cache) -
                                                        (intptr_t)cache_ctx.boff * 512 * 2);
            cc.nby = cnby;
            cc.nbz = cnbz;
            cc.table = nullptr;
            for (int64_t t = 0; t < n_tiles; ++t) {
                const int64_t i0 = t < n_in_tiles ? t * kTile : e0 + (t - n_in_tiles) * kTile;
                const int64_t i1 = t < n_in_tiles ? std::min<int64_t>(n_inner, i0 + kTile)
                                                  : std::min<int64_t>(e0 + n_edge, i0 + kTile);
                uint8_t all = 1;
                for (int64_t g = i0 >> 4; g <= (i1 - 1) >> 4; ++g) all &= group[(size_t)g];
                tile_direct[(size_t)t] = all;
            }
        }
    }
    const bool packed16c = small_bricks(cc);
    const TileFn fn_in_c = simd == 2 ? (packed16c ? tile_avx512_inner<false> : tile_avx512<false, false>)
                                     : tile_avx2<false, false>;
    const TileFn fn_edge_c = simd == 2 ? tile_avx512<true, false> : tile_avx2<true, false>;
    const bool pairs_c = simd == 2 && packed16c;
    const uint8_t* tdir = tile_direct.data();  // (thread_local: the OpenMP threads read the caller's through this)
    thread_local std::vector<float> maps;
    thread_local std::vector<double> sums;
    maps.resize((size_t)K * kMapFloats);
    sums.assign((size_t)K, 0.0);
    float* maps_p = maps.data();
    double* sums_p = sums.data();
    const int nthreads = (int)std::max<int64_t>(1, std::min<int64_t>(omp_get_max_threads(), K));
    // Particle chunks handed out dynamically (8 per thread): on a shared, busy machine a descheduled
    // thread then delays the call by at most one chunk. Each chunk walks all point tiles.
    const int64_t chunk = std::max<int64_t>(16, (K + 8 * nthreads - 1) / (8 * nthreads));
    const int64_t nchunks = (K + chunk - 1) / chunk;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 1)
    for (int64_t ch = 0; ch < nchunks; ++ch) {
        const int64_t k0 = ch * chunk, k1 = std::min<int64_t>(K, k0 + chunk);
        {
            int64_t k = k0;
            if (simd == 2)
                for (; k + 8 <= k1; k += 8) particle_maps8(a, k, maps_p);
            for (; k < k1; ++k)
                ro_particle_maps(a.particles + 6 * k, a.scale, a.pose, a.ref_cam_world, a.ref_intr, a.geom,
                                 maps_p + kMapFloats * k);
        }
        for (int64_t k = k0; k < k1; ++k) count_out[k] = 0;
        for (int64_t i0 = 0; i0 < n_inner; i0 += kTile) {
            const int64_t i1 = std::min<int64_t>(n_inner, i0 + kTile);
            int64_t k = k0;
            if (tdir[i0 / kTile]) {  // the whole tile in the RO cache: the dense kernels on it
                if (pairs_c)
                    for (; k + 1 < k1; k += 2) {
                        const float* Ms[2] = {maps_p + kMapFloats * k, maps_p + kMapFloats * (k + 1)};
                        double* ss[2] = {&sums_p[k], &sums_p[k + 1]};
                        int32_t* cs[2] = {&count_out[k], &count_out[k + 1]};
                        tile_avx512_inner_n<2, false>(cc, Ms, i0, i1, n_inner, ss, cs);
                    }
                for (; k < k1; ++k)
                    fn_in_c(cc, maps_p + kMapFloats * k, i0, i1, n_inner, &sums_p[k], &count_out[k]);
                continue;
            }
            if (pairs)  // two particles per step (12 % faster than one)
                for (; k + 1 < k1; k += 2) {
                    const float* Ms[2] = {maps_p + kMapFloats * k, maps_p + kMapFloats * (k + 1)};
                    double* ss[2] = {&sums_p[k], &sums_p[k + 1]};
                    int32_t* cs[2] = {&count_out[k], &count_out[k + 1]};
                    if (sparse)
                        tile_avx512_inner_n<2, true>(c, Ms, i0, i1, n_inner, ss, cs, cache);
                    else
                        tile_avx512_inner_n<2, false>(c, Ms, i0, i1, n_inner, ss, cs);
                }
            for (; k < k1; ++k) {
                const float* M = maps_p + kMapFloats * k;
                double* sk = &sums_p[k];
                int32_t* ck = &count_out[k];
                if (pairs && cache)
                    tile_avx512_inner_n<1, true>(c, &M, i0, i1, n_inner, &sk, &ck, cache);
                else if (cache && simd == 2)
                    tile_avx512_cached<false, true>(c, M, i0, i1, n_inner, sk, ck, cache, 0);
                else if (cache)
                    tile_avx2_cached<false, true>(c, M, i0, i1, n_inner, sk, ck, cache);
                else
                    fn_in(c, M, i0, i1, n_inner, sk, ck);
            }
        }
        for (int64_t i0 = e0; i0 < e0 + n_edge; i0 += kTile) {
            const int64_t i1 = std::min<int64_t>(e0 + n_edge, i0 + kTile);
            const bool direct = tdir[n_in_tiles + (i0 - e0) / kTile];
            for (int64_t k = k0; k < k1; ++k)
                if (direct)
                    fn_edge_c(cc, maps_p + kMapFloats * k, i0, i1, e0 + n_edge, &sums_p[k], &count_out[k]);
                else if (cache && simd == 2)
                    tile_avx512_cached<true, true>(c, maps_p + kMapFloats * k, i0, i1, e0 + n_edge, &sums_p[k],
                                                   &count_out[k], cache, 0);
                else if (cache)
                    tile_avx2_cached<true, true>(c, maps_p + kMapFloats * k, i0, i1, e0 + n_edge, &sums_p[k],
                                                 &count_out[k], cache);
                else
                    fn_edge(c, maps_p + kMapFloats * k, i0, i1, e0 + n_edge, &sums_p[k], &count_out[k]);
        }
        for (int64_t k = k0; k < k1; ++k) sum_out[k] = (float)sums_p[k];
    }
}

}  // namespace pf
