// Torch op registration for profusion_live._C. The only translation unit that includes torch headers;
// the kernels themselves (kernels/*/*_cpu.cpp) are torch-free and take raw pointers.
#include <Python.h>
#include <torch/library.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>

#include <sys/mman.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <algorithm>
#include <tuple>
#include <vector>

#include "common/api.h"
#include "common/op_args.h"
#include "register/register_api.h"
#include "ro/ro_step_impl.h"

namespace {

using at::Tensor;
using pf_ops::check_t;
using pf_ops::OptTensor;

const at::Device kCPU(at::kCPU);

// The simd argument of the CPU ops: a known level this CPU supports.
void check_simd(int64_t simd) {
    pf_ops::check_simd(simd);
    TORCH_CHECK(simd <= pf::cpu_simd_max(), "simd level ", simd, " is not supported by this CPU (max ",
                pf::cpu_simd_max(), ")");
}

std::tuple<Tensor, Tensor> ro_fitness(const Tensor& points, const Tensor& particles, const Tensor& scale,
                                      const Tensor& pose, const Tensor& ref_cam_world, const Tensor& ref_intr,
                                      int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x,
                                      int64_t dim_y, int64_t dim_z, const Tensor& geom, int64_t simd,
                                      const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    pf_ops::RoFitnessOpArgs P;
    pf_ops::pack_ro_fitness(P, points, particles, scale, pose, at::kFloat, ref_cam_world, ref_intr, ref_width,
                            ref_height, tsdf, dim_x, dim_y, dim_z, geom, simd, kCPU, table, cache, cache_box);
    check_simd(simd);
    const int64_t K = P.a.n_particles;
    Tensor sum = at::empty({K}, points.options());
    Tensor count = at::empty({K}, points.options().dtype(at::kInt));
    pf::ro_fitness_cpu(P.a, (int)simd, sum.data_ptr<float>(), count.data_ptr<int32_t>());
    return {sum, count};
}

// One RO iteration: fitness of every particle + the update (see kernels/ro/ro_step_cpu.cpp).
// scale: float64 [6]; pose: float64 [4,4]. Returns float64 [kRoStepPacked] (ro_step_pack).
Tensor ro_step(const Tensor& points, const Tensor& particles, const Tensor& scale, const Tensor& pose,
               const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
               const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
               int64_t max_advantage, int64_t simd, const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    pf_ops::RoFitnessOpArgs P;
    pf_ops::pack_ro_fitness(P, points, particles, scale, pose, at::kDouble, ref_cam_world, ref_intr, ref_width,
                            ref_height, tsdf, dim_x, dim_y, dim_z, geom, simd, kCPU, table, cache, cache_box);
    TORCH_CHECK(max_advantage >= 1, "max_advantage must be >= 1, got ", max_advantage);
    check_simd(simd);
    const pf::RoStep r = pf::ro_step_cpu(P.a, P.scale64, P.pose64, (int)max_advantage, (int)simd);
    Tensor out = at::empty({pf::kRoStepPacked}, scale.options());
    pf::ro_step_pack(r, out.data_ptr<double>());
    return out;
}

Tensor ro_sample_points(const Tensor& depth, int64_t stride, int64_t v0, double fx, double fy, double cx, double cy,
                        double depth_min, double depth_max) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", kCPU);
    TORCH_CHECK(stride >= 1 && v0 >= 1, "stride and v0 must be >= 1, got ", stride, ", ", v0);
    const Tensor d = depth.contiguous();
    std::vector<float> pts = pf::ro_sample_points_cpu(d.data_ptr<float>(), (int)d.size(0), (int)d.size(1), (int)stride,
                                                      (int)v0, (float)fx, (float)fy, (float)cx, (float)cy,
                                                      (float)depth_min, (float)depth_max);
    Tensor out = at::empty({(int64_t)pts.size() / 3, 3}, depth.options());
    if (!pts.empty()) std::memcpy(out.data_ptr<float>(), pts.data(), pts.size() * sizeof(float));
    return out;
}

// The RO loop after the first sweep (kernels/ro/ro_loop_cpu.cpp). sets[l]: float32 [n_sets, K_l, 6];
// pose float64 [4,4], delta float64 [6]; the schedule s0 .. budget_min_iterations = pf::RoLoopParams.
// Returns float64 [kRoLoopPacked] (ro_loop_pack).
Tensor ro_loop(const Tensor& depth, double fx, double fy, double cx, double cy, double depth_min, double depth_max,
               at::TensorList sets, at::IntArrayRef strides, const Tensor& pose, const Tensor& delta, double fit,
               bool ok, const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
               const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom, double s0,
               int64_t iterations, bool early_stop, double early_trans, double early_rot_deg,
               int64_t max_advantage, int64_t simd, double budget_s, int64_t budget_min_iterations,
               const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    pf_ops::RoLoopOpArgs P;
    pf_ops::pack_ro_loop(P, depth, fx, fy, cx, cy, depth_min, depth_max, sets, strides, pose, delta, fit, ok,
                         ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom, s0,
                         iterations, early_stop, early_trans, early_rot_deg, max_advantage, simd, budget_s,
                         budget_min_iterations, kCPU, pf::kRoMaxLevels, table, cache, cache_box);
    check_simd(simd);
    const pf::RoLoopResult r = pf::ro_loop_cpu(P.L);
    Tensor out = at::empty({pf::kRoLoopPacked}, pose.options());
    pf::ro_loop_pack(r, out.data_ptr<double>());
    return out;
}

// extra: pix_weight / weight_units / deintegrate of integrate_ex (nullptr: plain integration).
Tensor integrate_impl(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world,
                 Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                 const Tensor& geom, double trunc, int64_t max_weight, double depth_max, int64_t mark_stride,
                 int64_t carve_stride, const pf::IntegrateArgs* extra, const OptTensor& table,
                 const OptTensor& bricks, const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    pf_ops::IntegrateOpArgs P;
    pf_ops::pack_integrate(P, depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                           max_weight, depth_max, mark_stride, kCPU, table, bricks);
    pf_ops::set_ro_cache(P.a, cache, cache_box, kCPU);
    TORCH_CHECK(carve_stride >= 0, "carve_stride must be >= 0 (0 = no carving), got ", carve_stride);
    pf::IntegrateArgs& a = P.a;
    if (extra != nullptr) {
        a.pix_weight = extra->pix_weight;
        a.weight_units = extra->weight_units;
        a.deintegrate = extra->deintegrate;
    }
    a.carve_stride = (int)carve_stride;
    std::vector<int64_t> touched = pf::integrate_cpu(a);
    Tensor out = at::empty({(int64_t)touched.size()}, depth.options().dtype(at::kLong));
    if (!touched.empty()) memcpy(out.data_ptr<int64_t>(), touched.data(), touched.size() * sizeof(int64_t));
    return out;
}

Tensor integrate(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world,
                 Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                 const Tensor& geom, double trunc, int64_t max_weight, double depth_max, int64_t mark_stride,
                 int64_t carve_stride, const OptTensor& table, const OptTensor& bricks, const OptTensor& cache,
                 at::OptionalIntArrayRef cache_box) {
    return integrate_impl(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                          max_weight, depth_max, mark_stride, carve_stride, nullptr, table, bricks, cache, cache_box);
}

// The bricks integrate would update for this frame (ascending), reading no volume: a sparse volume allocates
// their pool slots, then integrates them (integrate(..., table, bricks)).
Tensor integrate_mark(const Tensor& depth, const Tensor& intr, const Tensor& cam_world, int64_t dim_x, int64_t dim_y,
                      int64_t dim_z, const Tensor& geom, double trunc, double depth_max, int64_t mark_stride,
                      int64_t carve_stride) {
    Tensor keep[4];
    const pf::IntegrateArgs a = pf_ops::pack_integrate_mark(keep, depth, intr, cam_world, dim_x, dim_y, dim_z, geom,
                                                            trunc, depth_max, mark_stride, carve_stride, kCPU);
    std::vector<int64_t> touched = pf::integrate_mark_cpu(a);
    Tensor out = at::empty({(int64_t)touched.size()}, depth.options().dtype(at::kLong));
    if (!touched.empty()) memcpy(out.data_ptr<int64_t>(), touched.data(), touched.size() * sizeof(int64_t));
    return out;
}

// integrate with per-pixel weights (pix_weight [H,W] float32, or empty: all 1) and/or de-integration
// (kernels/integrate/integrate_impl.h, integrate_voxel_ex). Same arguments as integrate otherwise.
Tensor integrate_ex(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world,
                    Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                    const Tensor& geom, double trunc, int64_t max_weight, double depth_max, int64_t mark_stride,
                    const Tensor& pix_weight, int64_t weight_units, bool deintegrate, const OptTensor& table,
                    const OptTensor& bricks, const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", kCPU);
    const bool has_pw = pix_weight.numel() > 0;
    if (has_pw) check_t(pix_weight, "pix_weight", at::kFloat, {depth.size(0), depth.size(1)}, "HxW (matching depth)",
                        kCPU);
    TORCH_CHECK(weight_units >= 1 && weight_units <= 255, "weight_units must be in [1, 255], got ", weight_units);
    const Tensor pw = has_pw ? pix_weight.contiguous() : pix_weight;
    pf::IntegrateArgs extra;
    extra.pix_weight = has_pw ? pw.data_ptr<float>() : nullptr;
    extra.weight_units = (int)weight_units;
    extra.deintegrate = deintegrate;
    return integrate_impl(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                          max_weight, depth_max, mark_stride, 0, &extra, table, bricks, cache, cache_box);
}

// Gauss-Newton terms of the dense refinement (kernels/refine/): pose float64 [4,4] T_world_cam.
// Returns float64 [kRefinePacked]: H upper triangle (21, row-major), g (6), Huber cost, point count (decoded by
// RefineTerms.unpack in profusion_live/ops/structs.py).
Tensor refine_accumulate(const Tensor& points, const Tensor& pose, const Tensor& tsdf, int64_t dim_x, int64_t dim_y,
                         int64_t dim_z, const Tensor& geom, double trunc, double huber, int64_t simd,
                         const OptTensor& table) {
    check_t(points, "points", at::kFloat, {-1, 3}, "[N,3]", kCPU);
    check_t(pose, "pose", at::kDouble, {4, 4}, "[4,4]", kCPU);
    const int32_t* tb = pf_ops::check_volume(tsdf, dim_x, dim_y, dim_z, geom, kCPU, table);
    TORCH_CHECK(std::isfinite(trunc) && trunc > 0 && huber > 0, "trunc and huber must be > 0 (trunc finite), got ",
                trunc, ", ", huber);
    check_simd(simd);
    const Tensor pts = points.contiguous(), po = pose.contiguous(), ge = geom.contiguous();
    pf::RefineArgs a;
    a.points = pts.data_ptr<float>();
    a.n_points = pts.size(0);
    a.pose = po.data_ptr<double>();
    a.tsdf = reinterpret_cast<const uint16_t*>(tsdf.data_ptr<at::Half>());
    pf_ops::set_dims(dim_x, dim_y, dim_z, a.dim);
    a.geom = ge.data_ptr<float>();
    a.trunc = (float)trunc;
    a.huber = (float)huber;
    a.table = tb;
    Tensor out = at::empty({pf::kRefinePacked}, pose.options());
    pf::refine_accumulate_cpu(a, (int)simd, out.data_ptr<double>());
    return out;
}

int64_t cpu_simd_level() { return pf::cpu_simd_max(); }

#ifdef PF_WITH_CUDA
bool cuda_built() { return true; }  // the CUDA implementations are registered by kernels/bindings_cuda.cpp
#else
bool cuda_built() { return false; }

// A build without CUDA (CppExtension) registers this for every op under the CUDA key, so that a CUDA tensor
// gets one clear line instead of the dispatcher's list of backends.
void no_cuda(const c10::OperatorHandle& op, torch::jit::Stack*) {
    TORCH_CHECK(false, op.schema().name(), ": profusion_live._C was built without CUDA; rebuild it where torch has "
                "CUDA and nvcc is installed (PROFUSION_CUDA=1 pip install --no-build-isolation -e .) or run on the "
                "CPU (--device cpu)");
}
#endif

// madvise(MADV_HUGEPAGE) on the page-aligned interior of a CPU tensor's storage. Call it on a freshly
// allocated (torch.empty) volume before filling it: the gathers of ro_fitness then miss the TLB far less
// (measured 1.1-1.6x). Returns false where the kernel refuses (THP disabled) or the tensor is too small.
bool advise_hugepage(const Tensor& t) {
    TORCH_CHECK(t.device().is_cpu(), "advise_hugepage needs a CPU tensor");
    const uintptr_t page = 2u << 20;
    const uintptr_t lo = reinterpret_cast<uintptr_t>(t.data_ptr());
    const uintptr_t hi = lo + (uintptr_t)(t.numel() * t.element_size());
    const uintptr_t a0 = (lo + page - 1) & ~(page - 1), a1 = hi & ~(page - 1);
    if (a1 <= a0) return false;
    return madvise(reinterpret_cast<void*>(a0), a1 - a0, MADV_HUGEPAGE) == 0;
}

// Software depth -> colour registration (kernels/register/). depth: [Hd,Wd] float32 metres (pinhole);
// depth_intr / color_intr: [4] fx fy cx cy; T_color_depth: [4,4] float32. Returns [Hc,Wc] float32 metres.
Tensor register_depth(const Tensor& depth, const Tensor& depth_intr, const Tensor& T_color_depth,
                      const Tensor& color_intr, int64_t color_width, int64_t color_height, double max_rel_jump,
                      int64_t max_extent) {
    Tensor keep[1];
    const pf::RegisterParams p = pf_ops::pack_register(keep, depth, depth_intr, T_color_depth, color_intr,
                                                       color_width, color_height, max_rel_jump, max_extent, kCPU);
    Tensor out = at::empty({color_height, color_width}, depth.options());
    pf::register_depth_cpu(p, out.data_ptr<float>());
    return out;
}

}  // namespace

TORCH_LIBRARY(profusion, m) {
    m.def("ro_fitness(Tensor points, Tensor particles, Tensor scale, Tensor pose, Tensor ref_cam_world, "
          "Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, int dim_z, "
          "Tensor geom, int simd, Tensor? table=None, Tensor? cache=None, int[]? cache_box=None) -> (Tensor, Tensor)");
    m.def("ro_step(Tensor points, Tensor particles, Tensor scale, Tensor pose, "
          "Tensor ref_cam_world, Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, "
          "int dim_z, Tensor geom, int max_advantage, int simd, Tensor? table=None, Tensor? cache=None, "
          "int[]? cache_box=None) -> Tensor");
    m.def("ro_sample_points(Tensor depth, int stride, int v0, float fx, float fy, float cx, float cy, "
          "float depth_min, float depth_max) -> Tensor");
    m.def("ro_loop(Tensor depth, float fx, float fy, float cx, float cy, float depth_min, float depth_max, "
          "Tensor[] sets, int[] strides, Tensor pose, Tensor delta, float fit, bool ok, Tensor ref_cam_world, "
          "Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, int dim_z, "
          "Tensor geom, float s0, int iterations, bool early_stop, float early_trans, float early_rot_deg, "
          "int max_advantage, int simd, float budget_s, int budget_min_iterations, Tensor? table=None, "
          "Tensor? cache=None, int[]? cache_box=None) -> Tensor");
    m.def("integrate(Tensor depth, Tensor color, Tensor intr, Tensor cam_world, Tensor(a!) tsdf, "
          "Tensor(b!) weight, Tensor(c!) rgb, int dim_x, int dim_y, int dim_z, Tensor geom, float trunc, "
          "int max_weight, float depth_max, int mark_stride, int carve_stride=0, Tensor? table=None, "
          "Tensor? bricks=None, Tensor(d!)? cache=None, int[]? cache_box=None) -> Tensor");
    m.def("integrate_mark(Tensor depth, Tensor intr, Tensor cam_world, int dim_x, int dim_y, int dim_z, Tensor geom, "
          "float trunc, float depth_max, int mark_stride, int carve_stride=0) -> Tensor");
    m.def("integrate_ex(Tensor depth, Tensor color, Tensor intr, Tensor cam_world, Tensor(a!) tsdf, "
          "Tensor(b!) weight, Tensor(c!) rgb, int dim_x, int dim_y, int dim_z, Tensor geom, float trunc, "
          "int max_weight, float depth_max, int mark_stride, Tensor pix_weight, int weight_units, "
          "bool deintegrate, Tensor? table=None, Tensor? bricks=None, Tensor(d!)? cache=None, "
          "int[]? cache_box=None) -> Tensor");
    m.def("refine_accumulate(Tensor points, Tensor pose, Tensor tsdf, int dim_x, int dim_y, int dim_z, Tensor geom, "
          "float trunc, float huber, int simd, Tensor? table=None) -> Tensor");
    m.def("cpu_simd_level() -> int", &cpu_simd_level);
    m.def("advise_hugepage(Tensor t) -> bool", &advise_hugepage);
    m.def("register_depth(Tensor depth, Tensor depth_intr, Tensor T_color_depth, Tensor color_intr, "
          "int color_width, int color_height, float max_rel_jump, int max_extent) -> Tensor");
    m.def("cuda_built() -> bool", &cuda_built);
}

TORCH_LIBRARY_IMPL(profusion, CPU, m) {
    m.impl("ro_fitness", &ro_fitness);
    m.impl("ro_step", &ro_step);
    m.impl("ro_sample_points", &ro_sample_points);
    m.impl("ro_loop", &ro_loop);
    m.impl("integrate", &integrate);
    m.impl("integrate_mark", &integrate_mark);
    m.impl("refine_accumulate", &refine_accumulate);
    m.impl("integrate_ex", &integrate_ex);
    m.impl("register_depth", &register_depth);
}

#ifndef PF_WITH_CUDA
TORCH_LIBRARY_IMPL(profusion, CUDA, m) {
    for (const char* op :
         {"ro_fitness", "ro_step", "ro_sample_points", "ro_loop", "integrate", "integrate_mark", "register_depth",
          "integrate_ex", "refine_accumulate"})
        m.impl(op, torch::CppFunction::makeFromBoxedFunction<&no_cuda>());
}
#endif

// Importing profusion_live._C registers torch.ops.profusion.* (static initialisers above).
static struct PyModuleDef pf_module = {PyModuleDef_HEAD_INIT, "_C",
                                       "profusion_live kernels; ops are registered under torch.ops.profusion",
                                       -1, nullptr};
PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&pf_module); }
