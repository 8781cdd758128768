// Software depth -> colour registration on the CPU (OpenMP over rows; z-buffer by atomic min).
#include <omp.h>

#include <cstring>
#include <vector>

#include "register/register_api.h"
#include "register/register_impl.h"

namespace pf {

namespace {
struct HostAtomicMin {
    inline void operator()(uint32_t* addr, uint32_t v) const {
        uint32_t cur = __atomic_load_n(addr, __ATOMIC_RELAXED);
        while (v < cur && !__atomic_compare_exchange_n(addr, &cur, v, true, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
        }
    }
};
}  // namespace

void register_depth_cpu(const RegisterParams& p, float* out) {
    const int nd = p.hd * p.wd;
    const int64_t nc = (int64_t)p.hc * p.wc;
    std::vector<float> pu(nd), pv(nd), pz(nd);
    std::vector<uint8_t> used(nd, 0), covered(nc, 0);
    std::vector<uint32_t> zbuf(nc, kZEmpty);
    const HostAtomicMin amin;
#pragma omp parallel for schedule(static)
    for (int i = 0; i < nd; ++i) register_project(p, i, pu.data(), pv.data(), pz.data());
    // Triangle rows touch used[] of their two depth rows: even rows first, then odd rows, so no two threads
    // write the same byte (the byte stores are then race-free without atomics).
    for (int parity = 0; parity < 2; ++parity) {
#pragma omp parallel for schedule(dynamic, 4)
        for (int r = parity; r < p.hd - 1; r += 2)
            for (int c = 0; c < p.wd - 1; ++c)
                register_quad(p, pu.data(), pv.data(), pz.data(), r, c, zbuf.data(), used.data(), amin);
    }
#pragma omp parallel for schedule(static)
    for (int64_t o = 0; o < nc; ++o) covered[o] = zbuf[o] != kZEmpty;
#pragma omp parallel for schedule(static)
    for (int i = 0; i < nd; ++i)
        register_splat(p, pu.data(), pv.data(), pz.data(), used.data(), covered.data(), i, zbuf.data(), amin);
#pragma omp parallel for schedule(static)
    for (int64_t o = 0; o < nc; ++o) out[o] = zbuf[o] == kZEmpty ? 0.f : bits_float(zbuf[o]);
}

}  // namespace pf
