// Torch op registration for profusion_live._C. The only translation unit that includes torch headers;
// the kernels themselves (kernels/*/*_cpu.cpp) are torch-free and take raw pointers.
#include <Python.h>
#include <torch/library.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>

#include <sys/mman.h>

#include <cstdint>
#include <cstring>
#include <algorithm>
#include <tuple>
#include <vector>

#include "common/api.h"
#include "register/register_api.h"

namespace {

using at::Tensor;

void check_f32(const Tensor& t, const char* name, std::initializer_list<int64_t> shape, const char* what) {
    bool ok = t.scalar_type() == at::kFloat && t.device().is_cpu() && t.dim() == (int64_t)shape.size();
    if (ok) {
        int i = 0;
        for (int64_t s : shape) {
            if (s >= 0 && t.size(i) != s) ok = false;
            ++i;
        }
    }
    TORCH_CHECK(ok, name, " must be ", what, " float32 on CPU, got ", t.scalar_type(), " ", t.sizes(), " on ",
                t.device());
}

using OptTensor = c10::optional<Tensor>;

// Checks the volume tensors; returns the brick table of a sparse volume (nullptr: dense) and the number of
// voxels the tsdf stores in *nvox_out (dense: the grid's; sparse: the pool's, slots * 512).
// Dense: tsdf [dx*dy*dz + 16]. Sparse: table int32 [dx*dy*dz / 512] (the window's bricks -> pool slots),
// tsdf [slots * 512 + 16], slot 0 the empty brick; the table's entries must be valid slots (the volume's
// invariant, not checked per call).
const int32_t* check_volume(const Tensor& tsdf, int64_t dx, int64_t dy, int64_t dz, const Tensor& geom,
                            const OptTensor& table = c10::nullopt, int64_t* nvox_out = nullptr) {
    TORCH_CHECK(dx > 0 && dy > 0 && dz > 0 && dx % 8 == 0 && dy % 8 == 0 && dz % 8 == 0,
                "volume dims must be positive multiples of 8, got ", dx, "x", dy, "x", dz);
    const int64_t nvox = dx * dy * dz;
    check_f32(geom, "geom", {4}, "[4] (origin xyz, voxel size)");
    if (!table.has_value()) {
        TORCH_CHECK(nvox < (int64_t(1) << 31) - 64, "volume too large for int32 voxel indices: ", nvox);
        TORCH_CHECK(tsdf.scalar_type() == at::kHalf && tsdf.dim() == 1 && tsdf.size(0) == nvox + 16 &&
                        tsdf.is_contiguous() && tsdf.device().is_cpu(),
                    "tsdf must be a contiguous 1-D float16 CPU tensor of length nvox + 16 = ", nvox + 16, ", got ",
                    tsdf.scalar_type(), " ", tsdf.sizes());
        if (nvox_out) *nvox_out = nvox;
        return nullptr;
    }
    const Tensor& tb = *table;
    const int64_t nb = nvox / 512;
    TORCH_CHECK(dx < 32768 * 8 && dy < 32768 * 8 && dz < 32768 * 8 && nb < (int64_t(1) << 31) - 64,
                "sparse volume window too large: ", dx, "x", dy, "x", dz);
    TORCH_CHECK(tb.scalar_type() == at::kInt && tb.dim() == 1 && tb.size(0) == nb && tb.is_contiguous() &&
                    tb.device().is_cpu(),
                "table must be a contiguous 1-D int32 CPU tensor of length ", nb, " (bricks of the window), got ",
                tb.scalar_type(), " ", tb.sizes());
    const int64_t pool = tsdf.size(0) - 16;
    TORCH_CHECK(tsdf.scalar_type() == at::kHalf && tsdf.dim() == 1 && pool >= 512 && pool % 512 == 0 &&
                    pool < (int64_t(1) << 31) - 64 && tsdf.is_contiguous() && tsdf.device().is_cpu(),
                "tsdf of a sparse volume must be a contiguous 1-D float16 CPU tensor of slots * 512 + 16 "
                "(< 2^31) values, got ", tsdf.scalar_type(), " ", tsdf.sizes());
    if (nvox_out) *nvox_out = pool;
    return tb.data_ptr<int32_t>();
}

void check_simd(int64_t simd) {
    TORCH_CHECK(simd >= -1 && simd <= 2, "simd must be -1 (auto), 0 (scalar), 1 (avx2) or 2 (avx512), got ", simd);
    TORCH_CHECK(simd <= pf::cpu_simd_max(), "simd level ", simd, " is not supported by this CPU (max ",
                pf::cpu_simd_max(), ")");
}

// The reference camera and volume of the RO ops: checked, made contiguous (kept alive in keep[]) and set in a.
void set_ref_and_volume(pf::RoFitnessArgs& a, Tensor* keep, const Tensor& ref_cam_world, const Tensor& ref_intr,
                        int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x, int64_t dim_y,
                        int64_t dim_z, const Tensor& geom, const OptTensor& table) {
    check_f32(ref_cam_world, "ref_cam_world", {4, 4}, "[4,4]");
    check_f32(ref_intr, "ref_intr", {4}, "[4] (fx, fy, cx, cy)");
    TORCH_CHECK(ref_width > 0 && ref_height > 0, "ref_width/ref_height must be positive, got ", ref_width, "x",
                ref_height);
    a.table = check_volume(tsdf, dim_x, dim_y, dim_z, geom, table);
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

std::tuple<Tensor, Tensor> ro_fitness(const Tensor& points, const Tensor& particles, const Tensor& scale,
                                      const Tensor& pose, const Tensor& ref_cam_world, const Tensor& ref_intr,
                                      int64_t ref_width, int64_t ref_height, const Tensor& tsdf, int64_t dim_x,
                                      int64_t dim_y, int64_t dim_z, const Tensor& geom, int64_t simd,
                                      const OptTensor& table) {
    check_f32(points, "points", {-1, 3}, "[N,3]");
    check_f32(particles, "particles", {-1, 6}, "[K,6]");
    check_f32(scale, "scale", {6}, "[6]");
    check_f32(pose, "pose", {4, 4}, "[4,4]");
    pf::RoFitnessArgs a;
    Tensor keep[3];
    set_ref_and_volume(a, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom,
                       table);
    check_simd(simd);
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
    pf::ro_fitness_cpu(a, (int)simd, sum.data_ptr<float>(), count.data_ptr<int32_t>());
    return {sum, count};
}

// One RO iteration: fitness of every particle + the update (see kernels/ro/ro_step_cpu.cpp).
// scale: float64 [6]; pose: float64 [4,4].
// Returns float64 [27]: new pose (16, row-major), fit, ok, |delta| (6), fit0, count0, n_better.
Tensor ro_iterate(const Tensor& points, const Tensor& particles, const Tensor& scale,
                  const Tensor& pose, const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width,
                  int64_t ref_height, const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                  const Tensor& geom, int64_t max_advantage, int64_t simd, const OptTensor& table) {
    check_f32(points, "points", {-1, 3}, "[N,3]");
    check_f32(particles, "particles", {-1, 6}, "[K,6]");
    TORCH_CHECK(scale.scalar_type() == at::kDouble && scale.dim() == 1 && scale.size(0) == 6 && scale.device().is_cpu(),
                "scale must be [6] float64 on CPU, got ", scale.scalar_type(), " ", scale.sizes());
    TORCH_CHECK(pose.scalar_type() == at::kDouble && pose.dim() == 2 && pose.size(0) == 4 && pose.size(1) == 4 &&
                    pose.device().is_cpu(),
                "pose must be [4,4] float64 on CPU, got ", pose.scalar_type(), " ", pose.sizes());
    pf::RoFitnessArgs a;
    Tensor keep[3];
    set_ref_and_volume(a, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom,
                       table);
    TORCH_CHECK(max_advantage >= 1, "max_advantage must be >= 1, got ", max_advantage);
    check_simd(simd);
    const Tensor pts = points.contiguous(), par = particles.contiguous(), sc = scale.contiguous(),
                 po = pose.contiguous();
    a.points = pts.data_ptr<float>();
    a.n_points = pts.size(0);
    a.particles = par.data_ptr<float>();
    a.n_particles = par.size(0);
    const pf::RoStep r = pf::ro_iterate_cpu(a, sc.data_ptr<double>(), po.data_ptr<double>(), (int)max_advantage,
                                            (int)simd);
    Tensor out = at::empty({27}, scale.options());
    double* o = out.data_ptr<double>();
    std::copy(r.pose, r.pose + 16, o);
    o[16] = r.fit;
    o[17] = r.ok ? 1.0 : 0.0;
    std::copy(r.delta, r.delta + 6, o + 18);
    o[24] = r.fit0;
    o[25] = (double)r.count0;
    o[26] = (double)r.n_better;
    return out;
}

Tensor ro_sample_points(const Tensor& depth, int64_t stride, int64_t v0, double fx, double fy, double cx, double cy,
                        double depth_min, double depth_max) {
    check_f32(depth, "depth", {-1, -1}, "HxW");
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
// pose float64 [4,4], delta float64 [6]; budget_s > 0: stop after that many seconds (not before
// budget_min_iterations). Returns float64 [21]: pose (16), fit, successes, iterations, lookups, budget stop.
Tensor ro_loop(const Tensor& depth, double fx, double fy, double cx, double cy, double depth_min, double depth_max,
               at::TensorList sets, at::IntArrayRef strides, const Tensor& pose, const Tensor& delta, double fit,
               bool ok, const Tensor& ref_cam_world, const Tensor& ref_intr, int64_t ref_width, int64_t ref_height,
               const Tensor& tsdf, int64_t dim_x, int64_t dim_y, int64_t dim_z, const Tensor& geom, double s0,
               int64_t iterations, bool early_stop, double early_trans, double early_rot_deg,
               int64_t max_advantage, int64_t simd, double budget_s, int64_t budget_min_iterations,
               const OptTensor& table) {
    check_f32(depth, "depth", {-1, -1}, "HxW");
    TORCH_CHECK(!sets.empty() && sets.size() == strides.size(), "sets and strides must be non-empty and match");
    const int64_t n_sets = sets[0].size(0);
    std::vector<Tensor> sc;
    std::vector<const float*> set_ptrs;
    std::vector<int> ks, ss;
    for (size_t l = 0; l < sets.size(); ++l) {
        const Tensor& t = sets[l];
        TORCH_CHECK(t.scalar_type() == at::kFloat && t.dim() == 3 && t.size(2) == 6 && t.size(0) == n_sets &&
                        t.size(1) >= 1 && t.device().is_cpu(),
                    "sets[", l, "] must be float32 [n_sets, K, 6] on CPU, got ", t.scalar_type(), " ", t.sizes());
        TORCH_CHECK(strides[l] >= 1, "level strides must be >= 1, got ", strides[l]);
        sc.push_back(t.contiguous());
        set_ptrs.push_back(sc.back().data_ptr<float>());
        ks.push_back((int)t.size(1));
        ss.push_back((int)strides[l]);
    }
    TORCH_CHECK(pose.scalar_type() == at::kDouble && pose.numel() == 16, "pose must be [4,4] float64");
    TORCH_CHECK(delta.scalar_type() == at::kDouble && delta.numel() == 6, "delta must be [6] float64");
    pf::RoLoopArgs L;
    Tensor keep[3];
    set_ref_and_volume(L.fitness, keep, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z,
                       geom, table);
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
    const pf::RoLoopResult r = pf::ro_loop_cpu(L);
    Tensor out = at::empty({21}, pose.options());
    double* o = out.data_ptr<double>();
    std::copy(r.pose, r.pose + 16, o);
    o[16] = r.fit;
    o[17] = (double)r.successes;
    o[18] = (double)r.iterations;
    o[19] = (double)r.lookups;
    o[20] = r.budget_stop ? 1.0 : 0.0;
    return out;
}

// extra: pix_weight / weight_units / deintegrate of integrate_ex (nullptr: plain integration).
Tensor integrate_impl(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world,
                 Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                 const Tensor& geom, double trunc, int64_t max_weight, double depth_max, int64_t mark_stride,
                 int64_t carve_stride, const pf::IntegrateArgs* extra, const OptTensor& table,
                 const OptTensor& bricks) {
    check_f32(depth, "depth", {-1, -1}, "HxW");
    const int64_t H = depth.size(0), W = depth.size(1);
    const bool has_color = color.numel() > 0;
    if (has_color)
        TORCH_CHECK(color.scalar_type() == at::kByte && color.dim() == 3 && color.size(0) == H && color.size(1) == W &&
                        color.size(2) == 3 && color.device().is_cpu(),
                    "color must be HxWx3 uint8 matching depth ", H, "x", W, " (or empty), got ", color.scalar_type(),
                    " ", color.sizes());
    check_f32(intr, "intr", {4}, "[4] (fx, fy, cx, cy)");
    check_f32(cam_world, "cam_world", {4, 4}, "[4,4]");
    int64_t nvox = 0;
    const int32_t* tb = check_volume(tsdf, dim_x, dim_y, dim_z, geom, table, &nvox);
    TORCH_CHECK(weight.scalar_type() == at::kByte && weight.dim() == 1 && weight.size(0) == nvox &&
                    weight.is_contiguous() && weight.device().is_cpu(),
                "weight must be a contiguous uint8 CPU tensor [nvox=", nvox, "], got ", weight.scalar_type(), " ",
                weight.sizes());
    TORCH_CHECK(rgb.scalar_type() == at::kByte && rgb.dim() == 2 && rgb.size(0) == nvox && rgb.size(1) == 3 &&
                    rgb.is_contiguous() && rgb.device().is_cpu(),
                "rgb must be a contiguous uint8 CPU tensor [nvox, 3], got ", rgb.scalar_type(), " ", rgb.sizes());
    TORCH_CHECK(trunc > 0, "trunc must be > 0, got ", trunc);
    TORCH_CHECK(max_weight >= 1 && max_weight <= 255, "max_weight must be in [1, 255], got ", max_weight);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    TORCH_CHECK(carve_stride >= 0, "carve_stride must be >= 0 (0 = no carving), got ", carve_stride);
    const Tensor d = depth.contiguous(), in = intr.contiguous(), cw = cam_world.contiguous(), ge = geom.contiguous();
    const Tensor col = has_color ? color.contiguous() : color;
    pf::IntegrateArgs a;
    if (extra != nullptr) {
        a.pix_weight = extra->pix_weight;
        a.weight_units = extra->weight_units;
        a.deintegrate = extra->deintegrate;
    }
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
    a.carve_stride = (int)carve_stride;
    a.table = tb;
    Tensor br;
    if (bricks.has_value()) {
        const int64_t nb = dim_x * dim_y * dim_z / 512;
        br = bricks->contiguous();
        TORCH_CHECK(br.scalar_type() == at::kLong && br.dim() == 1 && br.device().is_cpu(),
                    "bricks must be a 1-D int64 CPU tensor, got ", br.scalar_type(), " ", br.sizes());
        const int64_t* bp = br.data_ptr<int64_t>();
        for (int64_t q = 0; q < br.numel(); ++q)
            TORCH_CHECK(bp[q] >= 0 && bp[q] < nb, "bricks[", q, "] = ", bp[q], " is outside the grid of ", nb,
                        " bricks");
        a.bricks = bp;
        a.n_bricks = br.numel();
    }
    std::vector<int64_t> touched = pf::integrate_cpu(a);
    Tensor out = at::empty({(int64_t)touched.size()}, depth.options().dtype(at::kLong));
    if (!touched.empty()) memcpy(out.data_ptr<int64_t>(), touched.data(), touched.size() * sizeof(int64_t));
    return out;
}

Tensor integrate(const Tensor& depth, const Tensor& color, const Tensor& intr, const Tensor& cam_world,
                 Tensor& tsdf, Tensor& weight, Tensor& rgb, int64_t dim_x, int64_t dim_y, int64_t dim_z,
                 const Tensor& geom, double trunc, int64_t max_weight, double depth_max, int64_t mark_stride,
                 int64_t carve_stride, const OptTensor& table, const OptTensor& bricks) {
    return integrate_impl(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                          max_weight, depth_max, mark_stride, carve_stride, nullptr, table, bricks);
}

// The bricks integrate would update for this frame (ascending), without touching any volume: a sparse
// volume allocates their pool slots, then integrates them (integrate(..., table, bricks)).
Tensor integrate_mark(const Tensor& depth, const Tensor& intr, const Tensor& cam_world, int64_t dim_x, int64_t dim_y,
                      int64_t dim_z, const Tensor& geom, double trunc, double depth_max, int64_t mark_stride,
                      int64_t carve_stride) {
    check_f32(depth, "depth", {-1, -1}, "HxW");
    check_f32(intr, "intr", {4}, "[4] (fx, fy, cx, cy)");
    check_f32(cam_world, "cam_world", {4, 4}, "[4,4]");
    check_f32(geom, "geom", {4}, "[4] (origin xyz, voxel size)");
    TORCH_CHECK(dim_x > 0 && dim_y > 0 && dim_z > 0 && dim_x % 8 == 0 && dim_y % 8 == 0 && dim_z % 8 == 0 &&
                    dim_x * dim_y * dim_z / 512 < (int64_t(1) << 31) - 64,
                "volume dims must be positive multiples of 8 (< 2^31 bricks), got ", dim_x, "x", dim_y, "x", dim_z);
    TORCH_CHECK(trunc > 0, "trunc must be > 0, got ", trunc);
    TORCH_CHECK(mark_stride >= 1, "mark_stride must be >= 1, got ", mark_stride);
    TORCH_CHECK(carve_stride >= 0, "carve_stride must be >= 0 (0 = no carving), got ", carve_stride);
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
    a.carve_stride = (int)carve_stride;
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
                    const OptTensor& bricks) {
    check_f32(depth, "depth", {-1, -1}, "HxW");
    const bool has_pw = pix_weight.numel() > 0;
    if (has_pw) check_f32(pix_weight, "pix_weight", {depth.size(0), depth.size(1)}, "HxW (matching depth)");
    TORCH_CHECK(weight_units >= 1 && weight_units <= 255, "weight_units must be in [1, 255], got ", weight_units);
    const Tensor pw = has_pw ? pix_weight.contiguous() : pix_weight;
    pf::IntegrateArgs extra;
    extra.pix_weight = has_pw ? pw.data_ptr<float>() : nullptr;
    extra.weight_units = (int)weight_units;
    extra.deintegrate = deintegrate;
    return integrate_impl(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc,
                          max_weight, depth_max, mark_stride, 0, &extra, table, bricks);
}

// Gauss-Newton terms of the dense refinement (kernels/refine/): pose float64 [4,4] T_world_cam.
// Returns float64 [29]: H upper triangle (21, row-major), g (6), Huber cost, point count.
Tensor refine_accumulate(const Tensor& points, const Tensor& pose, const Tensor& tsdf, int64_t dim_x, int64_t dim_y,
                         int64_t dim_z, const Tensor& geom, double trunc, double huber, int64_t simd,
                         const OptTensor& table) {
    check_f32(points, "points", {-1, 3}, "[N,3]");
    TORCH_CHECK(pose.scalar_type() == at::kDouble && pose.dim() == 2 && pose.size(0) == 4 && pose.size(1) == 4 &&
                    pose.device().is_cpu(),
                "pose must be [4,4] float64 on CPU, got ", pose.scalar_type(), " ", pose.sizes());
    const int32_t* tb = check_volume(tsdf, dim_x, dim_y, dim_z, geom, table);
    TORCH_CHECK(trunc > 0 && huber > 0, "trunc and huber must be > 0, got ", trunc, ", ", huber);
    check_simd(simd);
    const Tensor pts = points.contiguous(), po = pose.contiguous(), ge = geom.contiguous();
    pf::RefineArgs a;
    a.points = pts.data_ptr<float>();
    a.n_points = pts.size(0);
    a.pose = po.data_ptr<double>();
    a.tsdf = reinterpret_cast<const uint16_t*>(tsdf.data_ptr<at::Half>());
    a.dim[0] = (int)dim_x;
    a.dim[1] = (int)dim_y;
    a.dim[2] = (int)dim_z;
    a.geom = ge.data_ptr<float>();
    a.trunc = (float)trunc;
    a.huber = (float)huber;
    a.table = tb;
    Tensor out = at::empty({29}, pose.options());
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
    check_f32(depth, "depth", {-1, -1}, "HxW");
    check_f32(depth_intr, "depth_intr", {4}, "[4] (fx, fy, cx, cy)");
    check_f32(color_intr, "color_intr", {4}, "[4] (fx, fy, cx, cy)");
    check_f32(T_color_depth, "T_color_depth", {4, 4}, "[4,4]");
    TORCH_CHECK(color_width > 0 && color_height > 0, "color size must be positive, got ", color_width, "x",
                color_height);
    TORCH_CHECK(max_rel_jump > 0, "max_rel_jump must be > 0, got ", max_rel_jump);
    TORCH_CHECK(max_extent >= 1, "max_extent must be >= 1, got ", max_extent);
    const Tensor d = depth.contiguous(), di = depth_intr.contiguous(), ci = color_intr.contiguous(),
                 T = T_color_depth.contiguous();
    pf::RegisterParams p;
    p.depth = d.data_ptr<float>();
    p.hd = (int)d.size(0);
    p.wd = (int)d.size(1);
    const float* dv = di.data_ptr<float>();
    const float* cv = ci.data_ptr<float>();
    p.dfx = dv[0]; p.dfy = dv[1]; p.dcx = dv[2]; p.dcy = dv[3];
    p.cfx = cv[0]; p.cfy = cv[1]; p.ccx = cv[2]; p.ccy = cv[3];
    std::copy(T.data_ptr<float>(), T.data_ptr<float>() + 12, p.T);
    p.hc = (int)color_height;
    p.wc = (int)color_width;
    p.max_rel_jump = (float)max_rel_jump;
    p.max_extent = (int)max_extent;
    Tensor out = at::empty({color_height, color_width}, depth.options());
    pf::register_depth_cpu(p, out.data_ptr<float>());
    return out;
}

}  // namespace

TORCH_LIBRARY(profusion, m) {
    m.def("ro_fitness(Tensor points, Tensor particles, Tensor scale, Tensor pose, Tensor ref_cam_world, "
          "Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, int dim_z, "
          "Tensor geom, int simd, Tensor? table=None) -> (Tensor, Tensor)");
    m.def("ro_iterate(Tensor points, Tensor particles, Tensor scale, Tensor pose, "
          "Tensor ref_cam_world, Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, "
          "int dim_z, Tensor geom, int max_advantage, int simd, Tensor? table=None) -> Tensor");
    m.def("ro_sample_points(Tensor depth, int stride, int v0, float fx, float fy, float cx, float cy, "
          "float depth_min, float depth_max) -> Tensor");
    m.def("ro_loop(Tensor depth, float fx, float fy, float cx, float cy, float depth_min, float depth_max, "
          "Tensor[] sets, int[] strides, Tensor pose, Tensor delta, float fit, bool ok, Tensor ref_cam_world, "
          "Tensor ref_intr, int ref_width, int ref_height, Tensor tsdf, int dim_x, int dim_y, int dim_z, "
          "Tensor geom, float s0, int iterations, bool early_stop, float early_trans, float early_rot_deg, "
          "int max_advantage, int simd, float budget_s, int budget_min_iterations, Tensor? table=None) -> Tensor");
    m.def("integrate(Tensor depth, Tensor color, Tensor intr, Tensor cam_world, Tensor(a!) tsdf, "
          "Tensor(b!) weight, Tensor(c!) rgb, int dim_x, int dim_y, int dim_z, Tensor geom, float trunc, "
          "int max_weight, float depth_max, int mark_stride, int carve_stride=0, Tensor? table=None, "
          "Tensor? bricks=None) -> Tensor");
    m.def("integrate_mark(Tensor depth, Tensor intr, Tensor cam_world, int dim_x, int dim_y, int dim_z, Tensor geom, "
          "float trunc, float depth_max, int mark_stride, int carve_stride=0) -> Tensor");
    m.def("integrate_ex(Tensor depth, Tensor color, Tensor intr, Tensor cam_world, Tensor(a!) tsdf, "
          "Tensor(b!) weight, Tensor(c!) rgb, int dim_x, int dim_y, int dim_z, Tensor geom, float trunc, "
          "int max_weight, float depth_max, int mark_stride, Tensor pix_weight, int weight_units, "
          "bool deintegrate, Tensor? table=None, Tensor? bricks=None) -> Tensor");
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
    m.impl("ro_iterate", &ro_iterate);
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
         {"ro_fitness", "ro_iterate", "ro_sample_points", "ro_loop", "integrate", "integrate_mark", "register_depth",
          "integrate_ex", "refine_accumulate"})
        m.impl(op, torch::CppFunction::makeFromBoxedFunction<&no_cuda>());
}
#endif

// Importing profusion_live._C registers torch.ops.profusion.* (static initialisers above).
static struct PyModuleDef pf_module = {PyModuleDef_HEAD_INIT, "_C",
                                       "profusion_live kernels; ops are registered under torch.ops.profusion",
                                       -1, nullptr};
PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&pf_module); }
