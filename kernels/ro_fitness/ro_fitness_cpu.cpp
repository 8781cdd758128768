// RO fitness on the CPU: OpenMP over particles; each thread walks point tiles of kTile points x all of
// its particles (the particles of one point hit one brick neighbourhood, so tiles keep it in cache).
// SIMD: AVX-512 (16 points/step, masked dword gather of f16 bits) and AVX2 (8 points/step), chosen at
// run time. Accumulation: float32 per (particle, tile), added into a double per particle.
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <cstdlib>
#include <stdexcept>
#include <vector>

#include "common/api.h"
#include "ro_fitness/ro_fitness_impl.h"

namespace pf {
namespace {

constexpr int kTile = 256;
constexpr int kMapFloats = 24;

struct RoCtx {
    const float* px;
    const float* py;
    const float* pz;
    int64_t n;  // real number of points (SoA arrays are padded to a multiple of 16 with zeros)
    const uint16_t* tsdf;
    int dx, dy, dz, nby, nbz;
    float W, H;
};

void tile_scalar(const RoCtx& c, const float* M, int64_t i0, int64_t i1, double* sum, int32_t* cnt) {
    float s = 0.f;
    int32_t n = 0;
    for (int64_t i = i0; i < i1; ++i) {
        float v;
        if (ro_point_lookup(M, c.px[i], c.py[i], c.pz[i], c.tsdf, c.dx, c.dy, c.dz, c.nby, c.nbz, c.W, c.H, &v)) {
            s += v;
            ++n;
        }
    }
    *sum += s;
    *cnt += n;
}

#define PF_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,fma,f16c,popcnt")))
#define PF_AVX2 __attribute__((target("avx2,fma,f16c,popcnt")))

PF_AVX512 void tile_avx512(const RoCtx& c, const float* M, int64_t i0, int64_t i1, double* sum, int32_t* cnt) {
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
    const bool small_bricks = (int64_t)c.nby * c.nbz < 32768 && c.dx / 8 < 32768 && c.nby < 32768;
    const __m512i mulv = _mm512_set1_epi32((int32_t)(((uint32_t)c.nbz << 16) | (uint32_t)(c.nby * c.nbz & 0xffff)));
    __m512 acc = _mm512_setzero_ps();
    int32_t n = 0;
    for (int64_t i = i0; i < i1; i += 16) {
        const int64_t rem = c.n - i;
        __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
        const __m512 x = _mm512_loadu_ps(c.px + i), y = _mm512_loadu_ps(c.py + i), z = _mm512_loadu_ps(c.pz + i);
        const __m512 pz = _mm512_fmadd_ps(p22, z, _mm512_fmadd_ps(p21, y, _mm512_fmadd_ps(p20, x, p23)));
        const __m512 pu = _mm512_fmadd_ps(p02, z, _mm512_fmadd_ps(p01, y, _mm512_fmadd_ps(p00, x, p03)));
        const __m512 pv = _mm512_fmadd_ps(p12, z, _mm512_fmadd_ps(p11, y, _mm512_fmadd_ps(p10, x, p13)));
        m = _mm512_mask_cmp_ps_mask(m, pz, zero, _CMP_GT_OQ);
        m = _mm512_mask_cmp_ps_mask(m, pu, zero, _CMP_GE_OQ);
        m = _mm512_mask_cmp_ps_mask(m, pu, _mm512_mul_ps(Wv, pz), _CMP_LT_OQ);
        m = _mm512_mask_cmp_ps_mask(m, pv, zero, _CMP_GE_OQ);
        m = _mm512_mask_cmp_ps_mask(m, pv, _mm512_mul_ps(Hv, pz), _CMP_LT_OQ);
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
        __m512i b;
        if (small_bricks) {  // bx*(nby*nbz) + by*nbz in one vpmaddwd on packed 16-bit (bx, by)
            const __m512i packed = _mm512_or_si512(_mm512_srli_epi32(ix, 3), _mm512_slli_epi32(_mm512_srli_epi32(iy, 3), 16));
            b = _mm512_add_epi32(_mm512_madd_epi16(packed, mulv), _mm512_srli_epi32(iz, 3));
        } else {
            b = _mm512_add_epi32(_mm512_mullo_epi32(_mm512_srli_epi32(ix, 3), nbyv), _mm512_srli_epi32(iy, 3));
            b = _mm512_add_epi32(_mm512_mullo_epi32(b, nbzv), _mm512_srli_epi32(iz, 3));
        }
        const __m512i l = _mm512_or_si512(
            _mm512_or_si512(_mm512_slli_epi32(_mm512_and_si512(ix, seven), 6),
                            _mm512_slli_epi32(_mm512_and_si512(iy, seven), 3)),
            _mm512_and_si512(iz, seven));
        const __m512i idx = _mm512_or_si512(_mm512_slli_epi32(b, 9), l);
        const __m512i raw = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), m, idx, c.tsdf, 2);
        const __m512 v = _mm512_cvtph_ps(_mm512_cvtepi32_epi16(_mm512_and_si512(raw, _mm512_set1_epi32(0x7fff))));
        acc = _mm512_add_ps(acc, v);
        n += _mm_popcnt_u32((unsigned)m);
    }
    *sum += (double)_mm512_reduce_add_ps(acc);
    *cnt += n;
}

PF_AVX2 void tile_avx2(const RoCtx& c, const float* M, int64_t i0, int64_t i1, double* sum, int32_t* cnt) {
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
    const __m256i absmask = _mm256_set1_epi32(0x7fff);
    // bytes 0,1,4,5,8,9,12,13 of each 128-bit lane -> low 8 bytes of the lane
    const __m256i shuf = _mm256_setr_epi8(0, 1, 4, 5, 8, 9, 12, 13, -1, -1, -1, -1, -1, -1, -1, -1, 0, 1, 4, 5, 8, 9,
                                          12, 13, -1, -1, -1, -1, -1, -1, -1, -1);
    const __m256i lane_idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    __m256 acc = _mm256_setzero_ps();
    int32_t n = 0;
    for (int64_t i = i0; i < i1; i += 8) {
        const int64_t rem = c.n - i;
        __m256 m = rem >= 8 ? _mm256_castsi256_ps(_mm256_set1_epi32(-1))
                            : _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((int)rem), lane_idx));
        const __m256 x = _mm256_loadu_ps(c.px + i), y = _mm256_loadu_ps(c.py + i), z = _mm256_loadu_ps(c.pz + i);
        const __m256 pz = _mm256_fmadd_ps(p22, z, _mm256_fmadd_ps(p21, y, _mm256_fmadd_ps(p20, x, p23)));
        const __m256 pu = _mm256_fmadd_ps(p02, z, _mm256_fmadd_ps(p01, y, _mm256_fmadd_ps(p00, x, p03)));
        const __m256 pv = _mm256_fmadd_ps(p12, z, _mm256_fmadd_ps(p11, y, _mm256_fmadd_ps(p10, x, p13)));
        m = _mm256_and_ps(m, _mm256_cmp_ps(pz, zero, _CMP_GT_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(pu, zero, _CMP_GE_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(pu, _mm256_mul_ps(Wv, pz), _CMP_LT_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(pv, zero, _CMP_GE_OQ));
        m = _mm256_and_ps(m, _mm256_cmp_ps(pv, _mm256_mul_ps(Hv, pz), _CMP_LT_OQ));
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
        __m256i b = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_srli_epi32(ix, 3), nbyv), _mm256_srli_epi32(iy, 3));
        b = _mm256_add_epi32(_mm256_mullo_epi32(b, nbzv), _mm256_srli_epi32(iz, 3));
        const __m256i l = _mm256_or_si256(
            _mm256_or_si256(_mm256_slli_epi32(_mm256_and_si256(ix, seven), 6),
                            _mm256_slli_epi32(_mm256_and_si256(iy, seven), 3)),
            _mm256_and_si256(iz, seven));
        const __m256i idx = _mm256_or_si256(_mm256_slli_epi32(b, 9), l);
        const __m256i raw = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(), (const int*)c.tsdf, idx,
                                                        _mm256_castps_si256(m), 2);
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

using TileFn = void (*)(const RoCtx&, const float*, int64_t, int64_t, double*, int32_t*);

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
    const int64_t Npad = (N + 15) / 16 * 16;
    // SoA copy of the points, padded with zeros (padding lanes are masked off).
    std::vector<float> soa((size_t)(3 * Npad + 48), 0.f);
    float* px = soa.data();
    float* py = px + Npad + 16;
    float* pz = py + Npad + 16;
    for (int64_t i = 0; i < N; ++i) {
        px[i] = a.points[3 * i];
        py[i] = a.points[3 * i + 1];
        pz[i] = a.points[3 * i + 2];
    }
    RoCtx c{px, py, pz, N, a.tsdf, a.dim[0], a.dim[1], a.dim[2], a.dim[1] / 8, a.dim[2] / 8,
            (float)a.ref_width, (float)a.ref_height};
    const TileFn fn = simd == 2 ? tile_avx512 : simd == 1 ? tile_avx2 : tile_scalar;
    std::vector<float> maps((size_t)K * kMapFloats);
    std::vector<double> sums((size_t)K, 0.0);
    const int nthreads = (int)std::max<int64_t>(1, std::min<int64_t>(omp_get_max_threads(), K));
    // Particle chunks handed out dynamically (8 per thread): on a shared, busy machine a descheduled
    // thread then delays the call by at most one chunk. Each chunk walks all point tiles.
    const int64_t chunk = std::max<int64_t>(16, (K + 8 * nthreads - 1) / (8 * nthreads));
    const int64_t nchunks = (K + chunk - 1) / chunk;
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 1)
    for (int64_t ch = 0; ch < nchunks; ++ch) {
        const int64_t k0 = ch * chunk, k1 = std::min<int64_t>(K, k0 + chunk);
        for (int64_t k = k0; k < k1; ++k) {
            ro_particle_maps(a.particles + 6 * k, a.scale, a.pose, a.ref_cam_world, a.ref_intr, a.geom,
                             maps.data() + kMapFloats * k);
            count_out[k] = 0;
        }
        for (int64_t i0 = 0; i0 < N; i0 += kTile) {
            const int64_t i1 = std::min<int64_t>(N, i0 + kTile);
            for (int64_t k = k0; k < k1; ++k) fn(c, maps.data() + kMapFloats * k, i0, i1, &sums[k], &count_out[k]);
        }
        for (int64_t k = k0; k < k1; ++k) sum_out[k] = (float)sums[k];
    }
}

}  // namespace pf
