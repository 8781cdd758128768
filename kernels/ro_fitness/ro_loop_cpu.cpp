// The RO iteration loop after the first ("mix") sweep (METHOD.md section 3): level schedule, rotating pixel
// offsets, search-size rule with beta smoothing, early stop on a converged level cycle, failure resets.
// It mirrors RandomizedOptimizer._loop in profusion_live/tracking/ro.py step for step (that
// loop is the fallback and the test oracle); each iteration is one ro_iterate_cpu call on points sampled by
// ro_sample_points_cpu. Running the loop here keeps ~12 Python round trips per frame (and the GIL) out of it.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <utility>
#include <vector>

#include "common/api.h"

namespace pf {

namespace {

// FramePoints.sample's stride scaling for images not 640 pixels wide (Python round = half to even).
void scaled_grid(int width, int stride, int offset, int* stride_out, int* v0_out) {
    if (width != 640) {
        const int s_eff = std::max(1, (int)std::nearbyint((double)stride * width / 640.0));
        offset = (offset % stride) * s_eff / stride;
        stride = s_eff;
    }
    const int o = offset % stride;
    *stride_out = stride;
    *v0_out = o >= 1 ? o : o + stride;
}

}  // namespace

RoLoopResult ro_loop_cpu(const RoLoopArgs& L) {
    RoLoopResult res{};
    std::copy(L.pose, L.pose + 16, res.pose);
    double pose[16], cycle[16], delta[6], s[6], s_prev[6];
    std::copy(L.pose, L.pose + 16, pose);
    std::copy(L.pose, L.pose + 16, cycle);
    std::copy(L.delta, L.delta + 6, delta);
    for (int i = 0; i < 6; ++i) s[i] = s_prev[i] = L.s0;
    double fit = L.fit;
    bool ok = L.ok, prev_ok = false;
    int level = 0, offset = 5, it = 1, successes = 0;
    int64_t lookups = 0;
    std::map<std::pair<int, int>, std::vector<float>> samples;  // (stride, v0) -> points, as FramePoints caches
    const auto t_start = std::chrono::steady_clock::now();
    while (true) {
        // Search-size rule and level schedule after every iteration.
        double a[6], an = 0.0;
        for (int i = 0; i < 6; ++i) {
            a[i] = delta[i] + 1e-3;
            an += a[i] * a[i];
        }
        an = std::sqrt(an);
        for (int i = 0; i < 6; ++i) {
            const double s_new = L.s0 * fit * a[i] / an + 1e-3;
            s[i] = (ok && prev_ok) ? 0.9 * s_new + 0.1 * s_prev[i] : s_new;
        }
        prev_ok = ok;
        std::copy(s, s + 6, s_prev);
        if (ok) {
            if (L.early_stop && level == L.n_levels - 1) {
                double mt = 0.0, tr = 0.0;
                for (int r = 0; r < 3; ++r) {
                    const double d = pose[r * 4 + 3] - cycle[r * 4 + 3];
                    mt += d * d;
                    for (int c = 0; c < 3; ++c) tr += pose[r * 4 + c] * cycle[r * 4 + c];  // trace(R Rc^T)
                }
                const double cang = std::min(1.0, std::max(-1.0, (tr - 1.0) / 2.0));
                const double mr = std::acos(cang) * (180.0 / M_PI);
                if (std::sqrt(mt) < L.early_trans && mr < L.early_rot_deg) break;
            }
            level = (level + 1) % L.n_levels;
            if (level == 0) std::copy(pose, pose + 16, cycle);
        } else {
            level = 0;
            std::copy(pose, pose + 16, cycle);
        }
        if (it >= L.iterations) break;
        if (L.budget_s > 0.0 && it >= L.budget_min_iterations &&
            std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count() >= L.budget_s) {
            res.budget_stop = true;
            break;
        }
        const int k_level = L.level_k[level], stride_level = L.level_stride[level];
        offset = stride_level > 0 ? (offset + 5) % stride_level : 0;
        int stride, v0;
        scaled_grid(L.width, stride_level, offset, &stride, &v0);
        auto key = std::make_pair(stride, v0);
        auto found = samples.find(key);
        if (found == samples.end())
            found = samples
                        .emplace(key, ro_sample_points_cpu(L.depth, L.height, L.width, stride, v0, L.intr[0], L.intr[1],
                                                           L.intr[2], L.intr[3], L.depth_min, L.depth_max))
                        .first;
        const std::vector<float>& pts = found->second;
        const int64_t n = (int64_t)pts.size() / 3;
        if (n == 0) {
            ok = false;
            for (double& d : delta) d = 0.0;
            ++it;
            continue;
        }
        const int set_idx = it % L.n_sets;
        RoFitnessArgs fa = L.fitness;
        fa.points = pts.data();
        fa.n_points = n;
        fa.particles = L.sets[level] + (int64_t)set_idx * k_level * 6;
        fa.n_particles = k_level;
        const RoStep st = ro_iterate_cpu(fa, s, pose, L.max_advantage, L.simd);
        lookups += (int64_t)k_level * n;
        std::copy(st.pose, st.pose + 16, pose);
        fit = st.fit;
        ok = st.ok;
        std::copy(st.delta, st.delta + 6, delta);
        successes += ok ? 1 : 0;
        ++it;
    }
    std::copy(pose, pose + 16, res.pose);
    res.fit = fit;
    res.successes = successes;
    res.iterations = it;
    res.lookups = lookups;
    return res;
}

}  // namespace pf
