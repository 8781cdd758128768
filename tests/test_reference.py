"""tracking.method: reference — the paper's tracker exactly (tracking/reference.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_seq

from profusion_live.config import TrackingConfig, VolumeConfig, load_config
from profusion_live.errors import ConfigError
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import make_se3
from profusion_live.tracking.reference import ReferenceTracker
from profusion_live.tracking.tracker import Tracker, make_tracker

K = Intrinsics(100.0, 100.0, 39.5, 29.5, 80, 60)


class FakeNet:
    """A regressor at the binding boundary of the tracker: returns a fixed relative pose."""

    def __init__(self, T: np.ndarray) -> None:
        self.T = T
        self.calls = 0

    def relative_pose(self, prev, cur) -> np.ndarray:
        self.calls += 1
        return self.T


def _frame(i: int, depth: np.ndarray) -> RGBDFrame:
    return RGBDFrame(i, float(i), depth.astype(np.float32), None, K)


def _vol(dims=(64, 64, 64), vs=0.02, first=(0.5, 0.5, 0.1)) -> TSDFVolume:
    return TSDFVolume.around_camera(dims, vs, first, np.eye(4), trunc=0.06)


def _plane(z: float) -> np.ndarray:
    return np.full((60, 80), z, np.float32)


def test_method_selects_the_tracker_and_checks_starts():
    v = _vol()
    assert isinstance(make_tracker(v, TrackingConfig(), VolumeConfig()), Tracker)
    assert isinstance(make_tracker(v, TrackingConfig(method="reference"), VolumeConfig()), ReferenceTracker)
    with pytest.raises(ConfigError, match="'ours' or 'reference'"):
        make_tracker(v, TrackingConfig(method="paper"), VolumeConfig())
    with pytest.raises(ConfigError, match="'mix'.*'zero'"):
        make_tracker(v, TrackingConfig(method="reference", start="features"), VolumeConfig())
    assert load_config().tracking.method == "ours" and load_config().volume.carve_free_space is False


def test_failure_rule_network_won_keeps_its_pose_unfused_zero_won_fuses_previous():
    T_net = make_se3(np.eye(3), np.array([0.0, 0.0, 0.02]))
    # Frame 1 lies entirely outside the volume (8 m away in a 1.3 m grid): every candidate scores 1.0, no
    # iteration can succeed. Equal first-sweep fits: the tie goes to the network pose.
    for start, net in (("mix", FakeNet(T_net)), ("zero", None)):
        v = _vol()
        tr = ReferenceTracker(v, TrackingConfig(method="reference", start=start), VolumeConfig(), regressor=net)
        tr.process(_frame(0, _plane(0.5)))
        w0 = int(v.weight.numpy().sum())
        r = tr.process(_frame(1, _plane(7.9)))
        assert not r.ro.ok and r.ro.start_fits == [1.0] * (2 if net else 1)
        if net is not None:
            assert r.start_mode == "regressor" and not r.fused and r.state == "failed"
            assert np.allclose(r.pose, T_net)  # applied once
            assert int(v.weight.numpy().sum()) == w0 and np.allclose(tr.ref_pose, np.eye(4))
        else:
            assert r.start_mode == "zero" and r.fused and r.state == "tracked" and np.allclose(r.pose, np.eye(4))
            # zero-only (ROSEFusion) path: a failed first iteration re-derives s0 = 0.18 * fitness_0, carried on
            assert tr.s0_seq == pytest.approx(0.18 * 1.0) and tr.counters.s0_rederived == 1
            r2 = tr.process(_frame(2, _plane(0.5)))
            assert r2.ro.ok and tr.s0_seq == pytest.approx(0.18)


def test_depth_gate_refines_without_network_start_never_fuses():
    T_net = make_se3(np.eye(3), np.array([0.01, 0.0, 0.0]))
    net = FakeNet(T_net)
    v = _vol()
    tr = ReferenceTracker(v, TrackingConfig(method="reference"), VolumeConfig(), regressor=net)
    tr.process(_frame(0, _plane(0.5)))
    w0 = int(v.weight.numpy().sum())
    d = _plane(7.9)  # outside the volume: RO cannot succeed ...
    d[:, :40] = 0.0  # ... and only 50 % - 1 column valid: gated
    d[:, 40] = 0.0
    r = tr.process(_frame(1, d))
    assert r.state == "gated" and not r.fused and r.stats["candidates"] == ["zero"]
    assert np.allclose(r.pose, T_net)  # no successful iteration: previous x network pose
    assert int(v.weight.numpy().sum()) == w0 and np.allclose(tr.ref_pose, np.eye(4))
    # a gated frame whose RO succeeds keeps the refined pose (still not fused)
    d = _plane(0.5)
    d[:, :41] = 0.0
    r = tr.process(_frame(2, d))
    assert r.state == "gated" and not r.fused and r.ro.ok and np.allclose(r.pose, r.ro.pose)
    assert int(v.weight.numpy().sum()) == w0
    # beyond 8 m does not count as valid for the gate: 100 % > 0 but all at 9 m
    r = tr.process(_frame(3, _plane(9.0)))
    assert r.state == "gated"


def test_reference_fuses_every_depth_above_zero_and_carves():
    # A 10 m deep column of voxels: a wall at 9 m is fused in reference mode (no 8 m cap), not in ours.
    for method in ("reference", "ours"):
        v = TSDFVolume.around_camera((16, 16, 512), 0.02, (0.5, 0.5, 0.0), np.eye(4), trunc=0.06)
        tr = make_tracker(v, TrackingConfig(method=method), VolumeConfig())
        tr.process(_frame(0, _plane(9.0)))
        k = int((9.0 - v.origin[2]) / 0.02) - 1  # the voxel just in front of the wall
        import torch

        from profusion_live.ops._reference import brick_voxel_index

        idx = int(brick_voxel_index(torch.tensor([8]), torch.tensor([8]), torch.tensor([k]), v.dims)[0])
        w = int(v.weight.numpy()[idx])
        assert (w == 1) if method == "reference" else (w == 0)
        # carving: the free space in front of the wall (4 m from it) is observed in reference mode only
        kf = int((5.0 - v.origin[2]) / 0.02)
        idx = int(brick_voxel_index(torch.tensor([8]), torch.tensor([8]), torch.tensor([kf]), v.dims)[0])
        assert int(v.weight.numpy()[idx]) == (1 if method == "reference" else 0)


def test_zero_only_smooths_the_first_success_with_s0(monkeypatch):
    """Second iteration's search size: zero-only path 0.9 s_new + 0.1 s0 (first success smoothed with s0),
    mix path s_new (no smoothing: the previous iteration is the first)."""
    from profusion_live.tracking import reference as refmod

    for start, net in (("zero", None), ("mix", FakeNet(make_se3(np.eye(3), np.array([0.0, 0.0, 0.004]))))):
        v = _vol()
        tr = ReferenceTracker(v, TrackingConfig(method="reference", start=start), VolumeConfig(), regressor=net)
        tr.process(_frame(0, _plane(0.5)))
        calls = []
        real = refmod.ops.ro_step

        def spy(pts, parts, s, pose, *a, real=real, calls=calls, **kw):
            out = real(pts, parts, s, pose, *a, **kw)
            calls.append((np.array(s, dtype=np.float64), out))
            return out

        monkeypatch.setattr(refmod.ops, "ro_step", spy)
        r = tr.process(_frame(1, _plane(0.51)))
        monkeypatch.undo()
        n_first = 1 if start == "zero" else 2
        assert len(calls) == refmod.ITERATIONS + n_first - 1  # 20 iterations, no early stop
        assert all(np.allclose(calls[i][0], 0.09) for i in range(n_first))
        win = calls[r.ro.start_index][1]
        assert win.ok, "the first sweep should succeed here"
        a = np.asarray(win.delta, np.float64) + 1e-3
        s_new = 0.09 * win.fit * a / np.linalg.norm(a) + 1e-3
        want = 0.9 * s_new + 0.1 * 0.09 if start == "zero" else s_new
        np.testing.assert_allclose(calls[n_first][0], want, rtol=1e-12)


def test_reference_on_real_frames_tracks_and_cli_selects_it(tmp_path):
    from profusion_live.cli.main import main

    seq = shared_seq("tum_fr1_desk_first9")
    out = tmp_path / "ref"
    assert main(["reconstruct", str(seq), "--out", str(out), "--method", "reference", "--no-mesh", "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["tracked"] == 8 and rep["lost"] == 0 and rep["ate"]["rmse_cm"] < 2.0
    assert "method: reference" in (out / "config.yaml").read_text()
    assert rep["ro_iterations_mean"] == 20
