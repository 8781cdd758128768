// RO update and loop schedule bodies (METHOD.md section 3), written once for the CPU (ro_step_cpu.cpp,
// ro_loop_cpu.cpp) and CUDA (ro_cuda.cuh). They mirror ro_update in profusion_live/ops/_reference.py and
// RandomizedOptimizer._loop in profusion_live/tracking/ro.py (the Python code is the oracle). All in double precision.
#pragma once
#include "common/api.h"
#include "common/common.h"

namespace pf {

constexpr int kRoMaxLevels = 8;

// The packed float64 outputs of the ro_step and ro_loop ops, written here only (CPU bindings and CUDA kernels)
// and decoded by RoStep.unpack / RoLoopResult.unpack in profusion_live/ops/structs.py.
constexpr int kRoStepPacked = 27;  // pose (16, row-major), fit, ok, |delta| (6), fit0, count0, n_better
constexpr int kRoLoopPacked = 21;  // pose (16, row-major), fit, successes, iterations, lookups, budget stop

PF_HOST_DEVICE inline void ro_step_pack(const RoStep& st, double* o) {
    for (int i = 0; i < 16; ++i) o[i] = st.pose[i];
    o[16] = st.fit;
    o[17] = st.ok ? 1.0 : 0.0;
    for (int i = 0; i < 6; ++i) o[18 + i] = st.delta[i];
    o[24] = st.fit0;
    o[25] = (double)st.count0;
    o[26] = (double)st.n_better;
}

PF_HOST_DEVICE inline void ro_loop_pack(const RoLoopResult& r, double* o) {
    for (int i = 0; i < 16; ++i) o[i] = r.pose[i];
    o[16] = r.fit;
    o[17] = (double)r.successes;
    o[18] = (double)r.iterations;
    o[19] = (double)r.lookups;
    o[20] = r.budget_stop ? 1.0 : 0.0;
}

// Mean |tsdf| of one particle (1.0 when it keeps no point).
PF_HOST_DEVICE PF_INLINE double ro_fit_value(float sum, int32_t count) {
    return count > 0 ? (double)sum / (double)count : 1.0;
}

// Particle P (6 floats) scaled: translation dt[3], unit-quaternion vector part q[3] (renormalised when
// |q| > 1) and its scalar part *qw.
PF_HOST_DEVICE PF_INLINE void ro_particle_delta(const float* P, const double* scale, double* dt, double* q,
                                                double* qw) {
    double n2 = 0.0;
    for (int j = 0; j < 3; ++j) {
        q[j] = (double)P[3 + j] * scale[3 + j];
        n2 += q[j] * q[j];
    }
    if (n2 > 1.0) {
        const double inv = sqrt(n2);
        for (int j = 0; j < 3; ++j) q[j] /= inv;
        n2 = 1.0;
    }
    for (int j = 0; j < 3; ++j) dt[j] = (double)P[j] * scale[j];
    *qw = sqrt(fmax(0.0, 1.0 - n2));
}

// The new pose from the weighted sums of the advantage set (wsum > 0): r->pose, fit, ok, delta.
PF_HOST_DEVICE inline void ro_apply_update(const double* pose, double wsum, const double* dt, const double* qv,
                                           double qw, double wfit, RoStep* r) {
    double q[4] = {qv[0] / wsum, qv[1] / wsum, qv[2] / wsum, qw / wsum};
    const double qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int j = 0; j < 4; ++j) q[j] /= qn;
    const double dtm[3] = {dt[0] / wsum, dt[1] / wsum, dt[2] / wsum};
    double dR[9];
    quat_to_rot_d(q[0], q[1], q[2], q[3], dR);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            r->pose[i * 4 + j] = dR[i * 3 + 0] * pose[0 * 4 + j] + dR[i * 3 + 1] * pose[1 * 4 + j] +
                                 dR[i * 3 + 2] * pose[2 * 4 + j];
        r->pose[i * 4 + 3] = pose[i * 4 + 3] + dtm[i];
    }
    r->pose[12] = r->pose[13] = r->pose[14] = 0.0;
    r->pose[15] = 1.0;
    r->ok = true;
    r->fit = wfit / wsum;
    for (int j = 0; j < 3; ++j) {
        r->delta[j] = fabs(dtm[j]);
        r->delta[3 + j] = fabs(q[j]);
    }
}

// State of the RO loop after the first sweep (RandomizedOptimizer._loop's locals).
struct RoLoopState {
    double pose[16], cycle[16], delta[6], s[6], s_prev[6];
    double fit;
    int ok, prev_ok, level, offset, it, successes;
    int64_t lookups;
};

PF_HOST_DEVICE inline void ro_loop_init(RoLoopState* S, const double* pose, const double* delta, double fit, bool ok,
                                        double s0) {
    for (int i = 0; i < 16; ++i) S->pose[i] = S->cycle[i] = pose[i];
    for (int i = 0; i < 6; ++i) {
        S->delta[i] = delta[i];
        S->s[i] = S->s_prev[i] = s0;
    }
    S->fit = fit;
    S->ok = ok ? 1 : 0;
    S->prev_ok = 0;
    S->level = 0;
    S->offset = 5;
    S->it = 1;
    S->successes = 0;
    S->lookups = 0;
}

// Search-size rule and level schedule after an iteration. Returns false when the loop ends here: a
// converged level cycle (early stop) or the iteration count reached.
PF_HOST_DEVICE inline bool ro_loop_advance(RoLoopState* S, int n_levels, int iterations, double s0, bool early_stop,
                                           double early_trans, double early_rot_deg) {
    double a[6], an = 0.0;
    for (int i = 0; i < 6; ++i) {
        a[i] = S->delta[i] + 1e-3;
        an += a[i] * a[i];
    }
    an = sqrt(an);
    for (int i = 0; i < 6; ++i) {
        const double s_new = s0 * S->fit * a[i] / an + 1e-3;
        S->s[i] = (S->ok && S->prev_ok) ? 0.9 * s_new + 0.1 * S->s_prev[i] : s_new;
    }
    S->prev_ok = S->ok;
    for (int i = 0; i < 6; ++i) S->s_prev[i] = S->s[i];
    if (S->ok) {
        if (early_stop && S->level == n_levels - 1) {
            double mt = 0.0, tr = 0.0;
            for (int r = 0; r < 3; ++r) {
                const double d = S->pose[r * 4 + 3] - S->cycle[r * 4 + 3];
                mt += d * d;
                for (int c = 0; c < 3; ++c) tr += S->pose[r * 4 + c] * S->cycle[r * 4 + c];  // trace(R Rc^T)
            }
            const double cang = fmin(1.0, fmax(-1.0, (tr - 1.0) / 2.0));
            const double mr = acos(cang) * (180.0 / 3.14159265358979323846);
            if (sqrt(mt) < early_trans && mr < early_rot_deg) return false;
        }
        S->level = (S->level + 1) % n_levels;
        if (S->level == 0)
            for (int i = 0; i < 16; ++i) S->cycle[i] = S->pose[i];
    } else {
        S->level = 0;
        for (int i = 0; i < 16; ++i) S->cycle[i] = S->pose[i];
    }
    return S->it < iterations;
}

// Pixel grid of the next iteration: rotates the offset, then FramePoints.sample's stride scaling for images
// not 640 pixels wide (Python round = half to even = nearbyint in the default rounding mode).
PF_HOST_DEVICE inline void ro_loop_grid(RoLoopState* S, int stride_level, int width, int* stride_out, int* v0_out) {
    S->offset = stride_level > 0 ? (S->offset + 5) % stride_level : 0;
    int stride = stride_level, offset = S->offset;
    if (width != 640) {
        const double se = nearbyint((double)stride * width / 640.0);
        const int s_eff = se > 1.0 ? (int)se : 1;
        offset = (offset % stride) * s_eff / stride;
        stride = s_eff;
    }
    const int o = offset % stride;
    *stride_out = stride;
    *v0_out = o >= 1 ? o : o + stride;
}

// Records an iteration's result (n_points == 0: no points on this grid, a failed iteration).
PF_HOST_DEVICE inline void ro_loop_record(RoLoopState* S, const RoStep* st, int64_t n_particles, int64_t n_points) {
    if (n_points == 0) {
        S->ok = 0;
        for (int i = 0; i < 6; ++i) S->delta[i] = 0.0;
        ++S->it;
        return;
    }
    S->lookups += n_particles * n_points;
    for (int i = 0; i < 16; ++i) S->pose[i] = st->pose[i];
    S->fit = st->fit;
    S->ok = st->ok ? 1 : 0;
    for (int i = 0; i < 6; ++i) S->delta[i] = st->delta[i];
    S->successes += S->ok;
    ++S->it;
}

}  // namespace pf
