// CUDA implementations of the torch.ops.profusion ops: tensor checks, then the torch-free launchers of
// kernels/*/*_cuda.cu on the current CUDA stream. Compiled only in the CUDA build (setup.py: CUDAExtension,
// -DPF_WITH_CUDA); the op schemas are defined once in kernels/bindings.cpp. Tensors stay on their device:
// outputs are allocated there and nothing is copied to the host, except the data-dependent sizes of
// ro_sample_points and integrate (one int each). The `simd` argument of the RO ops is ignored on CUDA.
#include <torch/library.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <cuda_runtime_api.h>

#include <algorithm>
#include <cstdint>
#include <vector>

#include "common/api_cuda.h"
#include "common/op_args.h"
#include "register/register_cuda_api.h"
#include "ro/ro_step_impl.h"

namespace {

using at::Tensor;

void check_launch(cudaError_t e, const char* op) {
    TORCH_CHECK(e == cudaSuccess, "profusion::", op, ": CUDA launch failed: ", cudaGetErrorString(e));
}

using pf_ops::check_t;
using pf_ops::OptTensor;

cudaStream_t stream_of(const at::Device& dev) { return c10::cuda::getCurrentCUDAStream(dev.index()).stream(); }

std::tuple<Tensor, Tensor> ro_fitness(const Tensor& points, const Tensor& particles, const Tensor& scale,
                                      const Tensor& pose, const Tensor& ref_cam_world, const Tensor& ref_intr,
                                      int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x,
                                      int64_t dim_y, int64_t dim_z, const Tensor& geom, int64_t simd,
                                      const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    const at::Device dev = points.device();
    const c10::cuda::CUDAGuard guard(dev);
    pf_ops::RoFitnessOpArgs P;
    pf_ops::pack_ro_fitness(P, points, particles, scale, pose, at::kFloat, ref_cam_world, ref_intr, ref_width,
                            ref_height, tsdf, dim_x, dim_y, dim_z, geom, simd, dev, table, cache, cache_box);
    const int64_t K = P.a.n_particles;
    Tensor sum = at::empty({K}, points.options());
    Tensor count = at::empty({K}, points.options().dtype(at::kInt));
    check_launch(pf::ro_fitness_cuda(P.a, sum.data_ptr<float>(), count.data_ptr<int32_t>(), stream_of(dev)),
                 "ro_fitness");
    return {sum, count};
}

Tensor ro_step(const Tensor& points, const Tensor& particles, const Tensor& scale, const Tensor& pose,
               const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
               const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
               int64_t max_advantage, int64_t simd, const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    const at::Device dev = points.device();
    const c10::cuda::CUDAGuard guard(dev);
    pf_ops::RoFitnessOpArgs P;
    pf_ops::pack_ro_fitness(P, points, particles, scale, pose, at::kDouble, ref_cam_world, ref_intr, ref_width,
                            ref_height, tsdf, dim_x, dim_y, dim_z, geom, simd, dev, table, cache, cache_box);
    TORCH_CHECK(max_advantage >= 1, "max_advantage must be >= 1, got ", max_advantage);
    const int64_t K = P.a.n_particles;
    Tensor sf = at::empty({K + 22}, points.options());
    Tensor si = at::empty({K}, points.options().dtype(at::kInt));
    Tensor out = at::empty({pf::kRoStepPacked}, scale.options());
    check_launch(pf::ro_step_cuda(P.a, P.scale64, P.pose64, (int)max_advantage, sf.data_ptr<float>(),
                                  si.data_ptr<int32_t>(), out.data_ptr<double>(), stream_of(dev)),
                 "ro_step");
    return out;
}

Tensor ro_sample_points(const Tensor& depth, int64_t stride, int64_t v0, double fx, double fy, double cx, double cy,
                        double depth_min, double depth_max) {
    const at::Device dev = depth.device();
    const c10::cuda::CUDAGuard guard(dev);
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    TORCH_CHECK(stride >= 1 && v0 >= 1, "stride and v0 must be >= 1, got ", stride, ", ", v0);
    const Tensor d = depth.contiguous();
    const int H = (int)d.size(0), W = (int)d.size(1);
    const int64_t cap = pf::ro_sample_capacity(H, W, (int)stride, (int)v0);
    Tensor out = at::empty({cap, 3}, depth.options());
    Tensor n = at::empty({1}, depth.options().dtype(at::kInt));
    check_launch(pf::ro_sample_points_cuda(d.data_ptr<float>(), H, W, (int)stride, (int)v0, (float)fx, (float)fy,
                                           (float)cx, (float)cy, (float)depth_min, (float)depth_max,
                                           out.data_ptr<float>(), n.data_ptr<int32_t>(), stream_of(dev)),
                 "ro_sample_points");
    const int64_t n_host = n.item<int32_t>();  // the one host sync: the point count is data-dependent
    return out.narrow(0, 0, n_host);
}

Tensor ro_loop(const Tensor& depth, double fx, double fy, double cx, double cy, double depth_min, double depth_max,
               at::TensorList sets, at::IntArrayRef strides, const Tensor& pose, const Tensor& delta, double fit,
               bool ok, const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
               const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom, double s0,
               int64_t iterations, bool early_stop, double early_trans, double early_rot_deg,
               int64_t max_advantage, int64_t simd, double budget_s, int64_t budget_min_iterations,
               const OptTensor& table,
               const OptTensor& cache, at::OptionalIntArrayRef cache_box) {
    const at::Device dev = depth.device();
    const c10::cuda::CUDAGuard guard(dev);
    pf_ops::RoLoopOpArgs P;
    pf_ops::pack_ro_loop(P, depth, fx, fy, cx, cy, depth_min, depth_max, sets, strides, pose, delta, fit, ok,
                         ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom, s0,
                         iterations, early_stop, early_trans, early_rot_deg, max_advantage, simd, budget_s,
                         budget_min_iterations, dev, pf::kRoMaxLevelsCuda, table, cache, cache_box);
    Tensor out = at::empty({pf::kRoLoopPacked}, pose.options());
    check_launch(pf::ro_loop_cuda(P.L, out.data_ptr<double>(), stream_of(dev)), "ro_loop");
    return out;
}

Tensor integrate(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world, Tensor& tsdf,
                 Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
                 double trunc, int64_t max_weight, double depth_max, int64_t mark_stride, int64_t carve_stride,
                 const OptTensor& table, const OptTensor& bricks, const OptTensor& cache,
                 at::OptionalIntArrayRef cache_box) {
    const at::Device dev = depth.device();
    TORCH_CHECK(!cache.has_value(), "integrate: the RO cache is a CPU volume's (pass cache=None on CUDA)");
    TORCH_CHECK(carve_stride == 0, "free-space carving (carve_stride > 0) runs on the CPU only; use --device cpu");
    const c10::cuda::CUDAGuard guard(dev);
    pf_ops::IntegrateOpArgs P;
    pf_ops::pack_integrate(P, depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                           max_weight, depth_max, mark_stride, dev, table, bricks);
    Tensor scratch = at::empty({(int64_t)pf::integrate_scratch_bytes(P.a.dim)}, depth.options().dtype(at::kByte));
    if (bricks.has_value()) {  // marked by integrate_mark and allocated by the caller
        check_launch(pf::integrate_cuda(P.a, scratch.data_ptr(), nullptr, nullptr, stream_of(dev)), "integrate");
        return P.keep[5];
    }
    const int64_t nb = dim_x * dim_y * dim_z / 512;
    Tensor touched = at::empty({nb}, depth.options().dtype(at::kLong));
    Tensor n = at::empty({1}, depth.options().dtype(at::kLong));
    check_launch(pf::integrate_cuda(P.a, scratch.data_ptr(), touched.data_ptr<int64_t>(), n.data_ptr<int64_t>(),
                                    stream_of(dev)),
                 "integrate");
    const int64_t n_host = n.item<int64_t>();  // the one host sync: the touched-brick count is data-dependent
    return touched.narrow(0, 0, n_host);
}

// The bricks integrate updates for this frame (ascending), reading no volume (see bindings.cpp).
Tensor integrate_mark(const Tensor& depth, const Tensor& intr, const Tensor& cam_world, int64_t dim_x, int64_t dim_y,
                      int64_t dim_z, const Tensor& geom, double trunc, double depth_max, int64_t mark_stride,
                      int64_t carve_stride) {
    const at::Device dev = depth.device();
    TORCH_CHECK(carve_stride == 0, "free-space carving (carve_stride > 0) runs on the CPU only; use --device cpu");
    const c10::cuda::CUDAGuard guard(dev);
    Tensor keep[4];
    const pf::IntegrateArgs a = pf_ops::pack_integrate_mark(keep, depth, intr, cam_world, dim_x, dim_y, dim_z, geom,
                                                            trunc, depth_max, mark_stride, carve_stride, dev);
    const int64_t nb = dim_x * dim_y * dim_z / 512;
    Tensor scratch = at::empty({(int64_t)pf::integrate_scratch_bytes(a.dim)}, depth.options().dtype(at::kByte));
    Tensor touched = at::empty({nb}, depth.options().dtype(at::kLong));
    Tensor n = at::empty({1}, depth.options().dtype(at::kLong));
    check_launch(pf::integrate_mark_cuda(a, scratch.data_ptr(), touched.data_ptr<int64_t>(), n.data_ptr<int64_t>(),
                                         stream_of(dev)),
                 "integrate_mark");
    const int64_t n_host = n.item<int64_t>();  // the one host sync: the touched-brick count is data-dependent
    return touched.narrow(0, 0, n_host);
}

// Depth -> colour registration (kernels/register/): the depth stays on the GPU; the 24 floats of intrinsics and
// T_color_depth are read on the host (one small copy) to fill the kernel parameters.
Tensor register_depth(const Tensor& depth, const Tensor& depth_intr, const Tensor& T_color_depth,
                      const Tensor& color_intr, int64_t color_width, int64_t color_height, double max_rel_jump,
                      int64_t max_extent) {
    const at::Device dev = depth.device();
    const c10::cuda::CUDAGuard guard(dev);
    Tensor keep[1];
    const pf::RegisterParams p = pf_ops::pack_register(keep, depth, depth_intr, T_color_depth, color_intr,
                                                       color_width, color_height, max_rel_jump, max_extent, dev);
    Tensor out = at::empty({color_height, color_width}, depth.options());
    Tensor scratch = at::empty({(int64_t)pf::register_scratch_bytes(p.hd, p.wd, p.hc, p.wc)},
                               depth.options().dtype(at::kByte));
    check_launch(pf::register_depth_cuda(p, scratch.data_ptr(), out.data_ptr<float>(), stream_of(dev)),
                 "register_depth");
    return out;
}

}  // namespace

// Ops with a CPU body only so far (weighted / de-integration, the dense refinement): one clear line on CUDA.
void cpu_only(const c10::OperatorHandle& op, torch::jit::Stack*) {
    TORCH_CHECK(false, op.schema().name(), ": has no CUDA body yet; run it on CPU tensors (--device cpu)");
}

TORCH_LIBRARY_IMPL(profusion, CUDA, m) {
    m.impl("integrate_ex", torch::CppFunction::makeFromBoxedFunction<&cpu_only>());
    m.impl("refine_accumulate", torch::CppFunction::makeFromBoxedFunction<&cpu_only>());
    m.impl("ro_fitness", &ro_fitness);
    m.impl("ro_step", &ro_step);
    m.impl("ro_sample_points", &ro_sample_points);
    m.impl("ro_loop", &ro_loop);
    m.impl("integrate", &integrate);
    m.impl("integrate_mark", &integrate_mark);
    m.impl("register_depth", &register_depth);
}
