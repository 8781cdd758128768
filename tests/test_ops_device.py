"""The ops on every device: torch.library.opcheck on the CPU ops (here) and the CUDA ops (on a GPU), CUDA vs
CPU results (tests marked ``device``, skipped with the reason where CUDA cannot run), the one-line error of a
build without CUDA, and the --device resolution."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from test_ops import TUM, TUM_INTR, f32, load_tum, make_pose, new_volume, random_particles, tum_volume

from profusion_live import ops
from profusion_live.errors import BackendError, ConfigError
from profusion_live.ops.device import cuda_usable, resolve_device

needs_ext = pytest.mark.usefixtures("kernels")
CUDA_OK, CUDA_WHY = cuda_usable() if ops.has_kernel("ro_fitness") else (False, "no C++ kernels")
needs_cuda = [pytest.mark.device, pytest.mark.skipif(not CUDA_OK, reason=f"CUDA kernels cannot run here: {CUDA_WHY}")]
P = torch.ops.profusion if ops.has_kernel("ro_fitness") else None


# --------------------------------------------------------------------------------------------------- inputs
class Case:
    """A real volume (2 TUM frames fused on the CPU) and a third frame to track, on one device."""

    def __init__(self, device: str = "cpu") -> None:
        frames = load_tum(3)
        T0 = frames[0][2]
        self.dims, geom = tum_volume(T0, 0.02, 128)
        tsdf, w, rgb = new_volume(self.dims)
        intr = f32(TUM_INTR)
        for d, c, T in frames[:2]:
            ops.integrate(d, c, intr, f32(np.linalg.inv(T)), tsdf, w, rgb, self.dims, geom, 0.08, 40, 5.0, 2)
        dev = torch.device(device)
        self.tsdf, self.weight, self.rgb, self.geom = (t.to(dev) for t in (tsdf, w, rgb, geom))
        self.depth, self.color, self.T = frames[2][0].to(dev), frames[2][1].to(dev), frames[2][2]
        self.T_ref = frames[1][2]
        self.ref_cw = f32(np.linalg.inv(self.T_ref)).to(dev)
        self.intr = intr.to(dev)
        self.dev = dev
        gen = torch.Generator().manual_seed(3)
        self.particles = random_particles(512, gen).to(dev)
        self.sets = [torch.stack([random_particles(k, gen) for _ in range(3)]).to(dev) for k in (512, 256)]

    def points(self, stride: int = 8, v0: int = 5) -> torch.Tensor:
        fx, fy, cx, cy = TUM_INTR
        return P.ro_sample_points(self.depth, stride, v0, fx, fy, cx, cy, 0.1, 5.0)

    def fitness_args(self, pts, scale=0.03, simd=0):
        s = torch.full((6,), scale, dtype=torch.float32, device=self.dev)
        pose = torch.from_numpy(self.T.astype(np.float32)).to(self.dev)
        return (pts, self.particles, s, pose, self.ref_cw, self.intr, 640, 480, self.tsdf, *self.dims, self.geom, simd)

    def step_args(self, pts, scale=0.03, simd=0):
        s = torch.full((6,), scale, dtype=torch.float64, device=self.dev)
        pose = torch.from_numpy(self.T).to(self.dev)
        return (pts, self.particles, s, pose, self.ref_cw, self.intr, 640, 480, self.tsdf, *self.dims, self.geom, 200,
                simd)

    def loop_args(self, simd=0, iterations=12):
        fx, fy, cx, cy = TUM_INTR
        pose = torch.from_numpy(self.T).to(self.dev)
        delta = torch.full((6,), 0.01, dtype=torch.float64, device=self.dev)
        return (self.depth, fx, fy, cx, cy, 0.1, 5.0, self.sets, [16, 8], pose, delta, 0.4, True, self.ref_cw,
                self.intr, 640, 480, self.tsdf, *self.dims, self.geom, 0.09, iterations, True, 0.003, 0.3, 200, simd,
                0.0, 4)

    def register_args(self):
        T = f32(make_pose([0.01, -0.02, 0.005], [0.025, 0.0, 0.002]))  # a colour camera 2.5 cm beside the depth
        return (self.depth, self.intr, T.to(self.dev), self.intr, 640, 480, 0.05, 8)

    def integrate_args(self):
        cw = f32(np.linalg.inv(self.T)).to(self.dev)
        return (self.depth, self.color, self.intr, cw, self.tsdf.clone(), self.weight.clone(), self.rgb.clone(),
                *self.dims, self.geom, 0.08, 40, 5.0, 2)

    def integrate_mark_args(self):
        cw = f32(np.linalg.inv(self.T)).to(self.dev)
        return (self.depth, self.intr, cw, *self.dims, self.geom, 0.08, 5.0, 2)

    def integrate_ex_args(self, deintegrate=False):
        pw = torch.rand(self.depth.shape, generator=torch.Generator().manual_seed(5)).clamp_(0.05, 1.0).to(self.dev)
        return (*self.integrate_args(), pw, 4, deintegrate)

    def refine_args(self, pts, simd=0):
        pose = torch.from_numpy(self.T).to(self.dev)
        return (pts, pose, self.tsdf, *self.dims, self.geom, 0.08, 0.01, simd)


@pytest.fixture(scope="module")
def cpu_case():
    if P is None:
        pytest.skip("profusion_live._C not built")
    return Case("cpu")


@pytest.fixture(scope="module")
def cuda_case():
    return Case("cuda")


# --------------------------------------------------------------------------------------------------- CPU (here)
OPS = ["ro_sample_points", "ro_fitness", "ro_step", "ro_loop", "integrate", "integrate_mark", "register_depth"]
CPU_ONLY_OPS = ["integrate_ex", "refine_accumulate"]  # no CUDA body yet (bindings_cuda.cpp: cpu_only)


def _args(case: Case, name: str):
    pts = case.points()
    return {"ro_sample_points": (case.depth, 8, 5, *TUM_INTR, 0.1, 5.0), "ro_fitness": case.fitness_args(pts),
            "ro_step": case.step_args(pts), "ro_loop": case.loop_args(iterations=6),
            "integrate": case.integrate_args(), "register_depth": case.register_args(),
            "integrate_mark": case.integrate_mark_args(),
            "integrate_ex": case.integrate_ex_args(), "refine_accumulate": case.refine_args(pts)}[name]


@needs_ext
@pytest.mark.parametrize("name", OPS + CPU_ONLY_OPS)
def test_opcheck_cpu(cpu_case, name):
    torch.library.opcheck(getattr(P, name), _args(cpu_case, name))


@needs_ext
def test_opcheck_covers_every_kernel_op():
    """Every op of the library is opcheck-ed above, but the host utilities (cpu_simd_level, cuda_built,
    advise_hugepage: no tensor result, nothing to trace)."""
    text = (Path(__file__).resolve().parents[1] / "kernels" / "bindings.cpp").read_text()
    defined = set(re.findall(r'm\.def\("(\w+)\(', text))
    assert defined - {"cpu_simd_level", "cuda_built", "advise_hugepage"} == set(OPS + CPU_ONLY_OPS)


@needs_ext
def test_build_without_cuda_gives_one_clear_line():
    if ops.cuda_built():
        pytest.skip("this build has the CUDA kernels")
    ks = torch._C.DispatchKeySet(torch._C.DispatchKey.CUDA)
    for name in OPS + CPU_ONLY_OPS:  # the CUDA slot of every op holds the stub of bindings.cpp
        with pytest.raises(RuntimeError, match=f"profusion::{name}: profusion_live._C was built without CUDA"):
            getattr(P, name).default.redispatch(ks, *(_args_stub(name)))


def _args_stub(name: str):
    z = torch.zeros(1)
    return {"ro_sample_points": (torch.zeros(4, 4), 1, 1, 1.0, 1.0, 1.0, 1.0, 0.1, 8.0),
            "ro_fitness": (z, z, z, z, z, z, 1, 1, z, 8, 8, 8, z, -1),
            "ro_step": (z, z, z, z, z, z, 1, 1, z, 8, 8, 8, z, 1, -1),
            "ro_loop": (z, 1.0, 1.0, 1.0, 1.0, 0.1, 8.0, [z], [1], z, z, 0.5, True, z, z, 1, 1, z, 8, 8, 8, z, 0.09,
                        2, True, 0.003, 0.3, 1, -1, 0.0, 4),
            "integrate": (z, z, z, z, z, z, z, 8, 8, 8, z, 0.04, 40, 8.0, 2),
            "integrate_mark": (z, z, z, 8, 8, 8, z, 0.04, 8.0, 2),
            "integrate_ex": (z, z, z, z, z, z, z, 8, 8, 8, z, 0.04, 40, 8.0, 2, z, 1, False),
            "refine_accumulate": (z, z, z, 8, 8, 8, z, 0.04, 0.01, -1),
            "register_depth": (z, z, z, z, 1, 1, 0.05, 8)}[name]


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA_OK else "cpu")
    with pytest.raises(BackendError, match="unknown device"):
        resolve_device("gpu")
    if not CUDA_OK:
        with pytest.raises(BackendError, match="--device cuda requested but"):
            resolve_device("cuda")


def test_config_rejects_unknown_device():
    from profusion_live.config import VolumeConfig, resolve_volume
    assert resolve_volume(VolumeConfig(device="cuda:1"), "tum").device == "cuda:1"
    with pytest.raises(ConfigError, match="volume.device"):
        resolve_volume(VolumeConfig(device="tpu"), "tum")


@needs_ext
def test_frame_points_tensor_shares_the_cpu_samples(cpu_case):
    from profusion_live.frame import Intrinsics
    from profusion_live.tracking.ro import FramePoints
    fp = FramePoints(cpu_case.depth.numpy(), Intrinsics(*TUM_INTR, 640, 480))
    t = fp.sample_tensor(16, 5)
    a = fp.sample(16, 5)
    assert t.device.type == "cpu" and np.shares_memory(t.numpy(), a) and len(a) > 100


# --------------------------------------------------------------------------------------------------- CUDA
def test_cuda_usable_where_required():
    """benchmarks/device_check.sh sets PROFUSION_REQUIRE_CUDA=1: there the CUDA tests must run, not skip."""
    if os.environ.get("PROFUSION_REQUIRE_CUDA") != "1":
        pytest.skip("PROFUSION_REQUIRE_CUDA is not set")
    assert CUDA_OK, CUDA_WHY


def _cuda(fn):
    for mk in needs_cuda:
        fn = mk(fn)
    return fn


@_cuda
@pytest.mark.parametrize("name", OPS)
def test_opcheck_cuda(cuda_case, name):
    torch.library.opcheck(getattr(P, name), _args(cuda_case, name))


@_cuda
def test_cuda_sample_points_equal_cpu(cpu_case, cuda_case):
    for stride, v0 in ((32, 5), (16, 11), (8, 3), (4, 4), (1, 1)):
        a = cpu_case.points(stride, v0)
        b = cuda_case.points(stride, v0)
        assert b.device.type == "cuda" and torch.equal(a, b.cpu()), (stride, v0)


@_cuda
@pytest.mark.parametrize("scale", [0.005, 0.03, 0.2])
def test_cuda_fitness_matches_cpu(cpu_case, cuda_case, scale):
    pts = cpu_case.points(8, 5)
    s_c, n_c = P.ro_fitness(*cpu_case.fitness_args(pts, scale, simd=0))  # scalar path: no FMA, as CUDA
    s_g, n_g = P.ro_fitness(*cuda_case.fitness_args(pts.cuda(), scale))
    assert n_g.device.type == "cuda"
    assert torch.equal(n_c, n_g.cpu())  # counts exact
    torch.testing.assert_close(s_g.cpu().double(), s_c.double(), rtol=1e-5, atol=1e-4)


@_cuda
def test_cuda_fitness_random_volume():
    gen = torch.Generator().manual_seed(0)
    dims = (64, 48, 80)
    nvox = dims[0] * dims[1] * dims[2]
    tsdf = (torch.rand(nvox + 16, generator=gen) * 2 - 1).half()
    geom = f32([-0.64, -0.48, 0.1, 0.02])
    pts = torch.stack([torch.rand(3000, generator=gen) * 1.2 - 0.6, torch.rand(3000, generator=gen) - 0.5,
                       torch.rand(3000, generator=gen) * 1.5 + 0.2], 1).contiguous()
    par = random_particles(2048, gen)
    args = (par, torch.full((6,), 0.05), f32(make_pose([0.02, -0.01, 0.03], [0.01, 0.0, -0.02])), torch.eye(4),
            f32(TUM_INTR), 640, 480)
    s_c, n_c = P.ro_fitness(pts, *args, tsdf, *dims, geom, 0)
    cu = [a.cuda() if isinstance(a, torch.Tensor) else a for a in args]
    s_g, n_g = P.ro_fitness(pts.cuda(), *cu, tsdf.cuda(), *dims, geom.cuda(), -1)
    assert torch.equal(n_c, n_g.cpu())
    torch.testing.assert_close(s_g.cpu().double(), s_c.double(), rtol=1e-5, atol=1e-4)


@_cuda
def test_cuda_step_matches_cpu(cpu_case, cuda_case):
    pts = cpu_case.points(8, 5)
    c = ops.RoStep.unpack(P.ro_step(*cpu_case.step_args(pts, simd=0)).numpy())
    g = ops.RoStep.unpack(P.ro_step(*cuda_case.step_args(pts.cuda())).cpu().numpy())
    assert g.ok == c.ok and g.count0 == c.count0
    assert abs(g.n_better - c.n_better) <= 1  # a fit within float rounding of fit0 may flip
    np.testing.assert_allclose(g.pose, c.pose, rtol=1e-5, atol=1e-6)
    assert abs(g.fit - c.fit) <= 1e-6 + 1e-5 * abs(c.fit)


@_cuda
def test_cuda_loop_matches_cpu_and_graph_replay_is_exact(cpu_case, cuda_case, monkeypatch):
    o_c = P.ro_loop(*cpu_case.loop_args(simd=0))
    outs = []
    for graph in ("1", "1", "0"):  # capture, replay, plain launches
        monkeypatch.setenv("PROFUSION_CUDA_GRAPH", graph)
        outs.append(P.ro_loop(*cuda_case.loop_args()).cpu())
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])  # deterministic kernels
    c, g = ops.RoLoopResult.unpack(o_c.numpy()), ops.RoLoopResult.unpack(outs[0].numpy())
    assert np.linalg.norm(c.pose[:3, 3] - g.pose[:3, 3]) < 5e-4
    assert abs(c.fit - g.fit) < 1e-3


@_cuda
def test_cuda_integrate_equals_cpu(cpu_case, cuda_case, monkeypatch):
    monkeypatch.setenv("PROFUSION_SIMD_MAX", "0")
    a_c = cpu_case.integrate_args()
    t_c = P.integrate(*a_c)
    a_g = cuda_case.integrate_args()
    t_g = P.integrate(*a_g)
    assert t_g.device.type == "cuda" and torch.equal(t_c, t_g.cpu())
    for i in (4, 5, 6):  # tsdf, weight, rgb bit for bit
        assert torch.equal(a_c[i], a_g[i].cpu()), i


@_cuda
def test_cuda_register_depth_equals_cpu(cpu_case, cuda_case):
    a = P.register_depth(*cpu_case.register_args())
    b = P.register_depth(*cuda_case.register_args())
    assert b.device.type == "cuda" and (a > 0).float().mean() > 0.5
    assert torch.equal(a, b.cpu())  # z-buffer minima do not depend on the order


@_cuda
def test_cuda_reconstruction_matches_cpu_ate(tmp_path):
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct
    reps = {}
    for dev in ("cpu", "cuda"):
        cfg = load_config().with_overrides(volume={"device": dev})
        reps[dev] = reconstruct(TUM, tmp_path / dev, cfg, progress=False, mesh=False)
    assert reps["cuda"]["device"].startswith("cuda") and reps["cpu"]["device"] == "cpu"
    assert reps["cuda"]["tracked"] >= reps["cpu"]["tracked"] - 1
    assert abs(reps["cuda"]["ate"]["rmse_cm"] - reps["cpu"]["ate"]["rmse_cm"]) <= 0.2
