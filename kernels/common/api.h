// Torch-free C++ entry points of the CPU kernels (raw pointers). Implemented in */*_cpu.cpp,
// called from kernels/bindings.cpp after the tensor checks.
#pragma once
#include <cstdint>
#include <vector>

namespace pf {

// SIMD levels: 0 scalar, 1 AVX2(+FMA,F16C), 2 AVX-512 (F/BW/VL/DQ). Highest supported by this CPU.
int cpu_simd_max();
// Level used for simd = -1: cpu_simd_max() capped by env PROFUSION_SIMD_MAX (read at every call).
int cpu_simd_default();

struct RoFitnessArgs {
    const float* points;     // [N,3] camera frame
    int64_t n_points;
    const float* particles;  // [K,6]
    int64_t n_particles;
    const float* scale;      // [6]
    const float* pose;       // [16] row-major T_world_cam
    const float* ref_cam_world;  // [16] row-major T_cam_world of the reference camera
    const float* ref_intr;   // fx fy cx cy
    int ref_width, ref_height;
    const uint16_t* tsdf;    // float16 bits, bricked, nvox + 16 padding (sparse: pool of slots * 512 + 16)
    int dim[3];
    const float* geom;       // origin xyz, voxel size
    const int32_t* table = nullptr;  // sparse volume: pool slot of every brick of the window (common.h); nullptr: dense
    // Sparse volume, RO cache (see ro_fitness_cpu.cpp; CPU AVX2 / AVX-512 paths only, ignored elsewhere): a dense float16 copy of
    // the pool's TSDF over a box of the window, bricked like a dense grid of the box's dims; nullptr: none.
    // cache_box: the box's corner in window voxels (multiples of 8, may lie outside the window), then its dims.
    const uint16_t* cache = nullptr;
    int cache_box[6] = {0, 0, 0, 0, 0, 0};
};

// Writes sum[K] (float32) and count[K] (int32). simd must be <= cpu_simd_max().
void ro_fitness_cpu(const RoFitnessArgs& a, int simd, float* sum, int32_t* count);

// One RO iteration (METHOD.md section 3): fitness of every particle, advantage set, weighted mean delta,
// new pose (profusion_live.ops.RoStep). The kernel sees a.pose / a.scale (float32 copies); the update uses the
// double ones.
struct RoStep {
    double pose[16];   // new T_world_cam (row-major); the input pose when the iteration failed
    double fit;        // weighted fitness of the advantage set, or fitness of particle 0 when it failed
    bool ok;           // the advantage set was not empty
    double delta[6];   // |mean dt|, |mean quaternion vector part| (zeros when it failed)
    double fit0;       // fitness of particle 0 (the current pose)
    int32_t count0;    // points kept by particle 0
    int32_t n_better;  // size of the advantage set
};
RoStep ro_step_cpu(const RoFitnessArgs& a, const double* scale, const double* pose, int max_advantage, int simd);

// Usable pixels of one RO sub-grid (rows and columns v0, v0 + stride, ...; v0 >= 1) back-projected: [N*3].
std::vector<float> ro_sample_points_cpu(const float* depth, int height, int width, int stride, int v0, float fx,
                                        float fy, float cx, float cy, float depth_min, float depth_max);

// The schedule of the RO loop: the fields of profusion_live.ops.RoLoopParams, and the ro_loop op's arguments of
// the same names.
struct RoLoopParams {
    double s0;          // initial search size
    int iterations;     // iterations in all, the first sweep included (>= 1)
    bool early_stop;    // stop once a full level cycle moved less than early_trans / early_rot_deg
    double early_trans, early_rot_deg;
    int max_advantage;  // largest advantage set (>= 1)
    int simd;
    double budget_s = 0.0;          // > 0: stop once this many seconds have passed (live frame budget) ...
    int budget_min_iterations = 4;  // ... but not before this many iterations (first sweep + one level cycle)
};

// RO loop after the first sweep (see kernels/ro/ro_loop_cpu.cpp). fitness: reference camera, volume and
// grid fields (points / particles are set per iteration); sets[l]: [n_sets, level_k[l], 6] particles of level l.
struct RoLoopArgs {
    RoFitnessArgs fitness;
    const float* depth;
    int height, width;
    float intr[4];  // fx fy cx cy of the frame
    float depth_min, depth_max;
    int n_levels;
    const int* level_k;
    const int* level_stride;
    const float* const* sets;
    int n_sets;  // >= 1
    const double* pose;   // [16] pose after the first sweep
    const double* delta;  // [6] its |delta|
    double fit;
    bool ok;
    RoLoopParams params;
};
// The result of the RO loop (profusion_live.ops.RoLoopResult).
struct RoLoopResult {
    double pose[16];
    double fit;
    int successes;   // successful iterations in the loop (the first sweep not included)
    int iterations;  // iterations in all, the first sweep included
    int64_t lookups; // point lookups in the loop
    bool budget_stop;  // stopped by budget_s
};
RoLoopResult ro_loop_cpu(const RoLoopArgs& a);

struct IntegrateArgs {
    const float* depth;  // [H,W]
    int height, width;
    const uint8_t* color;  // [H,W,3] or nullptr
    const float* intr;     // fx fy cx cy
    const float* cam_world;  // [16] row-major T_cam_world
    uint16_t* tsdf;
    uint8_t* weight;
    uint8_t* rgb;
    int dim[3];
    const float* geom;
    float trunc;
    int max_weight;
    float depth_max;
    int mark_stride;
    int carve_stride = 0;  // > 0: free-space carving, rays of every carve_stride-th pixel
    const float* pix_weight = nullptr;  // [H,W] per-pixel weights in (0, 1] (integrate_voxel_ex); nullptr: 1
    int weight_units = 1;               // with pix_weight: stored weight units per full-weight observation
    bool deintegrate = false;           // subtract the frame's contribution (integrate_voxel_ex)
    const int32_t* table = nullptr;     // sparse volume: brick table (bricks mapped to slot 0 are not written)
    const int64_t* bricks = nullptr;    // the bricks to update (ascending, from integrate_mark_cpu); nullptr: mark here
    int64_t n_bricks = 0;
    // Sparse volume with an RO cache (RoFitnessArgs::cache; CPU only): every updated brick inside cache_box is
    // copied there (its 512 tsdf values) in the same parallel loop, so the cache stays equal to the pool.
    uint16_t* cache = nullptr;
    int cache_box[6] = {0, 0, 0, 0, 0, 0};
};

// Updates tsdf/weight/rgb in place; returns the touched bricks (ascending).
std::vector<int64_t> integrate_cpu(const IntegrateArgs& a);
// The bricks integrate_cpu would update (marking only: tsdf / weight / rgb / color are not read).
std::vector<int64_t> integrate_mark_cpu(const IntegrateArgs& a);

struct RefineArgs {
    const float* points;  // [N,3] camera frame
    int64_t n_points;
    const double* pose;   // [16] row-major T_world_cam
    const uint16_t* tsdf; // float16 bits, bricked, nvox + 16 padding
    int dim[3];
    const float* geom;    // origin xyz, voxel size
    float trunc;          // metres per tsdf unit
    float huber;          // Huber threshold (metres)
    const int32_t* table = nullptr;  // sparse volume: brick table (common.h); nullptr: dense
};

// Gauss-Newton terms of the dense point-to-TSDF refinement (kernels/refine/refine_impl.h):
// out[kRefinePacked] = H upper triangle (21, row-major), g (6), Huber cost, point count.
constexpr int kRefinePacked = 29;
void refine_accumulate_cpu(const RefineArgs& a, int simd, double* out);

}  // namespace pf
