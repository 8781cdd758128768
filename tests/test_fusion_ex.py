"""Fusion weights falling with depth / grazing angle, and de-integration (subtract a frame's contribution)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_refine import K, render, room_poses

from profusion_live import ops
from profusion_live.errors import ConfigError
from profusion_live.fusion.volume import TSDFVolume, fusion_weights
from profusion_live.geometry import inv_se3
from profusion_live.ops import _reference as ref

needs_ext = pytest.mark.usefixtures("kernels")  # skips without profusion_live._C (fails with CI=true)


def _volume(weighting: str = "none") -> TSDFVolume:
    return TSDFVolume((168, 128, 184), 0.02, np.array([-0.08, -0.08, -0.08]), trunc=0.08, depth_max=6.0,
                      weighting=weighting)


def _color(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)


def _state(v: TSDFVolume):
    return v.tsdf.clone(), v.weight.clone(), v.rgb.clone()


def test_fusion_weights_fall_with_depth_and_grazing_angle():
    T = room_poses()[0]
    d = render(T)
    wd = fusion_weights(d, K, "depth")
    wa = fusion_weights(d, K, "depth_angle")
    assert fusion_weights(d, K, "none") is None
    assert wd.dtype == np.float32 and wd.shape == d.shape
    z = d.ravel()
    near, far = z < 1.0, z > 2.5
    assert np.all(wd.ravel()[near] == 1.0)
    np.testing.assert_allclose(wd.ravel()[far], np.maximum(1.0 / z[far] ** 2, 0.05), rtol=1e-5)
    assert np.all(wa <= wd + 1e-6) and np.all(wa > 0)
    # a plane at 0.8 m (full depth weight) seen at 75 degrees: the angle term is cos(75 deg) at the centre
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rx, ry = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    for deg in (0.0, 75.0):
        n = np.array([np.sin(np.radians(deg)), 0.0, np.cos(np.radians(deg))])
        zp = (0.8 * n[2] / (n[0] * rx + n[1] * ry + n[2])).astype(np.float32)  # through (0, 0, 0.8)
        wp = fusion_weights(zp, K, "depth_angle")
        ray = np.array([0.0, 0.0, 1.0])
        assert wp[240, 320] == pytest.approx(max(0.05, min(1.0, 1 / 0.8 ** 2)) * abs(n @ ray), rel=1e-2)
    dz = d.copy()
    dz[:10] = 0
    assert np.all(fusion_weights(dz, K, "depth_angle")[:10] == 0)
    with pytest.raises(ConfigError):
        fusion_weights(d, K, "bogus")
    with pytest.raises(ConfigError):
        _volume("bogus")


@needs_ext
@pytest.mark.parametrize("deintegrate", [False, True])
def test_weighted_kernel_matches_reference(deintegrate):
    poses = room_poses()
    vk, vr = _volume("depth_angle"), _volume("depth_angle")
    for i in range(3):
        for v in (vk, vr):
            v.integrate(render(poses[i]), _color(i), K, poses[i])
    T = poses[1] if deintegrate else poses[3]
    d, c = render(T), _color(1 if deintegrate else 3)
    pw = torch.from_numpy(fusion_weights(d, K, "depth_angle"))
    args = (torch.from_numpy(d), torch.from_numpy(c), torch.tensor(K.as_tuple(), dtype=torch.float32),
            torch.from_numpy(inv_se3(T).astype(np.float32)))
    tk = ops.integrate_ex(*args, vk.tsdf, vk.weight, vk.rgb, vk.dims, vk.geom, vk.trunc, vk.max_weight, vk.depth_max,
                          vk.mark_stride, pw, vk.weight_units, deintegrate)
    tr = ref.integrate(*args, vr.tsdf, vr.weight, vr.rgb, vr.dims, vr.geom, vr.trunc, vr.max_weight, vr.depth_max,
                       vr.mark_stride, pw, vr.weight_units, deintegrate)
    assert torch.equal(tk, tr)
    assert torch.equal(vk.weight, vr.weight)
    dt = (vk.tsdf.float() - vr.tsdf.float()).abs()
    assert float(dt.max()) <= 1e-3 and float((dt > 0).float().mean()) < 1e-4
    assert int((vk.rgb.int() - vr.rgb.int()).abs().max()) <= 1
    # weights are stored in units of 1/weight_units: a full-weight pixel adds weight_units
    assert vk.weight_units == 6 and int(vk.weight.max()) <= 4 * 6


@pytest.mark.parametrize("weighting", ["none", "depth_angle"])
def test_deintegrate_then_reintegrate_leaves_volume_unchanged(weighting):
    poses = room_poses()
    vol = _volume(weighting)
    frames = [(render(T), _color(i), T) for i, T in enumerate(poses[:5])]
    for d, c, T in frames:
        vol.integrate(d, c, K, T)
    before = _state(vol)
    d, c, T = frames[2]
    vol.deintegrate(d, c, K, T)
    mid = _state(vol)
    assert not torch.equal(mid[1], before[1])  # the frame's contribution really left the volume
    vol.integrate(d, c, K, T)
    t0, w0, c0 = before
    t1, w1, c1 = _state(vol)
    assert torch.equal(w1, w0)
    dt = (t1.float() - t0.float()).abs()
    assert float(dt.max()) <= 2e-3  # float16 rounding of the two running-average steps
    assert float((dt > 0).float().mean()) < 0.01
    assert int((c1.int() - c0.int()).abs().max()) <= 2


def test_deintegrating_the_only_frame_empties_the_volume():
    T = room_poses()[0]
    vol = _volume()
    d, c = render(T), _color(0)
    vol.integrate(d, c, K, T)
    assert int((vol.weight > 0).sum()) > 10000
    vol.deintegrate(d, c, K, T)
    assert int(vol.weight.sum()) == 0
    assert bool((vol.tsdf == 1.0).all()) and int(vol.rgb.sum()) == 0


def test_reference_deintegration_round_trip():
    poses = room_poses()
    nvox = 168 * 128 * 184
    tsdf, w, rgb = torch.ones(nvox + 16, dtype=torch.float16), torch.zeros(nvox, dtype=torch.uint8), \
        torch.zeros(nvox, 3, dtype=torch.uint8)
    geom = torch.tensor([-0.08, -0.08, -0.08, 0.02], dtype=torch.float32)
    intr = torch.tensor(K.as_tuple(), dtype=torch.float32)

    def run(i, de):
        T = poses[i]
        ref.integrate(torch.from_numpy(render(T)), torch.from_numpy(_color(i)), intr,
                      torch.from_numpy(inv_se3(T).astype(np.float32)), tsdf, w, rgb, (168, 128, 184), geom, 0.08,
                      40, 6.0, 2, None, 1, de)

    run(0, False)
    run(1, False)
    before = tsdf.clone(), w.clone()
    run(1, True)
    run(1, False)
    assert torch.equal(w, before[1])
    assert float((tsdf.float() - before[0].float()).abs().max()) <= 2e-3
