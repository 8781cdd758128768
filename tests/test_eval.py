"""Trajectory metrics (ATE / RPE / association, cross-checked with evo), reconstruction metrics, plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.errors import ProfusionError
from profusion_live.eval.reconstruction import reconstruction_metrics, sample_points
from profusion_live.eval.trajectory import (
    TrajectoryError, associate, ate, evaluate_files, format_report, read_tum, rpe, write_tum,
)
from profusion_live.geometry.se3 import inv_se3, make_se3, quat_to_rot

RPY_GT = Path(__file__).resolve().parent / "data" / "tum_fr1_rpy_first20" / "groundtruth.txt"  # shipped


def _rand_rot(rng: np.random.Generator, max_angle: float | None = None) -> np.ndarray:
    if max_angle is None:
        return quat_to_rot(rng.normal(size=4))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(-max_angle, max_angle)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _axis_angle(axis, ang) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _synthetic_traj(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth 3-D camera path (30 Hz) with changing orientation."""
    rng = np.random.default_rng(seed)
    t = 1000.0 + np.arange(n) / 30.0
    s = np.linspace(0, 2 * np.pi, n)
    pos = np.stack([np.cos(s) * 1.5, 0.3 * np.sin(2 * s), np.sin(s) * 1.0 + 0.2 * s], 1)
    poses = np.empty((n, 4, 4))
    R = _rand_rot(rng)
    for i in range(n):
        poses[i] = make_se3(R @ _axis_angle([0.2, 1, 0.1], s[i]) @ _axis_angle([1, 0, 0], 0.3 * np.sin(3 * s[i])),
                            pos[i])
    return t, poses


# ----------------------------------------------------------------------------- association

def _tum_associate_reference(a: np.ndarray, b: np.ndarray, max_diff: float) -> list[tuple[int, int]]:
    """The TUM associate.py algorithm, written out naively."""
    cands = sorted((abs(x - y), x, y, i, j) for i, x in enumerate(a) for j, y in enumerate(b)
                   if abs(x - y) < max_diff)
    ua, ub, out = set(), set(), []
    for _, _, _, i, j in cands:
        if i not in ua and j not in ub:
            ua.add(i)
            ub.add(j)
            out.append((i, j))
    return sorted(out, key=lambda p: (a[p[0]], p[1]))


def test_associate_known_cases():
    ie, ig = associate(np.array([0.0, 0.1, 0.2, 0.3]), np.array([0.005, 0.095, 0.13, 0.31, 0.5]))
    assert ie.tolist() == [0, 1, 3] and ig.tolist() == [0, 1, 3]
    # one-to-one, the smaller difference wins
    ie, ig = associate(np.array([1.0, 1.01]), np.array([1.008]))
    assert ie.tolist() == [1] and ig.tolist() == [0]
    # tolerance
    assert len(associate(np.array([5.0]), np.array([5.0199]))[0]) == 1
    assert len(associate(np.array([5.0]), np.array([5.0201]))[0]) == 0
    assert len(associate(np.array([5.0]), np.array([5.0201]), max_diff=0.05)[0]) == 1
    assert len(associate(np.zeros(0), np.array([1.0]))[0]) == 0


def test_associate_matches_tum_reference_on_random_stamps():
    rng = np.random.default_rng(3)
    a = np.sort(rng.uniform(0, 10, 300))  # ~30 Hz, jittered
    b = np.sort(rng.uniform(0, 10, 900))  # ~100 Hz ground truth
    ie, ig = associate(a, b, 0.02)
    ref = _tum_associate_reference(a, b, 0.02)
    assert list(zip(ie.tolist(), ig.tolist())) == ref
    assert len(ref) > 200


# ------------------------------------------------------------------------------------ ATE

def test_ate_rigidly_transformed_copy_is_zero():
    t, gt = _synthetic_traj()
    rng = np.random.default_rng(1)
    G = make_se3(_rand_rot(rng), rng.normal(size=3) * 5)
    est = G @ gt
    res = ate(t, est, t, gt)
    assert res.n_matched == len(t)
    assert res.rmse_m < 1e-9 and res.max_m < 1e-9
    assert res.rot_rmse_deg < 1e-5
    np.testing.assert_allclose(res.alignment, inv_se3(G), atol=1e-9)


def test_ate_known_noise():
    n = 3000
    t, gt = _synthetic_traj(n, seed=2)
    rng = np.random.default_rng(4)
    sigma = 0.01
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=sigma, size=(n, 3))
    G = make_se3(_rand_rot(rng), [1.0, -2.0, 0.5])
    res = ate(t, G @ est, t, gt)
    expected = sigma * np.sqrt(3)  # RMSE of a 3-D isotropic Gaussian error
    assert res.rmse_m == pytest.approx(expected, rel=0.03)
    assert res.median_m < res.rmse_m < res.max_m
    assert res.rot_rmse_deg < 0.1  # orientations untouched: only the residual of the noisy alignment


def test_ate_orientation_rmse_of_constant_camera_offset():
    """est_i = gt_i @ R_off: positions identical (alignment = identity), every orientation off by |R_off|."""
    t, gt = _synthetic_traj()
    off = np.eye(4)
    off[:3, :3] = _axis_angle([0.3, -1.0, 0.4], np.radians(4.0))
    rng = np.random.default_rng(5)
    G = make_se3(_rand_rot(rng), [0.3, 0.1, -0.7])  # a global frame change on top: removed by alignment
    res = ate(t, G @ (gt @ off), t, gt)
    assert res.rmse_m < 1e-9
    assert res.rot_rmse_deg == pytest.approx(4.0, abs=1e-6)
    np.testing.assert_allclose(res.rot_errors_deg, 4.0, atol=1e-6)


def test_ate_align_none_and_sim3():
    t, gt = _synthetic_traj()
    est = gt.copy()
    est[:, :3, 3] += [0.1, 0, 0]
    assert ate(t, est, t, gt, align="none").rmse_m == pytest.approx(0.1, abs=1e-9)
    assert ate(t, est, t, gt, align="se3").rmse_m < 1e-9
    est2 = gt.copy()
    est2[:, :3, 3] *= 0.5
    r = ate(t, est2, t, gt, align="sim3")
    assert r.rmse_m < 1e-9 and r.scale == pytest.approx(2.0)
    with pytest.raises(ValueError):
        ate(t, est, t, gt, align="bogus")


def test_ate_needs_three_matches():
    t, gt = _synthetic_traj(10)
    with pytest.raises(TrajectoryError, match="at least 3"):
        ate(t[:2], gt[:2], t, gt)
    with pytest.raises(ProfusionError):
        ate(t + 100.0, gt, t, gt)


# ------------------------------------------------------------------------------------ RPE

def test_rpe_known_constant_drift():
    """est_{i+1} = est_i @ (gt_i^-1 gt_{i+1}) @ D  =>  every delta-1 error is exactly D."""
    t, gt = _synthetic_traj(200)
    D = make_se3(_axis_angle([1, 2, 3], np.radians(0.5)), [0.003, -0.004, 0.0])  # 5 mm, 0.5 deg
    est = np.empty_like(gt)
    est[0] = gt[0]
    for i in range(1, len(gt)):
        est[i] = est[i - 1] @ inv_se3(gt[i - 1]) @ gt[i] @ D
    r = rpe(t, est, t, gt)
    assert r.n_pairs == len(t) - 1
    for v in (r.trans_rmse_cm, r.trans_mean_cm, r.trans_median_cm, r.trans_min_cm, r.trans_max_cm):
        assert v == pytest.approx(0.5, abs=1e-6)
    for v in (r.rot_rmse_deg, r.rot_median_deg, r.rot_min_deg, r.rot_max_deg):
        assert v == pytest.approx(0.5, abs=1e-6)
    # RPE ignores a global frame change
    r2 = rpe(t, make_se3(_axis_angle([0, 1, 0], 1.0), [4, 5, 6]) @ est, t, gt)
    assert r2.trans_rmse_cm == pytest.approx(0.5, abs=1e-6)


# ------------------------------------------------------------------------------------ I/O

def test_read_write_round_trip(tmp_path):
    t, gt = _synthetic_traj(50)
    p = tmp_path / "sub" / "traj.txt"
    write_tum(p, t, gt, header="estimated trajectory")
    assert not [q for q in p.parent.iterdir() if q.name != "traj.txt"]  # no temp file left
    t2, P2 = read_tum(p)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(P2, gt, atol=1e-6)
    # tabs, trailing whitespace, comments and blank lines are accepted
    lines = p.read_text().splitlines()
    q = tmp_path / "tabs.txt"
    q.write_text("# comment\n\n" + "\n".join(line.replace(" ", "\t") + "  \t " for line in lines[1:]) + "\n\n")
    t3, P3 = read_tum(q)
    np.testing.assert_allclose(P3, P2)


@pytest.mark.parametrize("bad, match", [
    ("1.0 0 0 0 0 0 0\n", "expected 8 values"),
    ("1.0 0 0 0 0 0 0 1 5\n", "expected 8 values"),
    ("1.0 0 0 zero 0 0 0 1\n", "non-numeric"),
    ("1.0 0 0 0 0 0 0 0\n", "zero quaternion"),
    ("1.0 0 0 nan 0 0 0 1\n", "non-finite"),
])
def test_read_tum_malformed(tmp_path, bad, match):
    p = tmp_path / "bad.txt"
    p.write_text("# t tx ty tz qx qy qz qw\n2.0 0 0 0 0 0 0 1\n" + bad)
    with pytest.raises(TrajectoryError, match=match) as ei:
        read_tum(p)
    assert "bad.txt:3" in str(ei.value)
    assert isinstance(ei.value, ProfusionError)


def test_read_tum_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match="cannot read"):
        read_tum(tmp_path / "nope.txt")


# ------------------------------------------------------------------------- evo cross-check

def _perturbed_copy(tmp_path: Path) -> Path:
    t, gt = read_tum(RPY_GT)
    rng = np.random.default_rng(7)
    est = np.empty_like(gt)
    G = make_se3(_axis_angle([0.2, 0.9, -0.3], 0.7), [0.5, -1.2, 2.0])
    for i in range(len(gt)):
        est[i] = G @ make_se3(gt[i, :3, :3] @ _axis_angle(rng.normal(size=3), np.radians(rng.uniform(0, 2))),
                              gt[i, :3, 3] + rng.normal(scale=0.02, size=3))
    keep = np.arange(0, len(t), 3)  # a 33 Hz estimate
    p = tmp_path / "est.txt"
    write_tum(p, t[keep] + 0.004, est[keep])  # timestamps off by 4 ms
    return p


def test_ate_and_rpe_agree_with_evo(tmp_path):
    evo_sync = pytest.importorskip("evo.core.sync")
    from evo.core import metrics
    from evo.tools import file_interface

    est_path = _perturbed_copy(tmp_path)
    d = evaluate_files(est_path, RPY_GT)

    ref = file_interface.read_tum_trajectory_file(str(RPY_GT))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=0.02)
    assert d["n_matched"] == ref.num_poses
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    assert evo_rmse > 0.01
    assert d["ate"]["rmse_m"] == pytest.approx(evo_rmse, rel=1e-6)
    assert d["ate"]["max_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), rel=1e-6)
    ape_r = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((ref, est))
    assert d["ate"]["rot_rmse_deg"] == pytest.approx(ape_r.get_statistic(metrics.StatisticsType.rmse), rel=1e-5)

    ref = file_interface.read_tum_trajectory_file(str(RPY_GT))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=0.02)
    for rel, key, scale in ((metrics.PoseRelation.translation_part, "trans_rmse_cm", 100.0),
                            (metrics.PoseRelation.rotation_angle_deg, "rot_rmse_deg", 1.0)):
        m = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        assert d["rpe"][key] == pytest.approx(scale * m.get_statistic(metrics.StatisticsType.rmse), rel=1e-5)

    txt = format_report(d)
    assert "ATE" in txt and "RPE" in txt and "deg" in txt
    import json
    json.dumps(d)


def test_static_camera_on_fr1_rpy_scores_about_3_7_cm(tmp_path):
    """METHOD.md §6: a camera that never moves scores 3.7 cm on fr1_rpy's first 40 frames."""
    seq = shared_seq("tum_fr1_rpy_first40")
    t, gt = read_tum(seq / "groundtruth.txt")
    rgb = (seq / "rgb.txt").read_text().split("\n")
    ts = np.array([float(line.split()[0]) for line in rgb if line.strip() and not line.startswith("#")])
    p = tmp_path / "static.txt"
    write_tum(p, ts, np.repeat(np.eye(4)[None], len(ts), 0))
    d = evaluate_files(p, seq / "groundtruth.txt")
    assert d["ate"]["rmse_cm"] == pytest.approx(3.7, abs=0.05)
    assert d["ate"]["rot_rmse_rotalign_deg"] > 5.0  # the orientation error is what shows the failure


def test_orientation_aligned_rmse_on_pure_rotation():
    """Positions all at one point (a pure-rotation estimate): the position fit cannot fix the rotation,
    the orientation-only fit can."""
    t, gt = _synthetic_traj()
    Rg = _axis_angle([1, 1, 0], 0.8)
    est = np.repeat(np.eye(4)[None], len(t), 0)
    est[:, :3, :3] = np.einsum("ij,njk->nik", Rg, gt[:, :3, :3])
    res = ate(t, est, t, gt)
    assert res.rot_rmse_rotalign_deg < 1e-5
    est2 = est.copy()
    est2[:, :3, :3] = est[:, :3, :3] @ _axis_angle([0, 0, 1], np.radians(3.0))
    # a camera-side offset: the global fit may absorb a little of it where orientations vary little
    r2 = ate(t, est2, t, gt).rot_rmse_rotalign_deg
    assert 2.9 < r2 <= 3.0 + 1e-9


# ------------------------------------------------------------------------- reconstruction

def test_reconstruction_metrics_shifted_and_partial_plane():
    rng = np.random.default_rng(0)
    ref = np.c_[rng.uniform(0, 1, (20000, 2)), np.zeros(20000)]
    rec = ref[:8000] + [0, 0, 0.03]
    rec = rec[rec[:, 0] < 0.5]
    m = reconstruction_metrics(rec, ref, thresholds=(0.02, 0.05, 0.10))
    assert m["accuracy_mean_m"] == pytest.approx(0.03, abs=2e-3)
    assert m["accuracy_mean_cm"] == pytest.approx(3.0, abs=0.2)
    assert m["completeness"]["2cm"] < 0.01  # every reference point is >= 3 cm away
    assert m["completeness"]["5cm"] == pytest.approx(0.54, abs=0.03)  # half the plane plus a ~4 cm strip
    assert m["precision"]["5cm"] == 1.0
    empty = reconstruction_metrics(np.zeros((0, 3)), ref)
    assert empty["completeness"]["10cm"] == 0.0


def test_sample_points_on_mesh():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)

    class M:
        vertices = V
        faces = np.array([[0, 1, 2], [0, 2, 3]])

    p = sample_points(M, 5000)
    assert p.shape == (5000, 3) and np.all(np.abs(p[:, 2]) < 1e-12)
    assert np.all((p[:, :2] >= -1e-12) & (p[:, :2] <= 1 + 1e-12))
    assert abs(np.mean(p[:, 0] > p[:, 1]) - 0.5) < 0.05  # area-uniform over both triangles


# ----------------------------------------------------------------------------------- plots

def test_plot_trajectory_topdown(tmp_path):
    pytest.importorskip("matplotlib")
    from profusion_live.eval.plots import plot_trajectory_topdown

    t, gt = _synthetic_traj(100)
    est = gt.copy()
    est[:, :3, 3] += 0.05
    res = ate(t, est, t, gt)
    p = plot_trajectory_topdown(tmp_path / "traj.png", est, gt, title="test", alignment=res.alignment)
    assert p.is_file() and p.stat().st_size > 5000
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot_trajectory_topdown(tmp_path / "est_only.png", est)
    assert (tmp_path / "est_only.png").stat().st_size > 5000


def test_render_mesh_png(tmp_path):
    from profusion_live.util import import_open3d

    import_open3d()
    import cv2

    from profusion_live.eval.plots import render_mesh_png

    # a red square facing the default viewer (-z side), with one green corner
    V = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
    F = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    C = np.array([[255, 0, 0], [255, 0, 0], [255, 0, 0], [0, 255, 0]], np.uint8)
    p = render_mesh_png(tmp_path / "mesh.png", V, F, C, width=160, height=120)
    img = cv2.imread(str(p))  # BGR
    assert img.shape == (120, 160, 3)
    fg = np.any(img < 250, axis=2)
    assert 0.1 < fg.mean() < 0.95  # the mesh fills a good part of the frame, background is white
    assert np.all(img[0, 0] == 255)
    b, g, r = (img[..., k][fg].astype(int) for k in range(3))
    assert np.median(r) > 2 * np.median(b) and np.mean(g > r) > 0.02  # red with a green corner
    # an explicit camera looking at the square from the front with given intrinsics
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.5, -1.0]
    render_mesh_png(tmp_path / "mesh2.png", V, F, C, width=160, height=120, T_world_cam=T,
                    intrinsics=(100.0, 100.0, 79.5, 59.5))
    img2 = cv2.imread(str(tmp_path / "mesh2.png"))
    assert np.any(img2[60, 80] < 250)  # the square is in the middle of the view
    # empty mesh -> white image, no crash
    render_mesh_png(tmp_path / "empty.png", np.zeros((0, 3)), np.zeros((0, 3)), None, width=32, height=24)
    assert np.all(cv2.imread(str(tmp_path / "empty.png")) == 255)
