// The RO loop after the first sweep on CUDA (as ro_loop_cpu.cpp): the schedule of ro_step_impl.h runs on the
// device, so a frame's iterations need no host round trip. Each iteration is a fixed sequence of 4 launches
// (schedule <<<1,1>>>, sampling <<<1,1024>>>, fitness <<<K_max,256>>>, update <<<1,1024>>>); every kernel
// returns at once when the loop has ended (early stop, iteration count, time budget), and the fitness blocks
// beyond the level's K return at once. That sequence is captured once into a CUDA graph and replayed per frame
// (PROFUSION_CUDA_GRAPH=0: plain launches). Raw device pointers only, no torch headers.
#include <cuda_runtime.h>

#include <cstdlib>
#include <cstring>
#include <mutex>
#include <vector>

#include "common/api_cuda.h"
#include "ro/ro_cuda.cuh"

namespace pf {
static_assert(kRoMaxLevelsCuda == kRoMaxLevels, "api_cuda.h and ro_step_impl.h disagree on the RO level limit");
namespace {

// Everything a captured graph depends on (compared bytewise; zero-filled first so padding compares equal).
struct LoopConfig {
    int device;
    const uint16_t* tsdf;
    const int32_t* table;  // brick table of a sparse volume (nullptr: dense)
    int dim[3];
    int ref_w, ref_h;
    int height, width;
    float intr[4];
    float depth_min, depth_max;
    const float* sets[kRoMaxLevels];
    int level_k[kRoMaxLevels];
    int level_stride[kRoMaxLevels];
    int n_levels, n_sets, k_max;
    int iterations, early_stop, max_advantage, budget_min_iterations;
    double early_trans, early_rot_deg, s0;
};

struct LoopCtl {
    RoLoopState S;
    int done, budget_stop, n_points, k, set_idx, stride, v0;
    double budget_s;
    unsigned long long t_start;
    float scale_f[6];
    float pose_f[16];
    RoStep step;
};

struct LoopDev {
    LoopConfig c;
    const float* depth;  // workspace copies of the per-call inputs
    const float* ref;    // ref_cam_world (16), ref_intr (4), geom (4)
    float* points;
    float* sums;
    int32_t* counts;
    LoopCtl* ctl;
};

__device__ __forceinline__ unsigned long long global_ns() {
    unsigned long long t;
    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
    return t;
}

__device__ __forceinline__ RoRef loop_ref(const LoopDev& d) {
    RoRef r;
    r.ref_cw = d.ref;
    r.ref_intr = d.ref + 16;
    r.geom = d.ref + 20;
    r.ref_w = d.c.ref_w;
    r.ref_h = d.c.ref_h;
    r.tsdf = d.c.tsdf;
    r.table = d.c.table;
    r.dim[0] = d.c.dim[0];
    r.dim[1] = d.c.dim[1];
    r.dim[2] = d.c.dim[2];
    return r;
}

__global__ void loop_init_kernel(LoopDev d, const double* pose, const double* delta, double fit, int ok,
                                 double budget_s) {
    LoopCtl* C = d.ctl;
    ro_loop_init(&C->S, pose, delta, fit, ok != 0, d.c.s0);
    C->done = 0;
    C->budget_stop = 0;
    C->n_points = 0;
    C->budget_s = budget_s;
    C->t_start = global_ns();
}

__global__ void loop_schedule_kernel(LoopDev d) {
    LoopCtl* C = d.ctl;
    if (C->done) return;
    const LoopConfig& c = d.c;
    if (!ro_loop_advance(&C->S, c.n_levels, c.iterations, c.s0, c.early_stop != 0, c.early_trans,
                         c.early_rot_deg)) {
        C->done = 1;
        return;
    }
    if (C->budget_s > 0.0 && C->S.it >= c.budget_min_iterations &&
        (double)(global_ns() - C->t_start) * 1e-9 >= C->budget_s) {
        C->budget_stop = 1;
        C->done = 1;
        return;
    }
    const int level = C->S.level;
    C->k = c.level_k[level];
    ro_loop_grid(&C->S, c.level_stride[level], c.width, &C->stride, &C->v0);
    C->set_idx = C->S.it % c.n_sets;
    for (int i = 0; i < 6; ++i) C->scale_f[i] = (float)C->S.s[i];
    for (int i = 0; i < 16; ++i) C->pose_f[i] = (float)C->S.pose[i];
}

__global__ void __launch_bounds__(kBlockThreads) loop_sample_kernel(LoopDev d) {
    LoopCtl* C = d.ctl;
    if (C->done) return;
    const LoopConfig& c = d.c;
    const int n = sample_block(d.depth, c.height, c.width, C->stride, C->v0, c.intr[0], c.intr[1], c.intr[2],
                               c.intr[3], c.depth_min, c.depth_max, d.points);
    if (threadIdx.x == 0) C->n_points = n;
}

__device__ __forceinline__ const float* loop_particles(const LoopDev& d, const LoopCtl* C) {
    const int level = C->S.level;
    const float* base = level == 0 ? d.c.sets[0] : level == 1 ? d.c.sets[1] : level == 2 ? d.c.sets[2]
                      : level == 3 ? d.c.sets[3] : level == 4 ? d.c.sets[4] : level == 5 ? d.c.sets[5]
                      : level == 6 ? d.c.sets[6] : d.c.sets[7];
    return base + (int64_t)C->set_idx * C->k * 6;
}

__global__ void __launch_bounds__(kFitThreads) loop_fitness_kernel(LoopDev d) {
    const LoopCtl* C = d.ctl;
    if (C->done || (int)blockIdx.x >= C->k || C->n_points == 0) return;  // uniform per block
    const int64_t k = blockIdx.x;
    fitness_block(loop_ref(d), loop_particles(d, C) + 6 * k, C->scale_f, C->pose_f, d.points, C->n_points,
                  d.sums + k, d.counts + k);
}

__global__ void __launch_bounds__(kStepThreads) loop_update_kernel(LoopDev d) {
    LoopCtl* C = d.ctl;
    if (C->done) return;
    const int n = C->n_points, k = C->k;
    __shared__ RoStep st;
    if (n > 0) update_block(d.sums, d.counts, k, loop_particles(d, C), C->S.s, C->S.pose, d.c.max_advantage, &st);
    if (threadIdx.x == 0) ro_loop_record(&C->S, &st, k, n);
}

__global__ void loop_result_kernel(LoopDev d, double* out) {
    const LoopCtl* C = d.ctl;
    RoLoopResult r;
    for (int i = 0; i < 16; ++i) r.pose[i] = C->S.pose[i];
    r.fit = C->S.fit;
    r.successes = C->S.successes;
    r.iterations = C->S.it;
    r.lookups = C->S.lookups;
    r.budget_stop = C->budget_stop != 0;
    ro_loop_pack(r, out);
}

void enqueue_iterations(const LoopDev& d, cudaStream_t s) {
    for (int i = 1; i < d.c.iterations; ++i) {
        loop_schedule_kernel<<<1, 1, 0, s>>>(d);
        loop_sample_kernel<<<1, kBlockThreads, 0, s>>>(d);
        loop_fitness_kernel<<<(unsigned)d.c.k_max, kFitThreads, 0, s>>>(d);
        loop_update_kernel<<<1, kStepThreads, 0, s>>>(d);
    }
}

struct Workspace {
    LoopConfig c;
    LoopDev d;
    void* mem = nullptr;
    cudaStream_t capture = nullptr;
    cudaGraphExec_t exec = nullptr;
    bool graph_failed = false;
};

std::mutex g_mutex;
std::vector<Workspace*> g_cache;  // most recently used last
constexpr size_t kMaxCached = 8;

void release(Workspace* w) {
    if (w->exec) cudaGraphExecDestroy(w->exec);
    if (w->capture) cudaStreamDestroy(w->capture);
    if (w->mem) cudaFree(w->mem);
    delete w;
}

size_t align256(size_t x) { return (x + 255) & ~(size_t)255; }

cudaError_t get_workspace(const LoopConfig& c, Workspace** out) {
    for (size_t i = 0; i < g_cache.size(); ++i) {
        if (std::memcmp(&g_cache[i]->c, &c, sizeof c) == 0) {
            Workspace* w = g_cache[i];
            g_cache.erase(g_cache.begin() + (long)i);
            g_cache.push_back(w);
            *out = w;
            return cudaSuccess;
        }
    }
    int min_stride = 1 << 30;
    for (int l = 0; l < c.n_levels; ++l) min_stride = c.level_stride[l] < min_stride ? c.level_stride[l] : min_stride;
    if (c.width != 640) {  // the stride scaling of ro_loop_grid can only shrink a stride to >= 1
        min_stride = (int)((double)min_stride * c.width / 640.0) - 1;
        if (min_stride < 1) min_stride = 1;
    }
    const size_t max_points = (size_t)(c.width / min_stride + 1) * (size_t)(c.height / min_stride + 1);
    const size_t o_depth = 0;
    const size_t o_ref = align256(o_depth + sizeof(float) * (size_t)c.width * c.height);
    const size_t o_pts = align256(o_ref + sizeof(float) * 24);
    const size_t o_sums = align256(o_pts + sizeof(float) * 3 * max_points);
    const size_t o_cnt = align256(o_sums + sizeof(float) * (size_t)c.k_max);
    const size_t o_ctl = align256(o_cnt + sizeof(int32_t) * (size_t)c.k_max);
    const size_t total = align256(o_ctl + sizeof(LoopCtl));
    Workspace* w = new Workspace();
    w->c = c;
    cudaError_t e = cudaMalloc(&w->mem, total);
    if (e == cudaSuccess) e = cudaStreamCreateWithFlags(&w->capture, cudaStreamNonBlocking);
    if (e != cudaSuccess) {
        release(w);
        return e;
    }
    char* base = static_cast<char*>(w->mem);
    w->d.c = c;
    w->d.depth = reinterpret_cast<float*>(base + o_depth);
    w->d.ref = reinterpret_cast<float*>(base + o_ref);
    w->d.points = reinterpret_cast<float*>(base + o_pts);
    w->d.sums = reinterpret_cast<float*>(base + o_sums);
    w->d.counts = reinterpret_cast<int32_t*>(base + o_cnt);
    w->d.ctl = reinterpret_cast<LoopCtl*>(base + o_ctl);
    if (g_cache.size() >= kMaxCached) {
        cudaDeviceSynchronize();  // the oldest workspace may still be in use by queued work
        release(g_cache.front());
        g_cache.erase(g_cache.begin());
    }
    g_cache.push_back(w);
    *out = w;
    return cudaSuccess;
}

bool graphs_enabled() {
    const char* env = std::getenv("PROFUSION_CUDA_GRAPH");
    return env == nullptr || std::strcmp(env, "0") != 0;
}

}  // namespace

cudaError_t ro_loop_cuda(const RoLoopArgs& L, double* out, cudaStream_t stream) {
    if (L.n_levels < 1 || L.n_levels > kRoMaxLevels || L.n_sets < 1) return cudaErrorInvalidValue;
    LoopConfig c;
    std::memset(&c, 0, sizeof c);
    cudaError_t e = cudaGetDevice(&c.device);
    if (e != cudaSuccess) return e;
    const RoFitnessArgs& f = L.fitness;
    c.tsdf = f.tsdf;
    c.table = f.table;
    for (int i = 0; i < 3; ++i) c.dim[i] = f.dim[i];
    c.ref_w = f.ref_width;
    c.ref_h = f.ref_height;
    c.height = L.height;
    c.width = L.width;
    for (int i = 0; i < 4; ++i) c.intr[i] = L.intr[i];
    c.depth_min = L.depth_min;
    c.depth_max = L.depth_max;
    c.n_levels = L.n_levels;
    c.n_sets = L.n_sets;
    c.k_max = 1;
    for (int l = 0; l < L.n_levels; ++l) {
        c.sets[l] = L.sets[l];
        c.level_k[l] = L.level_k[l];
        c.level_stride[l] = L.level_stride[l];
        c.k_max = L.level_k[l] > c.k_max ? L.level_k[l] : c.k_max;
    }
    const RoLoopParams& P = L.params;
    c.iterations = P.iterations;
    c.early_stop = P.early_stop ? 1 : 0;
    c.max_advantage = P.max_advantage;
    c.budget_min_iterations = P.budget_min_iterations;
    c.early_trans = P.early_trans;
    c.early_rot_deg = P.early_rot_deg;
    c.s0 = P.s0;

    std::lock_guard<std::mutex> lock(g_mutex);
    Workspace* w = nullptr;
    if ((e = get_workspace(c, &w)) != cudaSuccess) return e;
    const LoopDev& d = w->d;
    float* ref = const_cast<float*>(d.ref);
    cudaMemcpyAsync(const_cast<float*>(d.depth), L.depth, sizeof(float) * (size_t)L.width * L.height,
                    cudaMemcpyDeviceToDevice, stream);
    cudaMemcpyAsync(ref, f.ref_cam_world, sizeof(float) * 16, cudaMemcpyDeviceToDevice, stream);
    cudaMemcpyAsync(ref + 16, f.ref_intr, sizeof(float) * 4, cudaMemcpyDeviceToDevice, stream);
    cudaMemcpyAsync(ref + 20, f.geom, sizeof(float) * 4, cudaMemcpyDeviceToDevice, stream);
    loop_init_kernel<<<1, 1, 0, stream>>>(d, L.pose, L.delta, L.fit, L.ok ? 1 : 0, P.budget_s);
    if ((e = cudaGetLastError()) != cudaSuccess) return e;
    bool launched = false;
    if (graphs_enabled() && !w->graph_failed && P.iterations > 1) {
        if (w->exec == nullptr) {
            cudaGraph_t g = nullptr;
            e = cudaStreamBeginCapture(w->capture, cudaStreamCaptureModeThreadLocal);
            if (e == cudaSuccess) {
                enqueue_iterations(d, w->capture);
                e = cudaStreamEndCapture(w->capture, &g);
            }
            if (e == cudaSuccess) e = cudaGraphInstantiate(&w->exec, g, 0);
            if (g) cudaGraphDestroy(g);
            if (e != cudaSuccess) {  // fall back to plain launches for this workspace
                w->exec = nullptr;
                w->graph_failed = true;
                cudaGetLastError();
            }
        }
        if (w->exec != nullptr) {
            if ((e = cudaGraphLaunch(w->exec, stream)) != cudaSuccess) return e;
            launched = true;
        }
    }
    if (!launched) enqueue_iterations(d, stream);
    loop_result_kernel<<<1, 1, 0, stream>>>(d, out);
    return cudaGetLastError();
}

}  // namespace pf
