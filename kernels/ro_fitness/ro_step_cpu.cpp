// One RO iteration on the CPU (METHOD.md section 3): the fitness kernel, then the advantage set and the
// weighted mean delta in double precision, exactly as ro_step in
// profusion_live/ops/_reference.py (the Python step is the test oracle; results agree to ~1e-15, the
// difference being numpy's pairwise summation). Fusing both saves ~20 small numpy calls per iteration.
#include <algorithm>
#include <cmath>
#include <vector>

#include "common/api.h"
#include "common/common.h"

namespace pf {

RoStep ro_iterate_cpu(const RoFitnessArgs& a0, const double* scale, const double* pose, int max_advantage,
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
    for (int64_t k = 0; k < K; ++k) fit[k] = counts[k] > 0 ? (double)sums[k] / (double)counts[k] : 1.0;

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
        const float* P = a.particles + 6 * k;
        double q[3], n2 = 0.0;
        for (int j = 0; j < 3; ++j) {
            q[j] = (double)P[3 + j] * scale[3 + j];
            n2 += q[j] * q[j];
        }
        if (n2 > 1.0) {
            const double inv = std::sqrt(n2);
            for (double& v : q) v /= inv;
            n2 = 1.0;
        }
        for (int j = 0; j < 3; ++j) {
            dt[j] += w * ((double)P[j] * scale[j]);
            qv[j] += w * q[j];
        }
        qw += w * std::sqrt(std::max(0.0, 1.0 - n2));
        wsum += w;
        wfit += w * fit[k];
        ++n;
    }
    r.n_better = n;
    if (n == 0) return r;
    double q[4] = {qv[0] / wsum, qv[1] / wsum, qv[2] / wsum, qw / wsum};
    const double qn = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (double& v : q) v /= qn;
    const double dtm[3] = {dt[0] / wsum, dt[1] / wsum, dt[2] / wsum};
    double dR[9];
    quat_to_rot_d(q[0], q[1], q[2], q[3], dR);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            r.pose[i * 4 + j] = dR[i * 3 + 0] * pose[0 * 4 + j] + dR[i * 3 + 1] * pose[1 * 4 + j] +
                                dR[i * 3 + 2] * pose[2 * 4 + j];
        r.pose[i * 4 + 3] = pose[i * 4 + 3] + dtm[i];
    }
    r.pose[12] = r.pose[13] = r.pose[14] = 0.0;
    r.pose[15] = 1.0;
    r.ok = true;
    r.fit = wfit / wsum;
    for (int j = 0; j < 3; ++j) {
        r.delta[j] = std::fabs(dtm[j]);
        r.delta[3 + j] = std::fabs(q[j]);
    }
    return r;
}

}  // namespace pf
