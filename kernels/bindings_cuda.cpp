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
#include "register/register_cuda_api.h"

namespace {

using at::Tensor;

void check_launch(cudaError_t e, const char* op) {
    TORCH_CHECK(e == cudaSuccess, "profusion::", op, ": CUDA launch failed: ", cudaGetErrorString(e));
}

// dtype, shape (-1 = any) and device of one argument.
void check_t(const Tensor& t, const char* name, at::ScalarType st, std::initializer_list<int64_t> shape,
             const char* what, const at::Device& dev) {
    bool ok = t.scalar_type() == st && t.device() == dev && t.dim() == (int64_t)shape.size();
    if (ok) {
        int i = 0;
        for (int64_t s : shape) {
            if (s >= 0 && t.size(i) != s) ok = false;
            ++i;
        }
    }
    TORCH_CHECK(ok, name, " must be ", what, " ", st, " on ", dev, ", got ", t.scalar_type(), " ", t.sizes(), " on ",
                t.device());
}

using OptTensor = c10::optional<Tensor>;

// As check_volume in bindings.cpp: returns the brick table of a sparse volume (nullptr: dense) and the number of
// voxels the tsdf stores in *nvox_out (the grid's, or the pool's).
const int32_t* check_volume(const Tensor& tsdf, int64_t dx, int64_t dy, int64_t dz, const Tensor& geom,
                            const at::Device& dev, const OptTensor& table = c10::nullopt,
                            int64_t* nvox_out = nullptr) {
    TORCH_CHECK(dx > 0 && dy > 0 && dz > 0 && dx % 8 == 0 && dy % 8 == 0 && dz % 8 == 0,
                "volume dims must be positive multiples of 8, got ", dx, "x", dy, "x", dz);
    const int64_t nvox = dx * dy * dz;
    check_t(geom, "geom", at::kFloat, {4}, "[4] (origin xyz, voxel size)", dev);
    if (!table.has_value()) {
        TORCH_CHECK(nvox < (int64_t(1) << 31) - 64, "volume too large for int32 voxel indices: ", nvox);
        TORCH_CHECK(tsdf.scalar_type() == at::kHalf && tsdf.dim() == 1 && tsdf.size(0) == nvox + 16 &&
                        tsdf.is_contiguous() && tsdf.device() == dev,
                    "tsdf must be a contiguous 1-D float16 tensor of length nvox + 16 = ", nvox + 16, " on ", dev,
                    ", got ", tsdf.scalar_type(), " ", tsdf.sizes(), " on ", tsdf.device());
        if (nvox_out) *nvox_out = nvox;
        return nullptr;
    }
    const int64_t nb = nvox / 512;
    TORCH_CHECK(nb < (int64_t(1) << 31) - 64, "sparse volume window too large: ", dx, "x", dy, "x", dz);
    check_t(*table, "table", at::kInt, {nb}, "[bricks of the window]", dev);
    TORCH_CHECK(table->is_contiguous(), "table must be contiguous");
    const int64_t pool = tsdf.size(0) - 16;
    TORCH_CHECK(tsdf.scalar_type() == at::kHalf && tsdf.dim() == 1 && pool >= 512 && pool % 512 == 0 &&
                    pool < (int64_t(1) << 31) - 64 && tsdf.is_contiguous() && tsdf.device() == dev,
                "tsdf of a sparse volume must be a contiguous 1-D float16 tensor of slots * 512 + 16 values on ", dev,
                ", got ", tsdf.scalar_type(), " ", tsdf.sizes(), " on ", tsdf.device());
    if (nvox_out) *nvox_out = pool;
    return table->data_ptr<int32_t>();
}

// Reference camera and volume of the RO ops (contiguous copies kept alive in keep[]).
void set_ref_and_volume(pf::RoFitnessArgs& a, Tensor* keep, const Tensor& ref_cam_world, const Tensor& ref_intr,
                        int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x, int64_t dim_y,
                        int64_t dim_z, const Tensor& geom, const at::Device& dev, const OptTensor& table) {
    check_t(ref_cam_world, "ref_cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    check_t(ref_intr, "ref_intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    TORCH_CHECK(ref_width > 0 && ref_height > 0, "ref_width/ref_height must be positive, got ", ref_width, "x",
                ref_height);
    a.table = check_volume(tsdf, dim_x, dim_y, dim_z, geom, dev, table);
    keep[0] = ref_cam_world.contiguous();
    keep[1] = ref_intr.contiguous();
    keep[2] = geom.contiguous();
    a.ref_cam_world = keep[0].data_ptr<float>();
    a.ref_intr = keep[1].data_ptr<float>();
    a.ref_width = (int)ref_width;
    a.ref_height = (int)ref_height;
    a.tsdf = reinterpret_cast<const uint16_t*>(tsdf.data_ptr<at::Half>());
    a.dim[0] = (int)dim_x;
    a.dim[1] = (int)dim_y;
    a.dim[2] = (int)dim_z;
    a.geom = keep[2].data_ptr<float>();
}

void check_simd(int64_t simd) {
    TORCH_CHECK(simd >= -1 && simd <= 2, "simd must be -1 (auto), 0 (scalar), 1 (avx2) or 2 (avx512), got ", simd);
}

cudaStream_t stream_of(const at::Device& dev) { return c10::cuda::getCurrentCUDAStream(dev.index()).stream(); }

std::tuple<Tensor, Tensor> ro_fitness(const Tensor& points, const Tensor& particles, const Tensor& scale,
                                      const Tensor& pose, const Tensor& ref_cam_world, const Tensor& ref_intr,
                                      int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x,
                                      int64_t dim_y, int64_t dim_z, const Tensor& geom, int64_t simd,
                                      const OptTensor& table) {
    const at::Device dev = points.device();
    const c10::cuda::CUDAGuard guard(dev);
    check_t(points, "points", at::kFloat, {-1, 3}, "[N,3]", dev);
    check_t(particles, "particles", at::kFloat, {-1, 6}, "[K,6]", dev);
    check_t(scale, "scale", at::kFloat, {6}, "[6]", dev);
    check_t(pose, "pose", at::kFloat, {4, 4}, "[4,4]", dev);
    check_simd(simd);
    pf::RoFitnessArgs a;
    Tensor keep[3];
    set_ref_and_volume(a, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom, dev,
                       table);
    const Tensor pts = points.contiguous(), par = particles.contiguous(), sc = scale.contiguous(),
                 po = pose.contiguous();
    const int64_t K = par.size(0);
    Tensor sum = at::empty({K}, points.options());
    Tensor count = at::empty({K}, points.options().dtype(at::kInt));
    a.points = pts.data_ptr<float>();
    a.n_points = pts.size(0);
    a.particles = par.data_ptr<float>();
    a.n_particles = K;
    a.scale = sc.data_ptr<float>();
    a.pose = po.data_ptr<float>();
    check_launch(pf::ro_fitness_cuda(a, sum.data_ptr<float>(), count.data_ptr<int32_t>(), stream_of(dev)),
                 "ro_fitness");
    return {sum, count};
}

Tensor ro_iterate(const Tensor& points, const Tensor& particles, const Tensor& scale, const Tensor& pose,
                  const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
                  const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
                  int64_t max_advantage, int64_t simd, const OptTensor& table) {
    const at::Device dev = points.device();
    const c10::cuda::CUDAGuard guard(dev);
    check_t(points, "points", at::kFloat, {-1, 3}, "[N,3]", dev);
    check_t(particles, "particles", at::kFloat, {-1, 6}, "[K,6]", dev);
    check_t(scale, "scale", at::kDouble, {6}, "[6]", dev);
    check_t(pose, "pose", at::kDouble, {4, 4}, "[4,4]", dev);
    TORCH_CHECK(max_advantage >= 1, "max_advantage must be >= 1, got ", max_advantage);
    check_simd(simd);
    pf::RoFitnessArgs a;
    Tensor keep[3];
    set_ref_and_volume(a, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom, dev,
                       table);
    const Tensor pts = points.contiguous(), par = particles.contiguous(), sc = scale.contiguous(),
                 po = pose.contiguous();
    const int64_t K = par.size(0);
    a.points = pts.data_ptr<float>();
    a.n_points = pts.size(0);
    a.particles = par.data_ptr<float>();
    a.n_particles = K;
    Tensor sf = at::empty({K + 22}, points.options());
    Tensor si = at::empty({K}, points.options().dtype(at::kInt));
    Tensor out = at::empty({27}, scale.options());
    check_launch(pf::ro_iterate_cuda(a, sc.data_ptr<double>(), po.data_ptr<double>(), (int)max_advantage,
                                     sf.data_ptr<float>(), si.data_ptr<int32_t>(), out.data_ptr<double>(),
                                     stream_of(dev)),
                 "ro_iterate");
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
               const OptTensor& table) {
    const at::Device dev = depth.device();
    const c10::cuda::CUDAGuard guard(dev);
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    TORCH_CHECK(!sets.empty() && sets.size() == strides.size(), "sets and strides must be non-empty and match");
    TORCH_CHECK((int)sets.size() <= pf::kRoMaxLevelsCuda, "at most ", pf::kRoMaxLevelsCuda, " RO levels on CUDA, got ",
                sets.size());
    const int64_t n_sets = sets[0].size(0);
    std::vector<Tensor> sc;
    std::vector<const float*> set_ptrs;
    std::vector<int> ks, ss;
    for (size_t l = 0; l < sets.size(); ++l) {
        const Tensor& t = sets[l];
        TORCH_CHECK(t.scalar_type() == at::kFloat && t.dim() == 3 && t.size(2) == 6 && t.size(0) == n_sets &&
                        t.size(1) >= 1 && t.device() == dev,
                    "sets[", l, "] must be float32 [n_sets, K, 6] on ", dev, ", got ", t.scalar_type(), " ", t.sizes(),
                    " on ", t.device());
        TORCH_CHECK(strides[l] >= 1, "level strides must be >= 1, got ", strides[l]);
        sc.push_back(t.contiguous());
        set_ptrs.push_back(sc.back().data_ptr<float>());
        ks.push_back((int)t.size(1));
        ss.push_back((int)strides[l]);
    }
    check_t(pose, "pose", at::kDouble, {4, 4}, "[4,4]", dev);
    check_t(delta, "delta", at::kDouble, {6}, "[6]", dev);
    pf::RoLoopArgs L;
    Tensor keep[3];
    set_ref_and_volume(L.fitness, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z,
                       geom, dev, table);
    TORCH_CHECK(max_advantage >= 1 && iterations >= 1, "max_advantage and iterations must be >= 1");
    check_simd(simd);
    const Tensor d = depth.contiguous(), po = pose.contiguous(), de = delta.contiguous();
    L.depth = d.data_ptr<float>();
    L.height = (int)d.size(0);
    L.width = (int)d.size(1);
    L.intr[0] = (float)fx;
    L.intr[1] = (float)fy;
    L.intr[2] = (float)cx;
    L.intr[3] = (float)cy;
    L.depth_min = (float)depth_min;
    L.depth_max = (float)depth_max;
    L.n_levels = (int)sets.size();
    L.level_k = ks.data();
    L.level_stride = ss.data();
    L.sets = set_ptrs.data();
    L.n_sets = (int)n_sets;
    L.pose = po.data_ptr<double>();
    L.delta = de.data_ptr<double>();
    L.fit = fit;
    L.ok = ok;
    L.s0 = s0;
    L.iterations = (int)iterations;
    L.early_stop = early_stop;
    L.early_trans = early_trans;
    L.early_rot_deg = early_rot_deg;
    L.max_advantage = (int)max_advantage;
    L.simd = (int)simd;
    L.budget_s = budget_s;
    L.budget_min_iterations = (int)budget_min_iterations;
    Tensor out = at::empty({21}, pose.options());
    check_launch(pf::ro_loop_cuda(L, out.data_ptr<double>(), stream_of(dev)), "ro_loop");
    return out;
}

Tensor integrate(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world, Tensor& tsdf,
                 Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
                 double trunc, int64_t max_weight, double depth_max, int64_t mark_stride, int64_t carve_stride,
                 const OptTensor& table, const OptTensor& bricks) {
    const at::Device dev = depth.device();
    TORCH_CHECK(carve_stride == 0, "free-space carving (carve_stride > 0) runs on the CPU only; use --device cpu");
    const c10::cuda::CUDAGuard guard(dev);
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    const int64_t H = depth.size(0), W = depth.size(1);
    const bool has_color = color.numel() > 0;
    if (has_color) check_t(color, "color", at::kByte, {H, W, 3}, "HxWx3 (matching depth, or empty)", dev);
    check_t(intr, "intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(cam_world, "cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    int64_t nvox = 0;
    const int32_t* tb = check_volume(tsdf, dim_x, dim_y, dim_z, geom, dev, table, &nvox);
    TORCH_CHECK(weight.scalar_type() == at::kByte && weight.dim() == 1 && weight.size(0) == nvox &&
                    weight.is_contiguous() && weight.device() == dev,
                "weight must be a contiguous uint8 tensor [nvox=", nvox, "] on ", dev, ", got ", weight.scalar_type(),
                " ", weight.sizes(), " on ", weight.device());
    TORCH_CHECK(rgb.scalar_type() == at::kByte && rgb.dim() == 2 && rgb.size(0) == nvox && rgb.size(1) == 3 &&
                    rgb.is_contiguous() && rgb.device() == dev,
                "rgb must be a contiguous uint8 tensor [nvox, 3] on ", dev, ", got ", rgb.scalar_type(), " ",
                rgb.sizes(), " on ", rgb.device());
    TORCH_CHECK(trunc > 0, "trunc must be > 0, got ", trunc);
    TORCH_CHECK(max_weight >= 1 && max_weight <= 255, "max_weight must be in [1, 255], got ", max_weight);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    const Tensor d = depth.contiguous(), in = intr.contiguous(), cw = cam_world.contiguous(), ge = geom.contiguous();
    const Tensor col = has_color ? color.contiguous() : color;
    pf::IntegrateArgs a;
    a.depth = d.data_ptr<float>();
    a.height = (int)H;
    a.width = (int)W;
    a.color = has_color ? col.data_ptr<uint8_t>() : nullptr;
    a.intr = in.data_ptr<float>();
    a.cam_world = cw.data_ptr<float>();
    a.tsdf = reinterpret_cast<uint16_t*>(tsdf.data_ptr<at::Half>());
    a.weight = weight.data_ptr<uint8_t>();
    a.rgb = rgb.data_ptr<uint8_t>();
    a.dim[0] = (int)dim_x;
    a.dim[1] = (int)dim_y;
    a.dim[2] = (int)dim_z;
    a.geom = ge.data_ptr<float>();
    a.trunc = (float)trunc;
    a.max_weight = (int)max_weight;
    a.depth_max = (float)depth_max;
    a.mark_stride = (int)mark_stride;
    a.table = tb;
    Tensor scratch = at::empty({(int64_t)pf::integrate_scratch_bytes(a.dim)}, depth.options().dtype(at::kByte));
    if (bricks.has_value()) {  // marked by integrate_mark and allocated by the caller
        check_t(*bricks, "bricks", at::kLong, {-1}, "[n] brick ids", dev);
        const Tensor br = bricks->contiguous();
        a.bricks = br.data_ptr<int64_t>();
        a.n_bricks = br.numel();
        check_launch(pf::integrate_cuda(a, scratch.data_ptr(), nullptr, nullptr, stream_of(dev)), "integrate");
        return br;
    }
    const int64_t nb = dim_x * dim_y * dim_z / 512;
    Tensor touched = at::empty({nb}, depth.options().dtype(at::kLong));
    Tensor n = at::empty({1}, depth.options().dtype(at::kLong));
    check_launch(pf::integrate_cuda(a, scratch.data_ptr(), touched.data_ptr<int64_t>(), n.data_ptr<int64_t>(),
                                    stream_of(dev)),
                 "integrate");
    const int64_t n_host = n.item<int64_t>();  // the one host sync: the touched-brick count is data-dependent
    return touched.narrow(0, 0, n_host);
}

// The bricks integrate updates for this frame (ascending), no volume read (see bindings.cpp).
Tensor integrate_mark(const Tensor& depth, const Tensor& intr, const Tensor& cam_world, int64_t dim_x, int64_t dim_y,
                      int64_t dim_z, const Tensor& geom, double trunc, double depth_max, int64_t mark_stride,
                      int64_t carve_stride) {
    const at::Device dev = depth.device();
    TORCH_CHECK(carve_stride == 0, "free-space carving (carve_stride > 0) runs on the CPU only; use --device cpu");
    const c10::cuda::CUDAGuard guard(dev);
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    check_t(intr, "intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(cam_world, "cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    check_t(geom, "geom", at::kFloat, {4}, "[4] (origin xyz, voxel size)", dev);
    TORCH_CHECK(dim_x > 0 && dim_y > 0 && dim_z > 0 && dim_x % 8 == 0 && dim_y % 8 == 0 && dim_z % 8 == 0 &&
                    dim_x * dim_y * dim_z / 512 < (int64_t(1) << 31) - 64,
                "volume dims must be positive multiples of 8 (< 2^31 bricks), got ", dim_x, "x", dim_y, "x", dim_z);
    TORCH_CHECK(trunc > 0, "trunc must be > 0, got ", trunc);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    const Tensor d = depth.contiguous(), in = intr.contiguous(), cw = cam_world.contiguous(), ge = geom.contiguous();
    pf::IntegrateArgs a;
    a.depth = d.data_ptr<float>();
    a.height = (int)d.size(0);
    a.width = (int)d.size(1);
    a.color = nullptr;
    a.intr = in.data_ptr<float>();
    a.cam_world = cw.data_ptr<float>();
    a.tsdf = nullptr;
    a.weight = nullptr;
    a.rgb = nullptr;
    a.dim[0] = (int)dim_x;
    a.dim[1] = (int)dim_y;
    a.dim[2] = (int)dim_z;
    a.geom = ge.data_ptr<float>();
    a.trunc = (float)trunc;
    a.max_weight = 1;
    a.depth_max = (float)depth_max;
    a.mark_stride = (int)mark_stride;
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
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    TORCH_CHECK(depth_intr.scalar_type() == at::kFloat && depth_intr.numel() == 4 &&
                    color_intr.scalar_type() == at::kFloat && color_intr.numel() == 4 &&
                    T_color_depth.scalar_type() == at::kFloat && T_color_depth.numel() == 16,
                "depth_intr / color_intr must be [4] and T_color_depth [4,4] float32, got ", depth_intr.sizes(), ", ",
                color_intr.sizes(), ", ", T_color_depth.sizes());
    TORCH_CHECK(color_width > 0 && color_height > 0, "color size must be positive, got ", color_width, "x",
                color_height);
    TORCH_CHECK(max_rel_jump > 0, "max_rel_jump must be > 0, got ", max_rel_jump);
    TORCH_CHECK(max_extent >= 1, "max_extent must be >= 1, got ", max_extent);
    const Tensor d = depth.contiguous();
    const Tensor di = depth_intr.cpu().contiguous(), ci = color_intr.cpu().contiguous(),
                 T = T_color_depth.cpu().contiguous();
    pf::RegisterParams p;
    p.depth = d.data_ptr<float>();
    p.hd = (int)d.size(0);
    p.wd = (int)d.size(1);
    const float* dv = di.data_ptr<float>();
    const float* cv = ci.data_ptr<float>();
    p.dfx = dv[0];
    p.dfy = dv[1];
    p.dcx = dv[2];
    p.dcy = dv[3];
    p.cfx = cv[0];
    p.cfy = cv[1];
    p.ccx = cv[2];
    p.ccy = cv[3];
    std::copy(T.data_ptr<float>(), T.data_ptr<float>() + 12, p.T);
    p.hc = (int)color_height;
    p.wc = (int)color_width;
    p.max_rel_jump = (float)max_rel_jump;
    p.max_extent = (int)max_extent;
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
    m.impl("ro_iterate", &ro_iterate);
    m.impl("ro_sample_points", &ro_sample_points);
    m.impl("ro_loop", &ro_loop);
    m.impl("integrate", &integrate);
    m.impl("integrate_mark", &integrate_mark);
    m.impl("register_depth", &register_depth);
}
