"""Free-space carving in the integration kernel (``carve_stride``): kernel vs reference, and what it does."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from profusion_live import ops
from profusion_live.ops import _reference as ref

LEVELS = ops.simd_levels()
needs_ext = pytest.mark.skipif(not LEVELS, reason="profusion_live._C not built")


def f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)


def new_volume(dims):
    n = dims[0] * dims[1] * dims[2]
    t = torch.ones(n + 16, dtype=torch.float16)
    return t, torch.zeros(n, dtype=torch.uint8), torch.zeros(n, 3, dtype=torch.uint8)


def pose(rotvec, t) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_carving_kernel_matches_reference(level, monkeypatch):
    monkeypatch.setenv("PROFUSION_SIMD_MAX", str(level))
    gen = torch.Generator().manual_seed(7)
    dims = (96, 64, 128)
    geom = f32([-0.96, -0.64, -0.2, 0.02])
    intr = f32([300.0, 310.0, 79.5, 59.5])
    H, W = 120, 160
    vk, vr, vn = new_volume(dims), new_volume(dims), new_volume(dims)
    for it in range(4):
        depth = 0.5 + 2.5 * torch.rand(H, W, generator=gen)
        depth[torch.rand(H, W, generator=gen) < 0.1] = 0.0
        depth[torch.rand(H, W, generator=gen) < 0.05] = float("nan")
        depth[:3] = 30.0  # far beyond the volume (no depth cap in reference mode): clipped to the box
        color = torch.randint(0, 256, (H, W, 3), generator=gen, dtype=torch.uint8)
        T = pose(torch.randn(3, generator=gen).numpy() * 0.2, torch.randn(3, generator=gen).numpy() * 0.2)
        cw = f32(np.linalg.inv(T))
        cs = 1 + it % 3
        dmax = float("inf") if it % 2 else 2.9
        tk = ops.integrate(depth, color, intr, cw, *vk, dims, geom, 0.08, 40, dmax, 2, carve_stride=cs)
        tr = ref.integrate(depth, color, intr, cw, *vr, dims, geom, 0.08, 40, dmax, 2, carve_stride=cs)
        tn = ops.integrate(depth, color, intr, cw, *vn, dims, geom, 0.08, 40, dmax, 2)
        assert torch.equal(tk, tr)
        assert len(tk) > len(tn) and bool(torch.isin(tn, tk).all())  # carving adds bricks, drops none
        assert torch.equal(vk[1], vr[1])
        assert float((vk[0].float() - vr[0].float()).abs().max()) <= 2e-3
        assert int((vk[2].int() - vr[2].int()).abs().max()) <= 1


@pytest.mark.parametrize("carve", [0, 2])
def test_carving_erases_a_surface_that_moved(carve):
    """A wall at 1.0 m, then at 1.5 m: with carving the voxels of the old wall are seen as free space and the
    old surface disappears; without, the old bricks are never visited again and the ghost stays."""
    dims = (128, 96, 160)
    vs = 0.01
    geom = f32([-0.64, -0.48, 0.3, vs])
    H, W = 120, 160
    intr = f32([130.0, 130.0, 79.5, 59.5])
    tsdf, weight, rgb = new_volume(dims)
    fn = ops.integrate if LEVELS else ref.integrate
    for z, n in ((1.0, 5), (1.5, 45)):
        for _ in range(n):
            fn(torch.full((H, W), z), None, intr, f32(np.eye(4)), tsdf, weight, rgb, dims, geom, 0.04, 40,
               float("inf"), 2, carve_stride=carve)
    ks = torch.arange(dims[2])
    idx = ref.brick_voxel_index(torch.full_like(ks, 64), torch.full_like(ks, 48), ks, dims)
    col = tsdf[idx].float()
    zc = 0.3 + (ks.float() + 0.5) * vs
    crossings = [float(zc[k]) for k in range(dims[2] - 1) if col[k] > 0 >= col[k + 1]]
    new_wall = [c for c in crossings if abs(c - 1.5) < 0.02]
    old_wall = [c for c in crossings if abs(c - 1.0) < 0.03]
    assert new_wall
    if carve:
        assert not old_wall and float(col[(zc > 0.97) & (zc < 1.03)].min()) > 0.5
    else:
        assert old_wall
