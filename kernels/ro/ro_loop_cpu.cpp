// The RO iteration loop after the first ("mix") sweep (METHOD.md section 3): level schedule, rotating pixel
// offsets, search-size rule with beta smoothing, early stop on a converged level cycle, failure resets.
// It mirrors RandomizedOptimizer._loop in profusion_live/tracking/ro.py step for step (that
// loop is the fallback and the test oracle); each iteration is one ro_step_cpu call on points sampled by
// ro_sample_points_cpu. Running the loop here keeps ~12 Python round trips per frame (and the GIL) out of it.
// The schedule itself (ro_loop_advance / ro_loop_grid / ro_loop_record) is shared with CUDA (ro_step_impl.h).
#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <utility>
#include <vector>

#include "common/api.h"
#include "ro/ro_step_impl.h"

namespace pf {

RoLoopResult ro_loop_cpu(const RoLoopArgs& L) {
    RoLoopResult res{};
    RoLoopState S;
    const RoLoopParams& P = L.params;
    ro_loop_init(&S, L.pose, L.delta, L.fit, L.ok, P.s0);
    std::map<std::pair<int, int>, std::vector<float>> samples;  // (stride, v0) -> points, as FramePoints caches
    const auto t_start = std::chrono::steady_clock::now();
    while (ro_loop_advance(&S, L.n_levels, P.iterations, P.s0, P.early_stop, P.early_trans, P.early_rot_deg)) {
        if (P.budget_s > 0.0 && S.it >= P.budget_min_iterations &&
            std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count() >= P.budget_s) {
            res.budget_stop = true;
            break;
        }
        const int k_level = L.level_k[S.level];
        int stride, v0;
        ro_loop_grid(&S, L.level_stride[S.level], L.width, &stride, &v0);
        auto key = std::make_pair(stride, v0);
        auto found = samples.find(key);
        if (found == samples.end())
            found = samples
                        .emplace(key, ro_sample_points_cpu(L.depth, L.height, L.width, stride, v0, L.intr[0], L.intr[1],
                                                           L.intr[2], L.intr[3], L.depth_min, L.depth_max))
                        .first;
        const std::vector<float>& pts = found->second;
        const int64_t n = (int64_t)pts.size() / 3;
        RoStep st{};
        if (n > 0) {
            RoFitnessArgs fa = L.fitness;
            fa.points = pts.data();
            fa.n_points = n;
            fa.particles = L.sets[S.level] + (int64_t)(S.it % L.n_sets) * k_level * 6;
            fa.n_particles = k_level;
            st = ro_step_cpu(fa, S.s, S.pose, P.max_advantage, P.simd);
        }
        ro_loop_record(&S, &st, k_level, n);
    }
    std::copy(S.pose, S.pose + 16, res.pose);
    res.fit = S.fit;
    res.successes = S.successes;
    res.iterations = S.it;
    res.lookups = S.lookups;
    return res;
}

}  // namespace pf
