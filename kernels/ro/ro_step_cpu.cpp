// One RO iteration on the CPU (METHOD.md section 3): the fitness kernel, then the advantage set and the
// weighted mean delta in double precision, exactly as ro_update in
// profusion_live/ops/_reference.py (the Python step is the test oracle; results agree to ~1e-15, the
// difference being numpy's pairwise summation). Fusing both saves ~20 small numpy calls per iteration.
#include <algorithm>
#include <cmath>
#include <vector>

#include "common/api.h"
#include "common/common.h"
#include "ro/ro_step_impl.h"

namespace pf {

RoStep ro_step_cpu(const RoFitnessArgs& a0, const double* scale, const double* pose, int max_advantage,
                      int simd) {
    RoFitnessArgs a = a0;
    float scale_f[6], pose_f[16];
    for (int i = 0; i < 6; ++i) scale_f[i] = (float)scale[i];
    for (int i = 0; i < 16; ++i) pose_f[i] = (float)pose[i];
    a.scale = scale_f;
    a.pose = pose_f;
    const int64_t K = a.n_particles;
    thread_local std::vector<float> sums;
    thread_local std::vector<int32_t> counts;
    thread_local std::vector<double> fit;
    sums.resize((size_t)K);
    counts.resize((size_t)K);
    fit.resize((size_t)K);
    ro_fitness_cpu(a, simd, sums.data(), counts.data());
    for (int64_t k = 0; k < K; ++k) fit[k] = ro_fit_value(sums[k], counts[k]);

    RoStep r{};
    std::copy(pose, pose + 16, r.pose);
    if (K == 0) {
        r.fit = r.fit0 = 1.0;
        return r;
    }
    const double f0 = fit[0];
    const double half_c0 = (double)counts[0] / 2.0;
    r.fit0 = f0;
    r.count0 = counts[0];
    r.fit = f0;
    // Advantage set: the first max_advantage improving particles in set order, keeping enough points.
    double wsum = 0.0, wfit = 0.0, dt[3] = {0, 0, 0}, qv[3] = {0, 0, 0}, qw = 0.0;
    int n = 0;
    for (int64_t k = 1; k < K && n < max_advantage; ++k) {
        if (!(fit[k] < f0) || !((double)counts[k] > half_c0)) continue;
        const double w = f0 - fit[k];
        double pdt[3], pq[3], pqw;
        ro_particle_delta(a.particles + 6 * k, scale, pdt, pq, &pqw);
        for (int j = 0; j < 3; ++j) {
            dt[j] += w * pdt[j];
            qv[j] += w * pq[j];
        }
        qw += w * pqw;
        wsum += w;
        wfit += w * fit[k];
        ++n;
    }
    r.n_better = n;
    if (n == 0) return r;
    ro_apply_update(pose, wsum, dt, qv, qw, wfit, &r);
    return r;
}

}  // namespace pf
