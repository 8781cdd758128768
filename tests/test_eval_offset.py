"""Evaluation honesty: ATE / orientation error at time offset 0 and at the best offset within +-50 ms."""
from __future__ import annotations

import numpy as np
import pytest

from profusion_live.eval.trajectory import TrajectoryError, interpolate_poses, time_offset_scan
from profusion_live.geometry.se3 import rotation_angle


def _rot_traj(t: np.ndarray) -> np.ndarray:
    """A camera turning at about 60 deg/s about a wobbling axis while drifting sideways."""
    from scipy.spatial.transform import Rotation

    rv = np.stack([0.3 * np.sin(2 * t), 1.05 * t, 0.2 * np.cos(3 * t)], 1)
    P = np.tile(np.eye(4), (len(t), 1, 1))
    P[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    P[:, :3, 3] = np.stack([0.1 * t, 0.02 * np.sin(t), 0.0 * t], 1)
    return P


def test_interpolation_reproduces_samples_and_respects_gaps():
    t = np.arange(0, 1, 0.01)
    P = _rot_traj(t)
    ok, Q = interpolate_poses(t[5:50], t, P)
    assert ok.all()
    np.testing.assert_allclose(Q, P[5:50], atol=1e-9)
    # halfway between samples: close to the analytic pose (smooth motion)
    tm = t[10:20] + 0.005
    ok, Q = interpolate_poses(tm, t, P)
    R_err = np.degrees(rotation_angle(np.einsum("nji,njk->nik", Q[:, :3, :3], _rot_traj(tm)[:, :3, :3])))
    assert ok.all() and R_err.max() < 0.01
    # no extrapolation and no interpolation across a gap
    tg = np.r_[t[:30], t[60:]]
    ok, _ = interpolate_poses(np.array([-0.1, 0.1, 0.45, 0.95, 1.5]), tg, _rot_traj(tg))
    assert list(ok) == [False, True, False, True, False]


def test_offset_scan_finds_a_clock_shift():
    gt_t = np.arange(0, 2, 0.01)  # 100 Hz motion capture
    gt = _rot_traj(gt_t)
    est_t = np.arange(0.1, 1.9, 1 / 30)  # 30 Hz camera whose clock is 30 ms late: pose at t is gt at t + 0.03
    _, est = interpolate_poses(est_t + 0.03, gt_t, gt)
    d = time_offset_scan(est_t, est, gt_t, gt)
    assert d["best"]["offset_ms"] == pytest.approx(30.0)
    assert d["best"]["rot_rmse_deg"] < 0.01 and d["best"]["rmse_cm"] < 0.01
    assert d["offset0"]["offset_ms"] == 0.0
    assert d["offset0"]["rot_rmse_deg"] > 0.5  # 30 ms at ~60 deg/s is ~1.8 deg before alignment
    assert len(d["scan"]) == 21


def test_offset_scan_without_overlap_raises():
    t = np.arange(0, 1, 0.01)
    with pytest.raises(TrajectoryError):
        time_offset_scan(t + 10, _rot_traj(t), t, _rot_traj(t))


def test_offset_scan_needs_a_real_clock():
    """7-Scenes stamps frames by index (1 s apart): shifting by milliseconds means nothing there."""
    t = np.arange(0, 50, 1.0)
    with pytest.raises(TrajectoryError, match="no real clock"):
        time_offset_scan(t, _rot_traj(t / 30), t, _rot_traj(t / 30))


def test_evaluate_reports_offset_zero_and_best_offset():
    from profusion_live.eval.trajectory import evaluate, format_report

    gt_t = np.arange(0, 2, 0.01)
    gt = _rot_traj(gt_t)
    est_t = np.arange(0.1, 1.9, 1 / 30)
    _, est = interpolate_poses(est_t - 0.02, gt_t, gt)  # the estimate's clock runs 20 ms early
    d = evaluate(est_t, est, gt_t, gt)
    assert d["best_offset"]["offset_ms"] == pytest.approx(-20.0)
    assert d["ate"]["rot_rmse_rotalign_deg"] > 5 * d["best_offset"]["rot_rmse_deg"]
    assert "best offset   -20 ms" in format_report(d)
