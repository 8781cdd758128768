"""Pose graph (tracking/posegraph.py) and the offline global pass (pipeline/refuse.py)."""
from __future__ import annotations

import numpy as np
import pytest

from profusion_live.geometry import inv_se3
from profusion_live.tracking.keyframes import pose_distance
from profusion_live.tracking.posegraph import PoseGraph, se3_log
from profusion_live.tracking.refine import se3_exp


def _random_twist(rng, t_sigma, r_sigma):
    return np.r_[rng.normal(0, t_sigma, 3), rng.normal(0, r_sigma, 3)]


def test_se3_log_inverts_exp():
    rng = np.random.default_rng(1)
    for scale in (1e-12, 1e-4, 0.3, 1.5, 3.0):
        xi = rng.normal(0, 1, 6)
        xi[3:] *= scale / np.linalg.norm(xi[3:])
        np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)


def _trajectory(rng, n):
    P = [np.eye(4)]
    for _ in range(n - 1):
        P.append(P[-1] @ se3_exp(_random_twist(rng, 0.05, 0.05)))
    return P


def test_pose_graph_recovers_perturbed_poses_from_exact_edges():
    rng = np.random.default_rng(2)
    gt = _trajectory(rng, 25)
    start = [gt[0]] + [p @ se3_exp(_random_twist(rng, 0.03, 0.03)) for p in gt[1:]]  # ~3 cm / 1.7 deg off
    g = PoseGraph(start)
    info = np.diag([1e4] * 3 + [1e3] * 3)
    for i in range(len(gt) - 1):
        g.add(i, i + 1, inv_se3(gt[i]) @ gt[i + 1], info)
    for i in range(0, len(gt) - 5, 3):
        g.add(i, i + 5, inv_se3(gt[i]) @ gt[i + 5], info, "loop")
    before = max(pose_distance(a, b)[0] for a, b in zip(start, gt))
    out = g.optimize(iterations=30)
    assert out["cost"] < 1e-12 * max(out["cost0"], 1.0) + 1e-12
    for a, b in zip(g.poses, gt):
        dt, dr = pose_distance(a, b)
        assert dt < 1e-6 and dr < 1e-5
    assert before > 0.01  # the start was really off
    np.testing.assert_array_equal(g.poses[0], gt[0])  # the fixed node defines the world


def test_pose_graph_robust_kernel_outvotes_a_wrong_loop():
    """Consistent odometry + loops and one grossly wrong loop edge: the robust kernel keeps the poses near the truth
    (plain least squares spreads the outlier over the chain)."""
    rng = np.random.default_rng(3)
    gt = _trajectory(rng, 12)
    info = np.diag([1e4] * 3 + [1e3] * 3)

    def solve(robust):
        g = PoseGraph(list(gt))
        for i in range(len(gt) - 1):
            g.add(i, i + 1, inv_se3(gt[i]) @ gt[i + 1], info)
        for i in range(len(gt) - 2):
            g.add(i, i + 2, inv_se3(gt[i]) @ gt[i + 2], info, "loop")
        g.add(0, 11, inv_se3(gt[0]) @ gt[11] @ se3_exp(np.r_[0.3, 0, 0, 0, 0.2, 0]), info, "loop")  # 30 cm wrong
        g.optimize(iterations=30, robust=robust)
        return max(pose_distance(a, b)[0] for a, b in zip(g.poses, gt))

    robust, plain = solve(3.0), solve(None)
    assert robust < 0.01 < plain


def test_pose_graph_rejects_bad_edges():
    g = PoseGraph([np.eye(4), np.eye(4)])
    with pytest.raises(ValueError):
        g.add(0, 0, np.eye(4), np.eye(6))
    with pytest.raises(ValueError):
        g.add(0, 2, np.eye(4), np.eye(6))
