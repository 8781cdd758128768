"""The RO cache of sparse volumes (fusion/ro_cache.py, kernels/ro/ro_fitness_cpu.cpp): it mirrors the pool
exactly and RO's results are bit-identical with it, without it and on a dense grid."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import shared_seq
from test_ops import f32, random_particles
from test_refine import K, render, room_poses

from profusion_live import ops
from profusion_live.fusion.volume import TSDFVolume

needs_simd = pytest.mark.skipif(1 not in ops.simd_levels(), reason="the RO cache serves the AVX2 / AVX-512 paths")
pytestmark = [pytest.mark.usefixtures("kernels"), needs_simd]
SIMD = [lv for lv in ops.simd_levels() if lv >= 1]  # the levels that read the cache
VS = 1.0 / 32


def cache_matches_pool(vol: TSDFVolume) -> int:
    """Asserts the cache holds the pool's tsdf over its whole cube (empty bricks included); returns how many
    allocated bricks it holds."""
    rc = vol._ro_cache
    assert rc is not None and rc.lo is not None
    nb = rc.nb
    cc = np.stack(np.meshgrid(*[np.arange(nb)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rel = cc + rc.lo - vol.brick_offset
    inwin = np.all((rel >= 0) & (rel < np.array(vol.brick_dims)), axis=1)
    cache = rc.tsdf[: nb ** 3 * 512].view(-1, 512).numpy()
    assert np.all(cache[~inwin] == 1.0)  # outside the window: unobserved
    ids = vol._coords_to_ids(rel[inwin] + vol.brick_offset)
    assert np.array_equal(cache[inwin].view(np.uint16), vol.bricks(ids)[0].view(np.uint16))
    return int(vol.touched[ids].sum())


def _volume(side: float, **kw) -> TSDFVolume:
    return TSDFVolume((64, 64, 64), VS, np.array([0.5, 0.4, 0.3]), trunc=0.1, depth_max=6.0, sparse=True,
                      ro_cache=side, **kw)


@pytest.mark.parametrize("side,weighting", [(0.75, "none"), (8.0, "none"), (8.0, "depth")])
def test_cache_follows_integration_deintegration_growth_and_clear(side, weighting):
    """After every write (integrate into a growing window, de-integrate) the cache equals the pool over its cube:
    a small cube is re-placed as the view moves (rebuilt from the pool), a large one stays and is written by the
    integration kernels (plain and weighted); clear() invalidates it."""
    vol = _volume(side, weighting=weighting)  # 0.75 m: 3 bricks a side, any move of the view's centre re-places it
    poses = room_poses(7)
    held = []
    for i, T in enumerate(poses):
        vol.integrate(render(T), None, K, T)
        held.append(cache_matches_pool(vol))
    assert vol.dims != (64, 64, 64)  # the window grew
    if side < 1:
        assert vol._ro_cache.rebuilds >= 2 and max(held) > 0
    else:  # placed once or twice: most frames' bricks reached it through the integration kernel only
        assert vol._ro_cache.rebuilds <= 2 and held[-1] > held[0] > 0
    vol.deintegrate(render(poses[3]), None, K, poses[3])
    cache_matches_pool(vol)
    assert vol.memory_bytes >= vol._ro_cache.nbytes
    vol.clear()
    assert vol.ro_args()["cache"] is None
    vol.integrate(render(poses[0]), None, K, poses[0])
    cache_matches_pool(vol)


def test_cache_is_invalidated_by_spilling(tmp_path):
    """Bricks evicted to disk read unobserved through the table: the cache is dropped and rebuilt, never stale."""
    vol = TSDFVolume((64, 64, 64), 1 / 128, np.array([1.5, 1.1, 0.5]), trunc=0.03, depth_max=6.0, sparse=True,
                     max_memory=20 * 2**20, spill=tmp_path / "spill", ro_cache=0.5)
    for T in room_poses() + room_poses()[::-1]:
        vol.integrate(render(T), None, K, T)
        cache_matches_pool(vol)
    assert vol._spill_files


@pytest.fixture(scope="module")
def fused():
    """The analytic room fused into a dense grid and into sparse volumes of the same window with a cube covering
    the view, a cube covering part of it, and no cache."""
    kw = dict(trunc=0.1, depth_max=6.0)
    org = np.array([-0.0625, -0.0625, -0.0625])
    vols = {"dense": TSDFVolume((112, 80, 120), VS, org, **kw),
            "table": TSDFVolume((112, 80, 120), VS, org, sparse=True, grow=False, **kw),
            "big": TSDFVolume((112, 80, 120), VS, org, sparse=True, grow=False, ro_cache=6.0, **kw),
            "part": TSDFVolume((112, 80, 120), VS, org, sparse=True, grow=False, ro_cache=2.5, **kw)}
    for T in room_poses()[:-1]:
        for v in vols.values():
            v.integrate(render(T), None, K, T)
    return vols


@pytest.mark.parametrize("level", SIMD)
def test_ro_ops_are_bit_identical_with_the_cache(fused, level):
    """ro_fitness (edge and inner points, fully and partly cached) and ro_step give exactly the table path's and
    the dense grid's results, on every SIMD level that reads the cache."""
    gen = torch.Generator().manual_seed(3)
    T = room_poses()[-1]
    depth = render(T)
    v, u = np.mgrid[5:K.height:8, 5:K.width:8]
    d = depth[v, u]
    ok = d > 0
    pts = torch.from_numpy(np.stack([(u[ok] - K.cx) / K.fx * d[ok], (v[ok] - K.cy) / K.fy * d[ok], d[ok]], 1)).float()
    parts = random_particles(1024, gen)
    ref_T = room_poses()[-2]
    ref_cw = f32(np.linalg.inv(ref_T))
    intr = f32([K.fx, K.fy, K.cx, K.cy])
    assert fused["big"].ro_args()["cache"] is not None and fused["part"].ro_args()["cache"] is not None
    for scale in (f32([0.3] * 6), f32([0.01] * 6)):
        out = {name: ops.ro_fitness(pts, parts, scale, f32(T), ref_cw, intr, (K.width, K.height), vol.tsdf, vol.dims,
                                    vol.geom, simd=level, **vol.ro_args())
               for name, vol in fused.items()}
        for name in ("table", "big", "part"):
            assert torch.equal(out[name][0], out["dense"][0]) and torch.equal(out[name][1], out["dense"][1]), name
        assert int(out["dense"][1].min()) > 0
        # the cache is read (edge points at the large search size, inner ones at the small): with its values
        # zeroed, the fully (and at the small size the partly) cached volume scores lower sums
        for name in ("big", "part") if float(scale[0]) < 0.1 else ("big",):
            rc = fused[name]._ro_cache
            keep = rc.tsdf.clone()
            rc.tsdf.zero_()
            s0, c0 = ops.ro_fitness(pts, parts, scale, f32(T), ref_cw, intr, (K.width, K.height), fused[name].tsdf,
                                    fused[name].dims, fused[name].geom, simd=level, **fused[name].ro_args())
            rc.tsdf.copy_(keep)
            assert torch.equal(c0, out["dense"][1]) and float(s0.sum()) < 0.95 * float(out["dense"][0].sum()), name
    steps = {name: ops.ro_step(pts, parts, np.full(6, 0.02), T, ref_cw, intr, (K.width, K.height), vol.tsdf, vol.dims,
                               vol.geom, 200, simd=level, **vol.ro_args()) for name, vol in fused.items()}
    for name, st in steps.items():
        assert np.array_equal(st.pose, steps["dense"].pose) and st.fit == steps["dense"].fit, name


def test_reconstruction_trajectory_identical_with_and_without_cache():
    """A sparse reconstruction of real TUM frames gives the same trajectory, bit for bit, with the RO cache as
    without it (and the cache was used: it was placed)."""
    import dataclasses

    from profusion_live.config import load_config
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.reconstruct import Reconstruction

    frames = list(open_dataset(shared_seq("tum_fr1_rpy_first20"), max_frames=10))
    traj = {}
    for side in (0.0, 4.0):
        cfg = load_config(None)
        cfg = dataclasses.replace(cfg, volume=dataclasses.replace(cfg.volume, storage="sparse", ro_cache=side))
        rec = Reconstruction(cfg, "tum")
        rec.run(iter(frames), progress=False)
        assert (rec.volume._ro_cache is not None) == (side > 0)
        if side:
            assert rec.volume._ro_cache.lo is not None
        traj[side] = rec.trajectory()[1]
    assert np.array_equal(traj[0.0], traj[4.0])
