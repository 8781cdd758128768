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


def test_dense_icp_recovers_the_relative_pose_of_two_exact_views():
    """Two exact depth maps of the analytic room of test_refine (5 cm, 4 deg apart), start 2 cm / 2 deg off."""
    from test_refine import K, look, render

    from profusion_live.tracking.posegraph import dense_icp, depth_level

    Ta, Tb = look([1.6, 1.2, 0.6], 10.0, 5.0), look([1.63, 1.18, 0.64], 14.0, 3.0)
    pa = {f: depth_level(render(Ta), K, f) for f in (2, 4)}
    pb = {f: depth_level(render(Tb), K, f) for f in (2, 4)}
    Z = inv_se3(Ta) @ Tb
    start = Z @ se3_exp(np.r_[0.012, -0.01, 0.012, 0.02, -0.015, 0.02])
    assert pose_distance(start, Z)[0] > 0.015 and pose_distance(start, Z)[1] > 1.5
    r = dense_icp(pb, pa, start)
    dt, dr = pose_distance(r.T, Z)
    assert r.ok and r.overlap > 0.6
    assert dt < 1e-3 and dr < 0.05
    assert np.all(np.linalg.eigvalsh(r.info) > 0)


def test_global_pass_does_not_make_ate_worse_on_real_data(tmp_path):
    """tests/data/tum_fr1_rpy_first20 (fast rotation, real Kinect data), stride 2, `reconstruct --global-pass`: the
    reverse pass re-tracks every frame, the poses move, the volume is fused again, and the ATE after it is no worse
    than the first pass's. With the optional pose graph, ICP links every consecutive pair of these frames."""
    import json
    from pathlib import Path

    from profusion_live.cli.main import main
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct

    seq = Path(__file__).parent / "data" / "tum_fr1_rpy_first20"
    off = reconstruct(seq, tmp_path / "off", load_config().with_overrides(data={"stride": 2}), progress=False,
                      mesh=False)
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "on"), "--stride", "2", "--global-pass", "-q"]) == 0
    on = json.loads((tmp_path / "on" / "report.json").read_text())
    gp = on["global_pass"]
    assert gp["reverse"]["frames"] == on["frames"] == 10
    assert gp["reverse"]["tracked"] == 9 and gp["fused"] == 10
    assert gp["max_move_cm"] > 0.05
    assert on["mesh"]["vertices"] > 1000  # the re-fused volume
    assert on["tracked"] == off["tracked"]
    assert on["ate"]["rmse_cm"] <= off["ate"]["rmse_cm"] + 0.01
    assert "global_pass" not in off

    cfg = load_config().with_overrides(data={"stride": 2}, tracking={"global_pass": True, "global_pose_graph": True,
                                                                      "global_reverse_frames": 0})
    pg = reconstruct(seq, tmp_path / "pg", cfg, progress=False, mesh=False)["global_pass"]
    assert "reverse" not in pg
    assert pg["pose_graph"]["edges"]["odometry"] == 9 and pg["pose_graph"]["edges"]["loop"] >= 1
    assert pg["pose_graph"]["cost"] < pg["pose_graph"]["cost0"]


@pytest.mark.slow
def test_frames_the_reverse_pass_cannot_track_keep_their_first_pass_poses(tmp_path):
    """Shared fr1_rpy_first40 at stride 3, default (growing sparse) volume: the map of the last frame alone holds
    the far walls, and the reverse pass cannot track the frames before it (their POOR poses were adopted before:
    13 deg orientation RMSE). Frames it does not track keep their first-pass poses: the global pass is then no
    worse than the first pass."""
    from conftest import shared_seq
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct

    seq = shared_seq("tum_fr1_rpy_first40")
    cfg = load_config().with_overrides(data={"stride": 3})
    off = reconstruct(seq, tmp_path / "off", cfg, progress=False, mesh=False)
    on = reconstruct(seq, tmp_path / "on", cfg.with_overrides(tracking={"global_pass": True}), progress=False,
                     mesh=False)
    rev = on["global_pass"]["reverse"]
    assert rev["frames"] == on["frames"] == 14 and rev["tracked"] < 13, rev  # the case this test is about
    assert on["ate"]["rot_rmse_deg"] <= off["ate"]["rot_rmse_deg"] + 0.05, (on["ate"], off["ate"])
    assert on["ate"]["rmse_cm"] <= off["ate"]["rmse_cm"] + 0.05, (on["ate"], off["ate"])
