"""Kernel vs pure-torch reference for torch.ops.profusion.{ro_fitness, integrate}, plus semantics and fallback."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from profusion_live import ops
from profusion_live.geometry import quat_to_rot
from profusion_live.ops import _reference as ref

TUM = Path(__file__).resolve().parent / "data" / "tum_fr1_desk_first9"  # shipped with the repository
TUM_INTR = (517.3, 516.5, 318.6, 255.3)

LEVELS = ops.simd_levels()
needs_ext = pytest.mark.usefixtures("kernels")  # skips without profusion_live._C (fails with CI=true)


# ----------------------------------------------------------------------------------------------- helpers
def make_pose(rotvec, t) -> np.ndarray:
    rv = np.asarray(rotvec, dtype=np.float64)
    th = np.linalg.norm(rv)
    if th < 1e-12:
        R = np.eye(3)
    else:
        k = rv / th
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32).contiguous()


def new_volume(dims):
    nvox = dims[0] * dims[1] * dims[2]
    return (torch.ones(nvox + 16, dtype=torch.float16), torch.zeros(nvox, dtype=torch.uint8),
            torch.zeros(nvox, 3, dtype=torch.uint8))


def random_particles(K: int, gen: torch.Generator) -> torch.Tensor:
    p = torch.randn(K, 6, generator=gen, dtype=torch.float64)
    p = p / p.norm(dim=1, keepdim=True) * torch.rand(K, 1, generator=gen, dtype=torch.float64) ** (1 / 6)
    p[0] = 0
    return p.float()


def compare_fitness(sum_k, cnt_k, sum_r, cnt_r, N: int) -> None:
    dc = (cnt_k.long() - cnt_r.long()).abs()
    tol_c = max(2, int(0.001 * N))
    assert int(dc.max()) <= tol_c, f"count mismatch {int(dc.max())} > {tol_c}"
    ds = (sum_k.double() - sum_r.double()).abs()
    # each borderline point (other voxel or other frustum decision) moves a sum by at most 2
    assert float(ds.max()) <= 2 * tol_c + 1e-3, float(ds.max())
    rel_bad = (ds > 1e-3 * sum_r.double().abs() + 1e-3).float().mean()
    assert float(rel_bad) <= 0.01, f"{float(rel_bad):.3%} of particles off by more than 1e-3 relative"
    tot_r = float(sum_r.double().sum())
    assert abs(float(sum_k.double().sum()) - tot_r) <= 1e-4 * tot_r + 1e-3


def load_tum(n: int):
    if not (TUM / "rgb.txt").exists():
        pytest.skip(f"TUM sample data not found at {TUM}")
    cv2 = pytest.importorskip("cv2")

    def read_list(name):
        out = []
        for line in (TUM / name).read_text().splitlines():
            if line.startswith("#") or not line.strip():
                continue
            parts = line.split()
            out.append((float(parts[0]), parts[1:]))
        return out

    rgbs, depths, gts = read_list("rgb.txt"), read_list("depth.txt"), read_list("groundtruth.txt")
    gt_t = np.array([t for t, _ in gts])
    rgb_t = np.array([t for t, _ in rgbs])
    frames = []
    for t, (dpath,) in depths[:n]:
        d = cv2.imread(str(TUM / dpath), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        c = cv2.imread(str(TUM / rgbs[int(np.abs(rgb_t - t).argmin())][1][0]), cv2.IMREAD_UNCHANGED)
        c = np.ascontiguousarray(c[:, :, ::-1])
        g = [float(x) for x in gts[int(np.abs(gt_t - t).argmin())][1]]
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(g[3:7])
        T[:3, 3] = g[:3]
        frames.append((torch.from_numpy(d), torch.from_numpy(c), T))
    return frames


def tum_volume(T0: np.ndarray, vs: float = 0.02, n: int = 192):
    centre = T0[:3, 3] + T0[:3, 2] * 1.4
    origin = centre - n * vs / 2
    return (n, n, n), f32([*origin, vs])


def backproject(depth: torch.Tensor, stride: int, intr=TUM_INTR) -> torch.Tensor:
    fx, fy, cx, cy = intr
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(0, H, stride), torch.arange(0, W, stride), indexing="ij")
    d = depth[v, u]
    ok = d > 0
    d, u, v = d[ok], u[ok].float(), v[ok].float()
    return torch.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], 1).contiguous()


# ----------------------------------------------------------------------------------------------- ro_fitness
def random_ro_workload(N: int, K: int, gen: torch.Generator):
    """(geom, points [N,3], pose, ref_cam_world, ref_intr, particles [K,6]) of an RO fitness call on a random
    64x48x80 volume at 5 cm: camera-frame points 0.3-4.3 m ahead, a perturbed pose and reference camera."""
    geom = f32([-1.6, -1.2, 0.2, 0.05])
    z = torch.rand(N, generator=gen) * 4 + 0.3
    pts = torch.stack([(torch.rand(N, generator=gen) - 0.5) * 1.2 * z, (torch.rand(N, generator=gen) - 0.5) * 0.9 * z,
                       z], 1)
    pose = f32(make_pose([0.05, -0.1, 0.02], [0.1, -0.05, 0.2]))
    ref_cw = f32(np.linalg.inv(make_pose([0.0, -0.05, 0.0], [0.05, 0.0, 0.1])))
    intr = f32([525.0, 525.0, 319.5, 239.5])
    return geom, pts, pose, ref_cw, intr, random_particles(K, gen)


@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_ro_fitness_random_volume(level):
    gen = torch.Generator().manual_seed(1)
    dims = (64, 48, 80)
    nvox = dims[0] * dims[1] * dims[2]
    tsdf = (torch.rand(nvox + 16, generator=gen) * 2 - 1)
    tsdf[torch.rand(nvox + 16, generator=gen) < 0.2] = 1.0
    tsdf = tsdf.half()
    N, K = 1203, 517  # not multiples of 16 / 8 (tails)
    geom, pts, pose, ref_cw, intr, parts = random_ro_workload(N, K, gen)
    scale = f32([0.5, 0.5, 0.5, 0.4, 0.4, 0.4])
    sk, ck = ops.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), tsdf, dims, geom, simd=level)
    sr, cr = ref.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), tsdf, dims, geom)
    assert sk.dtype == torch.float32 and ck.dtype == torch.int32 and sk.shape == (K,)
    frac = float(cr.float().mean()) / N
    assert 0.05 < frac < 0.95, f"test should exercise both kept and rejected points, kept {frac:.2f}"
    compare_fitness(sk, ck, sr, cr, N)
    if level == 0:  # scalar path mirrors the reference's float order exactly
        assert torch.equal(ck, cr)


@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_ro_fitness_points_at_the_bounds(level):
    """Points within a few search radii of the frustum sides and the volume faces, particles on the unit shell:
    the kernel's exact inner/edge split (inner points skip the bounds tests) must not change a single count."""
    gen = torch.Generator().manual_seed(7)
    dims = (64, 64, 64)
    nvox = dims[0] * dims[1] * dims[2]
    tsdf = (torch.rand(nvox + 16, generator=gen) * 2 - 1).half()
    geom = f32([-1.6, -1.6, 0.0, 0.05])  # volume x, y in [-1.6, 1.6), z in [0, 3.2)
    W, H, fx, cx = 64, 48, 60.0, 31.5
    intr = f32([fx, fx, cx, 23.5])
    eye = f32(np.eye(4))
    K = 256
    parts = random_particles(K, gen).double()
    parts[1:] /= parts[1:].norm(dim=1, keepdim=True)  # on the shell: the bound is reached
    parts = parts.float()
    scale = f32([0.02, 0.02, 0.02, 0.01, 0.01, 0.01])
    # Base positions (camera = reference = volume frame): near the u = 0 / u = W sides, near the z = 3.2 face
    # and near x = +-1.6 faces, within +-3x the largest displacement 2*0.0173*|p| + 0.0346.
    n = 3000
    z = 0.5 + 2.6 * torch.rand(n, generator=gen)
    r = 2 * 0.0174 * z * 1.2 + 0.035
    side = torch.randint(0, 4, (n,), generator=gen)
    jitter = (torch.rand(n, generator=gen) * 2 - 1) * 3 * r
    x = torch.where(side == 0, (0 - cx) / fx * z, (W - cx) / fx * z) + jitter
    y = (torch.rand(n, generator=gen) - 0.5) * 0.5 * z
    z = torch.where(side == 2, 3.2 + jitter, z)
    x = torch.where(side == 3, 1.6 + jitter, x)
    pts = torch.stack([x, y, z], 1).contiguous()
    sk, ck = ops.ro_fitness(pts, parts, scale, eye, eye, intr, (W, H), tsdf, dims, geom, simd=level)
    sr, cr = ref.ro_fitness(pts, parts, scale, eye, eye, intr, (W, H), tsdf, dims, geom)
    assert 0.3 * n < int(cr.min()) and int(cr.max()) < 0.9 * n  # both kept and rejected points near the bounds
    compare_fitness(sk, ck, sr, cr, n)
    if level == 0:
        assert torch.equal(ck, cr)


@needs_ext
def test_ro_fitness_edge_cases():
    dims = (16, 16, 16)
    tsdf, _, _ = new_volume(dims)
    geom = f32([0, 0, 0, 0.1])
    eye = f32(np.eye(4))
    intr = f32([50.0, 50.0, 10.0, 10.0])
    parts = torch.zeros(3, 6)
    scale = torch.ones(6)
    for level in LEVELS:
        s, c = ops.ro_fitness(torch.zeros(0, 3), parts, scale, eye, eye, intr, (100, 100), tsdf, dims, geom, level)
        assert c.tolist() == [0, 0, 0] and s.tolist() == [0, 0, 0]
        # one point at voxel (5,5,5) centre, in view of an identity reference camera
        pt = f32([[0.55, 0.55, 0.55]])
        s, c = ops.ro_fitness(pt, parts, scale, eye, eye, intr, (100, 100), tsdf, dims, geom, level)
        assert c.tolist() == [1, 1, 1] and s.tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(RuntimeError, match="points must be"):
        ops.ro_fitness(torch.zeros(4, 2), parts, scale, eye, eye, intr, (100, 100), tsdf, dims, geom)
    with pytest.raises(RuntimeError, match="simd"):
        ops.ro_fitness(pt, parts, scale, eye, eye, intr, (100, 100), tsdf, dims, geom, simd=7)


@needs_ext
def test_kernels_on_real_frames():
    """Integrate TUM frames with kernel and reference (identical), then compare RO fitness on the result."""
    frames = load_tum(4)
    dims, geom = tum_volume(frames[0][2])
    intr = f32(TUM_INTR)
    vk, vr = new_volume(dims), new_volume(dims)
    for depth, color, T in frames[:3]:
        cw = f32(np.linalg.inv(T))
        tk = ops.integrate(depth, color, intr, cw, *vk, dims, geom, 0.06, 40, 4.0, 2)
        tr = ref.integrate(depth, color, intr, cw, *vr, dims, geom, 0.06, 40, 4.0, 2)
        assert len(tk) > 100 and torch.equal(tk, tr)
        assert torch.equal(vk[1], vr[1])
        assert float((vk[0].float() - vr[0].float()).abs().max()) <= 2e-3
        assert int((vk[2].int() - vr[2].int()).abs().max()) <= 1
    tsdf = vk[0]
    depth, _, T = frames[3]
    pts = backproject(depth, 8)
    gen = torch.Generator().manual_seed(3)
    parts = random_particles(1023, gen)  # odd: a chunk ends with an unpaired particle
    scale = f32([0.05] * 6)
    ref_cw = f32(np.linalg.inv(frames[2][2]))
    sr, cr = ref.ro_fitness(pts, parts, scale, f32(T), ref_cw, intr, (640, 480), tsdf, dims, geom)
    assert float(cr.float().mean()) > 0.5 * len(pts)
    fit_r = sr / cr.clamp_min(1)
    assert float(fit_r[0]) < 0.5  # ground-truth pose fits the fused surface
    for level in LEVELS:
        sk, ck = ops.ro_fitness(pts, parts, scale, f32(T), ref_cw, intr, (640, 480), tsdf, dims, geom, level)
        compare_fitness(sk, ck, sr, cr, len(pts))


@needs_ext
def test_ro_step_matches_fitness_plus_python_step():
    """The fused C++ iteration (fitness + advantage set + weighted mean delta) against ro_fitness followed by the
    numpy step of ops._reference.ro_update, on fused TUM frames: successful and failed iterations."""
    frames = load_tum(4)
    dims, geom = tum_volume(frames[0][2])
    intr = f32(TUM_INTR)
    vol = new_volume(dims)
    for depth, color, T in frames[:3]:
        ops.integrate(depth, color, intr, f32(np.linalg.inv(T)), *vol, dims, geom, 0.06, 40, 4.0, 2)
    tsdf = vol[0]
    depth, _, T = frames[3]
    ref_cw = f32(np.linalg.inv(frames[2][2]))
    gen = torch.Generator().manual_seed(11)
    parts = random_particles(3071, gen)
    pose0 = np.asarray(T, np.float64) @ make_pose([0.01, -0.01, 0.005], [0.02, 0.0, -0.01])
    seen_ok = set()
    for stride, s in ((16, [0.05] * 6), (8, [0.01, 0.02, 0.01, 0.005, 0.01, 0.02]), (16, [1e-6] * 6)):
        pts = backproject(depth, stride)
        scale = np.asarray(s, np.float64)
        got = ops.ro_step(pts, parts, scale, pose0, ref_cw, intr, (640, 480), tsdf, dims, geom, 200)
        sums, cnts = ops.ro_fitness(pts, parts, torch.from_numpy(scale).float(), torch.from_numpy(pose0).float(),
                                    ref_cw, intr, (640, 480), tsdf, dims, geom)
        want = ref.ro_update(sums.numpy(), cnts.numpy(), parts.numpy(), scale, pose0, 200)
        assert got.ok == want.ok and got.count0 == want.count0 and got.n_better == want.n_better
        np.testing.assert_allclose(got.pose, want.pose, rtol=0, atol=1e-12)
        assert abs(got.fit - want.fit) < 1e-12 and abs(got.fit0 - want.fit0) < 1e-15
        np.testing.assert_allclose(got.delta, want.delta, rtol=0, atol=1e-12)
        seen_ok.add(got.ok)
        if got.ok:
            assert got.fit < got.fit0  # the weighted fit of the advantage set beats the current pose
    assert seen_ok == {True, False}, "the cases should include a failed iteration (tiny search size)"


# ----------------------------------------------------------------------------------------------- integrate
@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_integrate_random_poses(level, monkeypatch):
    monkeypatch.setenv("PROFUSION_SIMD_MAX", str(level))  # integrate has scalar and AVX-512 paths
    gen = torch.Generator().manual_seed(5)
    dims = (96, 64, 128)
    geom = f32([-0.96, -0.64, 0.0, 0.02])
    intr = f32([300.0, 310.0, 79.5, 59.5])
    H, W = 120, 160
    vk, vr = new_volume(dims), new_volume(dims)
    for it in range(4):
        depth = 0.5 + 2.0 * torch.rand(H, W, generator=gen)
        depth[torch.rand(H, W, generator=gen) < 0.1] = 0.0
        depth[torch.rand(H, W, generator=gen) < 0.05] = float("nan")
        color = torch.randint(0, 256, (H, W, 3), generator=gen, dtype=torch.uint8)
        T = make_pose(torch.randn(3, generator=gen).numpy() * 0.2, torch.randn(3, generator=gen).numpy() * 0.2)
        cw = f32(np.linalg.inv(T))
        col = color if it % 2 == 0 else None
        tk = ops.integrate(depth, col, intr, cw, *vk, dims, geom, 0.08, 3, 2.2, 1 + it % 3)
        tr = ref.integrate(depth, col, intr, cw, *vr, dims, geom, 0.08, 3, 2.2, 1 + it % 3)
        assert len(tk) > 10 and torch.equal(tk, tr)
        assert bool((tk[1:] > tk[:-1]).all())
        assert torch.equal(vk[1], vr[1])
        assert float((vk[0].float() - vr[0].float()).abs().max()) <= 2e-3
        assert int((vk[2].int() - vr[2].int()).abs().max()) <= 1
    assert int(vk[1].max()) == 3  # max_weight cap reached


@pytest.mark.parametrize("impl", ["reference"] + [f"simd{lv}" for lv in LEVELS])
def test_integrate_plane_semantics(impl, monkeypatch):
    use_ref = impl == "reference"
    if not use_ref:
        monkeypatch.setenv("PROFUSION_SIMD_MAX", impl[4:])
    dims = (128, 96, 104)
    vs = 0.01
    geom = f32([-0.64, -0.48, 0.5, vs])
    H, W = 480, 640
    intr = f32([525.0, 525.0, 319.5, 239.5])
    depth = torch.ones(H, W)
    tsdf, weight, rgb = new_volume(dims)
    color = torch.full((H, W, 3), 200, dtype=torch.uint8)
    fn = ref.integrate if use_ref else ops.integrate
    touched = fn(depth, color, intr, f32(np.eye(4)), tsdf, weight, rgb, dims, geom, 0.05, 40, 4.0, 2)
    assert len(touched) > 0
    ks = torch.arange(dims[2])
    idx = ref.brick_voxel_index(torch.full_like(ks, 64), torch.full_like(ks, 48), ks, dims)
    col = tsdf[idx].float()
    zc = 0.5 + (ks.float() + 0.5) * vs
    front = (zc > 0.96) & (zc < 0.995)
    behind = (zc > 1.005) & (zc < 1.04)
    assert bool((col[front] > 0).all()) and bool((col[behind] < 0).all())
    # zero crossing by linear interpolation along z
    s = torch.nonzero((col[:-1] > 0) & (col[1:] <= 0)).flatten()
    assert len(s) == 1
    k = int(s[0])
    z0 = float(zc[k] + vs * col[k] / (col[k] - col[k + 1]))
    assert abs(z0 - 1.0) < vs
    assert int(weight[idx[front]].min()) == 1 and bool((rgb[idx[front]] == 200).all())
    far = zc > 1.1
    assert bool((weight[idx[far]] == 0).all()) and bool((col[far] == 1.0).all())


@needs_ext
def test_integrate_checks():
    dims = (16, 16, 16)
    v = new_volume(dims)
    with pytest.raises(RuntimeError, match="depth must be HxW"):
        ops.integrate(torch.zeros(4, 4, dtype=torch.float64), None, f32([1, 1, 0, 0]), f32(np.eye(4)), *v, dims,
                      f32([0, 0, 0, 0.1]), 0.1)
    with pytest.raises(RuntimeError, match="tsdf must be"):
        ops.integrate(torch.zeros(4, 4), None, f32([1, 1, 0, 0]), f32(np.eye(4)), v[0][:-1], v[1], v[2], dims,
                      f32([0, 0, 0, 0.1]), 0.1)


# ----------------------------------------------------------------------------------------------- fallback
def test_force_reference_subprocess():
    code = ("import warnings\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    import profusion_live.ops as o\n"
            "    import profusion_live.ops as o2\n"
            "print(o.backend()); print(sum('reference' in str(x.message) for x in w)); print(o.simd_levels())\n"
            "import numpy as np, torch\n"
            "t = torch.ones(16**3 + 16, dtype=torch.float16); t[:16**3:3] = 0.25\n"
            "P = torch.rand(64, 6) - 0.5; P[0] = 0\n"
            "pts = torch.rand(50, 3) * 0.8 + torch.tensor([0.4, 0.4, 0.4])\n"
            "r = o.ro_step(pts, P, np.full(6, 0.05), np.eye(4), torch.eye(4), torch.tensor([50., 50., 10., 10.]),"
            " (100, 100), t, (16, 16, 16), torch.tensor([0., 0., 0., 0.1]), 200)\n"
            "print(r.pose.shape, type(r.ok).__name__, 0 < r.count0 <= 50, type(r).__name__)\n")
    env = dict(os.environ, PROFUSION_FORCE_REFERENCE="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=False)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split("\n")
    assert lines[0] == "torch reference" and lines[1] == "1" and lines[2] == "[]"
    assert lines[3] == "(4, 4) bool True RoStep", lines[3]  # ro_step through the reference


# ----------------------------------------------------------------------------------------------- guards
@pytest.mark.parametrize("vs", [0.0, -0.01, math.inf, math.nan])
def test_voxel_size_must_be_finite_and_positive(vs):
    """The kernels divide by the voxel size (integrate converts 2 trunc / (4 vs) to int): 0 / inf / NaN never
    reach them. ops.volume_geom (the one maker of geom) and the volume raise ConfigError; the C++ ops refuse a
    geom with such a voxel size themselves (TORCH_CHECK)."""
    from profusion_live.errors import ConfigError
    from profusion_live.fusion.volume import TSDFVolume

    with pytest.raises(ConfigError, match="voxel size must be a finite number > 0"):
        ops.volume_geom((0.0, 0.0, 0.0), vs)
    with pytest.raises(ConfigError, match="voxel size must be a finite number > 0"):
        TSDFVolume((16, 16, 16), vs, np.zeros(3), trunc=0.04)
    assert ops.volume_geom((0.5, -1.0, 2.0), 0.02).tolist() == f32([0.5, -1.0, 2.0, 0.02]).tolist()


@needs_ext
@pytest.mark.parametrize("vs", [0.0, math.inf])
def test_kernels_refuse_a_bad_voxel_size(vs):
    dims = (16, 16, 16)
    tsdf, w, rgb = new_volume(dims)
    geom = f32([0, 0, 0, vs])
    eye = f32(np.eye(4))
    with pytest.raises(RuntimeError, match=r"voxel size \(geom\[3\]\) must be a finite number > 0"):
        torch.ops.profusion.integrate(torch.ones(8, 8), torch.empty(0, dtype=torch.uint8), f32([8, 8, 4, 4]), eye,
                                      tsdf, w, rgb, *dims, geom, 0.04, 40, 8.0, 2)
    with pytest.raises(RuntimeError, match="voxel size"):
        ops.ro_fitness(f32([[0.1, 0.1, 0.5]]), torch.zeros(2, 6), torch.ones(6), eye, eye, f32([8, 8, 4, 4]), (8, 8),
                       tsdf, dims, geom)
    with pytest.raises(RuntimeError, match="voxel size"):
        ops.refine_accumulate(f32([[0.1, 0.1, 0.5]]), np.eye(4), tsdf, dims, geom, 0.04)
    with pytest.raises(RuntimeError, match="trunc must be a finite number > 0"):
        torch.ops.profusion.integrate(torch.ones(8, 8), torch.empty(0, dtype=torch.uint8), f32([8, 8, 4, 4]), eye,
                                      tsdf, w, rgb, *dims, f32([0, 0, 0, 0.01]), math.inf, 40, 8.0, 2)
    assert bool((w == 0).all()), "a refused call writes nothing"


@pytest.mark.parametrize("vs", ["0", "inf"])
def test_cli_refuses_a_bad_voxel_size(tmp_path, vs):
    """--voxel-size 0 / inf: one clear line and exit 1, no traceback."""
    r = subprocess.run([sys.executable, "-m", "profusion_live.cli.main", "reconstruct", str(TUM), "--out",
                        str(tmp_path / "o"), "--voxel-size", vs, "--no-mesh", "-q"],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(Path(
                           __file__).resolve().parents[1])}, check=False)
    assert r.returncode == 1, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "voxel_size" in lines[0], r.stderr[-2000:]


def _loop_case(n_sets: int):
    dims = (16, 16, 16)
    tsdf, _, _ = new_volume(dims)
    geom = f32([-0.08, -0.08, 0.2, 0.01])
    sets = [torch.zeros(n_sets, 4, 6)]
    depth = torch.full((24, 32), 0.3)
    from profusion_live.frame import Intrinsics
    intr = Intrinsics(20.0, 20.0, 16.0, 12.0, 32, 24)
    start = ops.RoStep(np.eye(4), 0.5, True, np.full(6, 0.01), 0.5, 10, 1)
    params = ops.RoLoopParams(0.09, 6, True, 0.003, 0.3, 200, simd=0)
    return (depth, intr, 0.1, 8.0, sets, [4], start, f32(np.eye(4)), f32([20.0, 20.0, 16.0, 12.0]), (32, 24), tsdf,
            dims, geom, params)


def test_ro_loop_needs_a_particle_set():
    """n_sets = 0 would be `it % 0` in the loop: ops.ro_loop raises ConfigError, the op itself refuses
    (TORCH_CHECK), and RoLoopParams refuses no iterations / no advantage set."""
    from profusion_live.errors import ConfigError

    with pytest.raises(ConfigError, match=r"sets\[l\] must be \[n_sets >= 1, K, 6\]"):
        ops.ro_loop(*_loop_case(0))
    with pytest.raises(ConfigError, match="must be >= 1"):
        ops.RoLoopParams(0.09, 0, True, 0.003, 0.3, 200)
    with pytest.raises(ConfigError, match="must be >= 1"):
        ops.RoLoopParams(0.09, 20, True, 0.003, 0.3, 0)
    if not ops.has_kernel("ro_loop"):
        return
    depth, intr, dmin, dmax, sets, strides, start, cw, ri, size, tsdf, dims, geom, p = _loop_case(0)
    args = (depth, intr.fx, intr.fy, intr.cx, intr.cy, dmin, dmax, sets, strides, torch.from_numpy(start.pose),
            torch.from_numpy(start.delta), start.fit, start.ok, cw, ri, *size, tsdf, *dims, geom, p.s0, p.iterations,
            p.early_stop, p.early_trans, p.early_rot_deg, p.max_advantage, p.simd, p.budget_s,
            p.budget_min_iterations)
    with pytest.raises(RuntimeError, match=r"n_sets >= 1"):
        torch.ops.profusion.ro_loop(*args)
    r = ops.ro_loop(*_loop_case(2))  # with sets it runs: a RoLoopResult
    assert isinstance(r, ops.RoLoopResult) and r.iterations >= 1 and r.pose.shape == (4, 4)
