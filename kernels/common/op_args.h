// Tensor checks of the torch.ops.profusion ops and the packing of their arguments into the kernels' structs
// (common/api.h, register/register_impl.h), written once for kernels/bindings.cpp (CPU) and
// kernels/bindings_cuda.cpp (CUDA). `dev` is the device the op runs on: every tensor argument must be there.
// Contiguous copies made here are kept alive by the caller (the `keep` arrays / OpArgs structs).
#pragma once
#include <ATen/core/Tensor.h>
#include <c10/util/ArrayRef.h>

#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <vector>

#include "common/api.h"
#include "register/register_impl.h"

namespace pf_ops {

using at::Tensor;
using OptTensor = c10::optional<Tensor>;

// dtype, shape (-1 = any) and device of one argument.
inline void check_t(const Tensor& t, const char* name, at::ScalarType st, std::initializer_list<int64_t> shape,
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

inline void check_simd(int64_t simd) {
    TORCH_CHECK(simd >= -1 && simd <= 2, "simd must be -1 (auto), 0 (scalar), 1 (avx2) or 2 (avx512), got ", simd);
}

// The bricked volume: dims, tsdf [nvox + 16] float16, geom [4] float32 (origin xyz, voxel size). The voxel size
// is checked where geom is host memory (on a GPU, reading it would sync the stream; ops.volume_geom checks it
// when the volume is made).
// Sparse volumes (table given, common/common.h): table int32 [dx*dy*dz / 512] maps the window's bricks to slots
// of a pool, tsdf [slots * 512 + 16] (slot 0: the empty brick); the entries must be valid slots (the volume's
// invariant, not checked per call). Returns the table (nullptr: dense) and the voxels the tsdf stores in
// *nvox_out (the grid's, or the pool's).
inline const int32_t* check_volume(const Tensor& tsdf, int64_t dx, int64_t dy, int64_t dz, const Tensor& geom,
                                   const at::Device& dev, const OptTensor& table = c10::nullopt,
                                   int64_t* nvox_out = nullptr) {
    TORCH_CHECK(dx > 0 && dy > 0 && dz > 0 && dx % 8 == 0 && dy % 8 == 0 && dz % 8 == 0,
                "volume dims must be positive multiples of 8, got ", dx, "x", dy, "x", dz);
    const int64_t nvox = dx * dy * dz;
    check_t(geom, "geom", at::kFloat, {4}, "[4] (origin xyz, voxel size)", dev);
    if (dev.is_cpu()) {
        const double vs = geom[3].item<double>();
        TORCH_CHECK(std::isfinite(vs) && vs > 0, "voxel size (geom[3]) must be a finite number > 0, got ", vs);
    }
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
    TORCH_CHECK(dx < 32768 * 8 && dy < 32768 * 8 && dz < 32768 * 8 && nb < (int64_t(1) << 31) - 64,
                "sparse volume window too large: ", dx, "x", dy, "x", dz);
    check_t(*table, "table", at::kInt, {nb}, "[bricks of the window]", dev);
    TORCH_CHECK(table->is_contiguous(), "table must be contiguous");
    const int64_t pool = tsdf.size(0) - 16;
    TORCH_CHECK(tsdf.scalar_type() == at::kHalf && tsdf.dim() == 1 && pool >= 512 && pool % 512 == 0 &&
                    pool < (int64_t(1) << 31) - 64 && tsdf.is_contiguous() && tsdf.device() == dev,
                "tsdf of a sparse volume must be a contiguous 1-D float16 tensor of slots * 512 + 16 (< 2^31) values "
                "on ", dev, ", got ", tsdf.scalar_type(), " ", tsdf.sizes(), " on ", tsdf.device());
    if (nvox_out) *nvox_out = pool;
    return table->data_ptr<int32_t>();
}

inline void set_dims(int64_t dx, int64_t dy, int64_t dz, int* dim) {
    dim[0] = (int)dx;
    dim[1] = (int)dy;
    dim[2] = (int)dz;
}

// The RO cache of a sparse volume (a.cache / a.cache_box of RoFitnessArgs, read, and IntegrateArgs, written),
// checked: cache float16 [prod(box dims) + 16], contiguous (not copied: it is large), box = corner in window voxels
// (multiples of 8) and dims (positive multiples of 8). Absent: none. Only the CPU AVX2 / AVX-512 RO paths read it;
// other backends ignore it (it holds the same values).
template <class Args>
inline void set_ro_cache(Args& a, const OptTensor& cache, at::OptionalIntArrayRef box, const at::Device& dev) {
    if (!cache.has_value()) return;
    TORCH_CHECK(a.table != nullptr, "an RO cache needs a sparse volume (table)");
    TORCH_CHECK(box.has_value() && box->size() == 6, "cache_box must be 6 ints (corner xyz, dims xyz)");
    const auto& b = *box;
    for (int d = 0; d < 3; ++d) {
        TORCH_CHECK(b[d] % 8 == 0 && std::abs(b[d]) < (int64_t(1) << 28), "cache_box corner must be multiples of 8, got ",
                    b[d]);
        TORCH_CHECK(b[3 + d] > 0 && b[3 + d] % 8 == 0 && b[3 + d] < 32768 * 8,
                    "cache_box dims must be positive multiples of 8, got ", b[3 + d]);
    }
    const int64_t nvox = b[3] * b[4] * b[5];
    TORCH_CHECK(nvox < (int64_t(1) << 31) - 64, "RO cache too large for int32 voxel indices: ", nvox);
    TORCH_CHECK(cache->scalar_type() == at::kHalf && cache->dim() == 1 && cache->size(0) == nvox + 16 &&
                    cache->is_contiguous() && cache->device() == dev,
                "cache must be a contiguous 1-D float16 tensor of length prod(dims) + 16 = ", nvox + 16, " on ", dev,
                ", got ", cache->scalar_type(), " ", cache->sizes(), " on ", cache->device());
    a.cache = reinterpret_cast<decltype(a.cache)>(cache->data_ptr<at::Half>());
    for (int d = 0; d < 6; ++d) a.cache_box[d] = (int)b[d];
}

// The reference camera and the volume of the RO ops, set in a (keep: 3 tensors).
inline void set_ref_and_volume(pf::RoFitnessArgs& a, Tensor* keep, const Tensor& ref_cam_world,
                               const Tensor& ref_intr, int64_t ref_width, int64_t ref_height, const Tensor& tsdf,
                               int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom,
                               const at::Device& dev, const OptTensor& table = c10::nullopt,
                               const OptTensor& cache = c10::nullopt, at::OptionalIntArrayRef cache_box = c10::nullopt) {
    check_t(ref_cam_world, "ref_cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    check_t(ref_intr, "ref_intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    TORCH_CHECK(ref_width > 0 && ref_height > 0, "ref_width/ref_height must be positive, got ", ref_width, "x",
                ref_height);
    a.table = check_volume(tsdf, dim_x, dim_y, dim_z, geom, dev, table);
    set_ro_cache(a, cache, cache_box, dev);
    keep[0] = ref_cam_world.contiguous();
    keep[1] = ref_intr.contiguous();
    keep[2] = geom.contiguous();
    a.ref_cam_world = keep[0].data_ptr<float>();
    a.ref_intr = keep[1].data_ptr<float>();
    a.ref_width = (int)ref_width;
    a.ref_height = (int)ref_height;
    a.tsdf = reinterpret_cast<const uint16_t*>(tsdf.data_ptr<at::Half>());
    set_dims(dim_x, dim_y, dim_z, a.dim);
    a.geom = keep[2].data_ptr<float>();
}

// The arguments of ro_fitness / ro_step: a's points, particles, reference camera and volume; the candidate
// scale [6] and pose [4,4] in `pose_dtype` (float32 for ro_fitness: set in a; float64 for ro_step: returned in
// scale64 / pose64, the kernel scores their float32 copies).
struct RoFitnessOpArgs {
    pf::RoFitnessArgs a{};
    Tensor keep[7];
    const double* scale64 = nullptr;
    const double* pose64 = nullptr;
};

inline void pack_ro_fitness(RoFitnessOpArgs& P, const Tensor& points, const Tensor& particles, const Tensor& scale,
                            const Tensor& pose, at::ScalarType pose_dtype, const Tensor& ref_cam_world,
                            const Tensor& ref_intr, int64_t ref_width, int64_t ref_height, const Tensor& tsdf,
                            int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom, int64_t simd,
                            const at::Device& dev, const OptTensor& table = c10::nullopt,
                            const OptTensor& cache = c10::nullopt, at::OptionalIntArrayRef cache_box = c10::nullopt) {
    check_t(points, "points", at::kFloat, {-1, 3}, "[N,3]", dev);
    check_t(particles, "particles", at::kFloat, {-1, 6}, "[K,6]", dev);
    check_t(scale, "scale", pose_dtype, {6}, "[6]", dev);
    check_t(pose, "pose", pose_dtype, {4, 4}, "[4,4]", dev);
    check_simd(simd);
    set_ref_and_volume(P.a, P.keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom,
                       dev, table, cache, cache_box);
    P.keep[3] = points.contiguous();
    P.keep[4] = particles.contiguous();
    P.keep[5] = scale.contiguous();
    P.keep[6] = pose.contiguous();
    P.a.points = P.keep[3].data_ptr<float>();
    P.a.n_points = P.keep[3].size(0);
    P.a.particles = P.keep[4].data_ptr<float>();
    P.a.n_particles = P.keep[4].size(0);
    if (pose_dtype == at::kFloat) {
        P.a.scale = P.keep[5].data_ptr<float>();
        P.a.pose = P.keep[6].data_ptr<float>();
    } else {
        P.scale64 = P.keep[5].data_ptr<double>();
        P.pose64 = P.keep[6].data_ptr<double>();
    }
}

// The arguments of ro_loop in the one struct pf::RoLoopArgs (its schedule: pf::RoLoopParams). Not copyable: L
// points into the vectors. max_levels: the most levels the backend supports.
struct RoLoopOpArgs {
    pf::RoLoopArgs L{};
    Tensor keep[6];
    std::vector<Tensor> sets;
    std::vector<const float*> set_ptrs;
    std::vector<int> ks, ss;
    RoLoopOpArgs() = default;
    RoLoopOpArgs(const RoLoopOpArgs&) = delete;
    RoLoopOpArgs& operator=(const RoLoopOpArgs&) = delete;
};

inline void pack_ro_loop(RoLoopOpArgs& P, const Tensor& depth, double fx, double fy, double cx, double cy,
                         double depth_min, double depth_max, at::TensorList sets, at::IntArrayRef strides,
                         const Tensor& pose, const Tensor& delta, double fit, bool ok, const Tensor& ref_cam_world,
                         const Tensor& ref_intr, int64_t ref_width, int64_t ref_height, const Tensor& tsdf,
                         int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom, double s0,
                         int64_t iterations, bool early_stop, double early_trans, double early_rot_deg,
                         int64_t max_advantage, int64_t simd, double budget_s, int64_t budget_min_iterations,
                         const at::Device& dev, int max_levels, const OptTensor& table = c10::nullopt,
                         const OptTensor& cache = c10::nullopt, at::OptionalIntArrayRef cache_box = c10::nullopt) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    TORCH_CHECK(!sets.empty() && sets.size() == strides.size(), "sets and strides must be non-empty and match");
    TORCH_CHECK((int64_t)sets.size() <= max_levels, "at most ", max_levels, " RO levels on ", dev, ", got ",
                sets.size());
    const int64_t n_sets = sets[0].dim() == 3 ? sets[0].size(0) : 0;
    TORCH_CHECK(n_sets >= 1, "sets[0] must be [n_sets >= 1, K, 6], got ", sets[0].sizes());
    for (size_t l = 0; l < sets.size(); ++l) {
        const Tensor& t = sets[l];
        TORCH_CHECK(t.scalar_type() == at::kFloat && t.dim() == 3 && t.size(2) == 6 && t.size(0) == n_sets &&
                        t.size(1) >= 1 && t.device() == dev,
                    "sets[", l, "] must be float32 [n_sets, K, 6] on ", dev, ", got ", t.scalar_type(), " ",
                    t.sizes(), " on ", t.device());
        TORCH_CHECK(strides[l] >= 1, "level strides must be >= 1, got ", strides[l]);
        P.sets.push_back(t.contiguous());
        P.set_ptrs.push_back(P.sets.back().data_ptr<float>());
        P.ks.push_back((int)t.size(1));
        P.ss.push_back((int)strides[l]);
    }
    check_t(pose, "pose", at::kDouble, {4, 4}, "[4,4]", dev);
    check_t(delta, "delta", at::kDouble, {6}, "[6]", dev);
    pf::RoLoopArgs& L = P.L;
    set_ref_and_volume(L.fitness, P.keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z,
                       geom, dev, table, cache, cache_box);
    TORCH_CHECK(max_advantage >= 1 && iterations >= 1, "max_advantage and iterations must be >= 1, got ",
                max_advantage, " and ", iterations);
    check_simd(simd);
    P.keep[3] = depth.contiguous();
    P.keep[4] = pose.contiguous();
    P.keep[5] = delta.contiguous();
    L.depth = P.keep[3].data_ptr<float>();
    L.height = (int)P.keep[3].size(0);
    L.width = (int)P.keep[3].size(1);
    L.intr[0] = (float)fx;
    L.intr[1] = (float)fy;
    L.intr[2] = (float)cx;
    L.intr[3] = (float)cy;
    L.depth_min = (float)depth_min;
    L.depth_max = (float)depth_max;
    L.n_levels = (int)sets.size();
    L.level_k = P.ks.data();
    L.level_stride = P.ss.data();
    L.sets = P.set_ptrs.data();
    L.n_sets = (int)n_sets;
    L.pose = P.keep[4].data_ptr<double>();
    L.delta = P.keep[5].data_ptr<double>();
    L.fit = fit;
    L.ok = ok;
    pf::RoLoopParams& p = L.params;
    p.s0 = s0;
    p.iterations = (int)iterations;
    p.early_stop = early_stop;
    p.early_trans = early_trans;
    p.early_rot_deg = early_rot_deg;
    p.max_advantage = (int)max_advantage;
    p.simd = (int)simd;
    p.budget_s = budget_s;
    p.budget_min_iterations = (int)budget_min_iterations;
}

// The arguments of integrate (integrate_ex adds pix_weight / weight_units / deintegrate on the CPU). Sparse
// volumes: table (check_volume) and bricks, the frame's bricks from integrate_mark allocated by the caller
// (a.bricks / a.n_bricks; absent: the op marks them).
struct IntegrateOpArgs {
    pf::IntegrateArgs a{};
    Tensor keep[6];
};

inline void pack_integrate(IntegrateOpArgs& P, const Tensor& depth, const Tensor& color, const Tensor& intr,
                           const Tensor& cam_world, Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x,
                           int64_t dim_y, int64_t dim_z, const Tensor& geom, double trunc, int64_t max_weight,
                           double depth_max, int64_t mark_stride, const at::Device& dev,
                           const OptTensor& table = c10::nullopt, const OptTensor& bricks = c10::nullopt) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    const int64_t H = depth.size(0), W = depth.size(1);
    const bool has_color = color.numel() > 0;
    if (has_color) check_t(color, "color", at::kByte, {H, W, 3}, "HxWx3 (matching depth, or empty)", dev);
    check_t(intr, "intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(cam_world, "cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    int64_t nvox = 0;
    P.a.table = check_volume(tsdf, dim_x, dim_y, dim_z, geom, dev, table, &nvox);
    if (bricks.has_value()) {
        check_t(*bricks, "bricks", at::kLong, {-1}, "[n] brick ids (integrate_mark)", dev);
        P.keep[5] = bricks->contiguous();
        const int64_t* bp = P.keep[5].data_ptr<int64_t>();
        const int64_t nb = dim_x * dim_y * dim_z / 512;
        if (dev.is_cpu())  // on a GPU the ids stay there (they come from integrate_mark on the same grid)
            for (int64_t q = 0; q < P.keep[5].numel(); ++q)
                TORCH_CHECK(bp[q] >= 0 && bp[q] < nb, "bricks[", q, "] = ", bp[q], " is outside the grid of ", nb,
                            " bricks");
        P.a.bricks = bp;
        P.a.n_bricks = P.keep[5].numel();
    }
    TORCH_CHECK(weight.scalar_type() == at::kByte && weight.dim() == 1 && weight.size(0) == nvox &&
                    weight.is_contiguous() && weight.device() == dev,
                "weight must be a contiguous uint8 tensor [nvox=", nvox, "] on ", dev, ", got ", weight.scalar_type(),
                " ", weight.sizes(), " on ", weight.device());
    TORCH_CHECK(rgb.scalar_type() == at::kByte && rgb.dim() == 2 && rgb.size(0) == nvox && rgb.size(1) == 3 &&
                    rgb.is_contiguous() && rgb.device() == dev,
                "rgb must be a contiguous uint8 tensor [nvox, 3] on ", dev, ", got ", rgb.scalar_type(), " ",
                rgb.sizes(), " on ", rgb.device());
    TORCH_CHECK(std::isfinite(trunc) && trunc > 0, "trunc must be a finite number > 0, got ", trunc);
    TORCH_CHECK(max_weight >= 1 && max_weight <= 255, "max_weight must be in [1, 255], got ", max_weight);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    P.keep[0] = depth.contiguous();
    P.keep[1] = intr.contiguous();
    P.keep[2] = cam_world.contiguous();
    P.keep[3] = geom.contiguous();
    P.keep[4] = has_color ? color.contiguous() : color;
    pf::IntegrateArgs& a = P.a;
    a.depth = P.keep[0].data_ptr<float>();
    a.height = (int)H;
    a.width = (int)W;
    a.color = has_color ? P.keep[4].data_ptr<uint8_t>() : nullptr;
    a.intr = P.keep[1].data_ptr<float>();
    a.cam_world = P.keep[2].data_ptr<float>();
    a.tsdf = reinterpret_cast<uint16_t*>(tsdf.data_ptr<at::Half>());
    a.weight = weight.data_ptr<uint8_t>();
    a.rgb = rgb.data_ptr<uint8_t>();
    set_dims(dim_x, dim_y, dim_z, a.dim);
    a.geom = P.keep[3].data_ptr<float>();
    a.trunc = (float)trunc;
    a.max_weight = (int)max_weight;
    a.depth_max = (float)depth_max;
    a.mark_stride = (int)mark_stride;
}

// The arguments of integrate_mark: integrate's without a volume (keep: 4 tensors).
inline pf::IntegrateArgs pack_integrate_mark(Tensor* keep, const Tensor& depth, const Tensor& intr,
                                             const Tensor& cam_world, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                                             const Tensor& geom, double trunc, double depth_max, int64_t mark_stride,
                                             int64_t carve_stride, const at::Device& dev) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    check_t(intr, "intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(cam_world, "cam_world", at::kFloat, {4, 4}, "[4,4]", dev);
    check_t(geom, "geom", at::kFloat, {4}, "[4] (origin xyz, voxel size)", dev);
    TORCH_CHECK(dim_x > 0 && dim_y > 0 && dim_z > 0 && dim_x % 8 == 0 && dim_y % 8 == 0 && dim_z % 8 == 0 &&
                    dim_x * dim_y * dim_z / 512 < (int64_t(1) << 31) - 64,
                "volume dims must be positive multiples of 8 (< 2^31 bricks), got ", dim_x, "x", dim_y, "x", dim_z);
    TORCH_CHECK(std::isfinite(trunc) && trunc > 0, "trunc must be a finite number > 0, got ", trunc);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    TORCH_CHECK(carve_stride >= 0, "carve_stride must be >= 0 (0 = no carving), got ", carve_stride);
    keep[0] = depth.contiguous();
    keep[1] = intr.contiguous();
    keep[2] = cam_world.contiguous();
    keep[3] = geom.contiguous();
    pf::IntegrateArgs a{};
    a.depth = keep[0].data_ptr<float>();
    a.height = (int)keep[0].size(0);
    a.width = (int)keep[0].size(1);
    a.color = nullptr;
    a.intr = keep[1].data_ptr<float>();
    a.cam_world = keep[2].data_ptr<float>();
    a.tsdf = nullptr;
    a.weight = nullptr;
    a.rgb = nullptr;
    set_dims(dim_x, dim_y, dim_z, a.dim);
    a.geom = keep[3].data_ptr<float>();
    a.trunc = (float)trunc;
    a.max_weight = 1;
    a.depth_max = (float)depth_max;
    a.mark_stride = (int)mark_stride;
    a.carve_stride = (int)carve_stride;
    return a;
}

// register_depth's parameters. The intrinsics and T_color_depth (24 floats) are host values in p: on a GPU they
// are copied to the host here (one small copy); p.depth stays where the depth is (keep: 1 tensor).
inline pf::RegisterParams pack_register(Tensor* keep, const Tensor& depth, const Tensor& depth_intr,
                                        const Tensor& T_color_depth, const Tensor& color_intr, int64_t color_width,
                                        int64_t color_height, double max_rel_jump, int64_t max_extent,
                                        const at::Device& dev) {
    check_t(depth, "depth", at::kFloat, {-1, -1}, "HxW", dev);
    check_t(depth_intr, "depth_intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(color_intr, "color_intr", at::kFloat, {4}, "[4] (fx, fy, cx, cy)", dev);
    check_t(T_color_depth, "T_color_depth", at::kFloat, {4, 4}, "[4,4]", dev);
    TORCH_CHECK(color_width > 0 && color_height > 0, "color size must be positive, got ", color_width, "x",
                color_height);
    TORCH_CHECK(max_rel_jump > 0, "max_rel_jump must be > 0, got ", max_rel_jump);
    TORCH_CHECK(max_extent >= 1, "max_extent must be >= 1, got ", max_extent);
    keep[0] = depth.contiguous();
    const Tensor di = depth_intr.cpu().contiguous(), ci = color_intr.cpu().contiguous(),
                 T = T_color_depth.cpu().contiguous();
    pf::RegisterParams p;
    p.depth = keep[0].data_ptr<float>();
    p.hd = (int)keep[0].size(0);
    p.wd = (int)keep[0].size(1);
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
    const float* Tv = T.data_ptr<float>();
    for (int i = 0; i < 12; ++i) p.T[i] = Tv[i];
    p.hc = (int)color_height;
    p.wc = (int)color_width;
    p.max_rel_jump = (float)max_rel_jump;
    p.max_extent = (int)max_extent;
    return p;
}

}  // namespace pf_ops
