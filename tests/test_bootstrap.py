"""Online revision of the first seconds (pipeline/bootstrap.py, ``tracking.bootstrap_revise``) on real Kinect data.

tests/data/tum_fr1_rpy_first20 (fast rotation): with a window of 8-10 frames the revision triggers mid-stream; at
stride 2 (10 frames) the default window of 90 frames outlasts the stream and the revision runs at the end.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from profusion_live.calib.undistort import undistort_frame
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.pipeline.bootstrap import fresh_volume
from profusion_live.pipeline.reconstruct import Reconstruction, reconstruct_dataset
from profusion_live.pipeline.refuse import fusion_depth, global_pass
from profusion_live.tracking.keyframes import pose_distance

SEQ = Path(__file__).parent / "data" / "tum_fr1_rpy_first20"


def _cfg(**tracking):
    return load_config().with_overrides(tracking={"bootstrap_revise": True, **tracking})


def _run(rec: Reconstruction, frames) -> dict[int, np.ndarray]:
    """Run ``rec`` over ``frames``; returns the poses as each step returned them."""
    poses: dict[int, np.ndarray] = {}
    rec.run(frames, progress=False, on_result=lambda r: poses.__setitem__(r.index, r.pose))
    return poses


def _bricks(vol):
    """World brick coordinates (volumes whose grids differ by whole bricks line up) -> (tsdf, weight)."""
    c, t, w, _ = vol.all_bricks()
    c = c + np.round(vol.anchor / (8 * vol.voxel_size)).astype(np.int64)
    return {tuple(x): (t[i].astype(np.float32), w[i]) for i, x in enumerate(c)}


def _volume_diff(a, b, tol: float = 0.01) -> float:
    """Share of the voxels observed in either of two volumes on one grid whose weights differ or whose tsdf values
    differ by more than ``tol`` (float16 rounding stays far below it). Not 0 even for the same frames at the same
    poses when the volumes' sparse windows differ: voxel centres are computed in float32 from the window's origin,
    and a voxel on a pixel's border may round the other way (about 1 in 10^4 here)."""
    A, B = _bricks(a), _bricks(b)
    empty = (np.ones(512, np.float32), np.zeros(512, np.uint8))
    bad = seen = 0
    for k in set(A) | set(B):
        (ta, wa), (tb, wb) = A.get(k, empty), B.get(k, empty)
        obs = (wa > 0) | (wb > 0)
        seen += int(obs.sum())
        bad += int((obs & ((wa != wb) | (np.abs(ta - tb) > tol))).sum())
    return bad / max(1, seen)


def _fused_from_scratch(rec: Reconstruction, frames, poses: dict[int, np.ndarray]):
    vol = fresh_volume(rec)
    for f in frames:
        f = undistort_frame(f)
        if f.index in poses:
            vol.integrate(fusion_depth(f.depth, rec.vcfg.depth_min), f.color, f.intrinsics, poses[f.index])
    return vol


def test_mid_stream_revision_reintegrates_the_early_frames_at_their_new_poses():
    """Window of 8 frames, applied 8 frames after the frame that started the reverse pass (offline: reproducibly) and
    re-integrated 2 frames per step: the early poses move, the joint and every later frame keep
    the poses they were tracked with, and the map equals the frames fused from scratch at the final poses (weights
    and tsdf within float16 rounding, but for a handful of voxels, see _volume_diff; no voxel reaches the weight cap
    in 20 frames) — not at the first-pass poses."""
    ds = open_dataset(SEQ)
    frames = list(ds)
    rec = Reconstruction(_cfg(global_reverse_frames=8, bootstrap_frames_per_step=2), ds.layout)
    step_poses = _run(rec, frames)
    b = rec.report()["bootstrap"]
    assert b["state"] == "done" and not b["at_end_of_stream"], b
    assert b["frames"] == 8 and b["tracked"] >= 6 and b["reintegrate_steps"] >= 3, b
    assert b["applied_from_index"] == 16  # offline: 8 frames after index 8, the frame that started the pass
    assert "close_ms" not in b  # all applied during the run, none left for the end
    assert int(rec.volume.weight.max()) < rec.volume.max_weight
    moved = [pose_distance(step_poses[r.index], r.pose)[0] for r in rec.results]
    assert max(moved[:7]) > 0.003, moved  # the reverse pass revised the early frames
    for r in rec.results[7:]:  # the joint (index 7) and the frames after the window
        np.testing.assert_array_equal(r.pose, step_poses[r.index])
    assert b["max_move_cm"] == pytest.approx(100 * max(moved), abs=0.01)
    final = {r.index: r.pose for r in rec.results if r.fused}
    assert _volume_diff(rec.volume, _fused_from_scratch(rec, frames, final)) < 1e-3
    first = {i: step_poses[i] for i in final}
    assert _volume_diff(rec.volume, _fused_from_scratch(rec, frames, first)) > 0.01  # it tells the two maps apart


def test_offline_runs_with_the_revision_are_reproducible():
    """The background pass ends at a time that depends on the machine; offline it is applied at a fixed frame (here
    the 4th after the one that started it, index 16 at stride 2), so two runs give the same trajectory."""
    ds = open_dataset(SEQ, stride=2)
    frames = list(ds)
    runs = []
    for _ in range(2):
        rec = Reconstruction(_cfg(global_reverse_frames=8), ds.layout)
        rec.run(frames, progress=False)
        b = rec.report()["bootstrap"]
        assert b["state"] == "done" and b["frames"] == 4 and "close_ms" not in b, b
        runs.append(np.array([r.pose for r in rec.results]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_a_live_run_applies_the_revision_as_soon_as_it_is_ready():
    """With a frame deadline (live), the result is applied at the first frame after the pass ended — here the next
    frame, as the source waits for the pass (slow on purpose) — not 8 frames after the start as offline."""
    import time

    ds = open_dataset(SEQ)
    rec = Reconstruction(_cfg(global_reverse_frames=8), ds.layout)
    for f in ds:
        while rec.bootstrap is not None and rec.bootstrap.running:
            time.sleep(0.01)
        rec.step(f, deadline=time.perf_counter() + 60.0)
    rec.close()
    b = rec.report()["bootstrap"]
    assert b["state"] == "done" and b["trigger_after_index"] == 7 and b["applied_from_index"] == 9, b
    assert "close_ms" not in b, b


def test_a_frame_without_depth_keeps_its_first_pass_pose():
    """Frame 4 of the window has no depth: gated in the first pass and in the reverse pass; it keeps its pose while
    the tracked frames around it move, and the map holds no trace of it."""
    ds = open_dataset(SEQ)
    frames = list(ds)
    frames[4] = dataclasses.replace(frames[4], depth=np.zeros_like(frames[4].depth))
    rec = Reconstruction(_cfg(global_reverse_frames=10), ds.layout)
    step_poses = _run(rec, frames)
    b = rec.report()["bootstrap"]
    assert b["state"] == "done" and b["reverse"]["frames"] == 10 and b["tracked"] == 8, b
    r4 = rec.results[4]
    assert r4.index == 4 and r4.state == "gated" and not r4.fused
    np.testing.assert_array_equal(r4.pose, step_poses[4])
    assert max(pose_distance(step_poses[r.index], r.pose)[0] for r in rec.results[:4]) > 0.002


def test_end_of_stream_revision_equals_the_offline_reverse_pass(tmp_path):
    """A 10-frame stream (stride 2) inside the 90-frame window: the revision runs when the run closes, with the world
    kept at the first frame, and gives the poses of the offline global pass (its reverse step, same frames, same
    start) and nearly its volume (re-integrated vs fused again). With both on, the global pass reuses the revision
    and ends with the same poses."""
    from profusion_live.cli.main import main

    ds = open_dataset(SEQ, stride=2)
    frames = list(ds)
    rec = Reconstruction(_cfg(), ds.layout)
    rec.run(frames, progress=False)
    b = rec.report()["bootstrap"]
    assert b["state"] == "done" and b["at_end_of_stream"] and b["frames"] == 10 and b["tracked"] == 9, b

    off = Reconstruction(load_config(), ds.layout)
    off.run(frames, progress=False)
    gp = global_pass(off, lambda: iter(frames))
    assert gp["reverse"]["tracked"] == 9
    for a, o in zip(rec.results, off.results):
        np.testing.assert_array_equal(a.pose, o.pose)
    assert b["max_move_cm"] == pytest.approx(gp["max_move_cm"], abs=0.01) and b["max_move_cm"] > 0.05
    assert _volume_diff(rec.volume, off.volume) < 1e-3

    assert main(["reconstruct", str(SEQ), "--out", str(tmp_path / "both"), "--stride", "2", "--global-pass",
                 "--bootstrap-revise", "-q"]) == 0
    both = json.loads((tmp_path / "both" / "report.json").read_text())
    assert both["bootstrap"]["state"] == "done" and both["bootstrap"]["reintegrated"] == 0  # deferred to the pass
    assert both["global_pass"]["reverse"]["online"] and both["global_pass"]["fused"] == 10
    traj = np.loadtxt(tmp_path / "both" / "trajectory.txt")
    np.testing.assert_allclose(traj[:, 1:4], [o.pose[:3, 3] for o in off.results], atol=1e-5)


class _InterruptedDataset:
    """A dataset whose reading is interrupted (Ctrl-C) right after frame ``stop_after`` was delivered."""

    def __init__(self, stop_after: int) -> None:
        self.ds = open_dataset(SEQ)
        self.name, self.layout, self.skipped, self.stop_after = "rpy20", self.ds.layout, [], stop_after

    def __len__(self) -> int:
        return len(self.ds)

    def groundtruth(self):
        return self.ds.groundtruth()

    def iter_frames(self, prefetch: int = 0):
        for f in self.ds:
            yield f
            if f.index == self.stop_after:
                raise KeyboardInterrupt


def test_ctrl_c_during_the_background_pass_abandons_it_and_writes_the_outputs(tmp_path):
    """Ctrl-C arrives right after the frame that started the reverse pass (window 10: frame 10): the run stops, the
    running pass is stopped and abandoned (its thread ends), the first-pass poses are kept and every output is
    written."""
    cfg = _cfg(global_reverse_frames=10)
    rep = reconstruct_dataset(_InterruptedDataset(10), tmp_path / "out", cfg, progress=False)
    b = rep["bootstrap"]
    assert rep["interrupted"] and rep["frames"] == 11
    assert b["state"] == "abandoned" and b["abandoned"] == "interrupted" and b["trigger_after_index"] == 9, b
    assert "reverse" not in b  # nothing of the pass was applied
    assert not any(t.name == "profusion-bootstrap" and t.is_alive() for t in __import__("threading").enumerate())
    out = tmp_path / "out"
    assert {"trajectory.txt", "mesh.ply", "report.json", "config.yaml"} <= {p.name for p in out.iterdir()}
    assert len(np.loadtxt(out / "trajectory.txt")) == 11

    plain = Reconstruction(load_config(), "tum")
    plain.run(list(open_dataset(SEQ, max_frames=11)), progress=False)
    np.testing.assert_allclose(np.loadtxt(out / "trajectory.txt")[:, 1:4],
                               [r.pose[:3, 3] for r in plain.results], atol=1e-5)


def test_the_live_pipeline_revises_too():
    """Replay through the live pipeline (threads, blocking queue), window 10: the revision runs there as well."""
    from profusion_live.capture.replay import DatasetSource
    from profusion_live.pipeline.live import LiveOptions, LivePipeline

    pipe = LivePipeline(DatasetSource(open_dataset(SEQ)), _cfg(global_reverse_frames=10), layout="tum",
                        options=LiveOptions(mode="replay", replay_queue=2), progress=False)
    pipe.run()
    b = pipe.report()["bootstrap"]
    assert b["state"] == "done" and b["frames"] == 10 and b["tracked"] >= 8 and b["max_move_cm"] > 0.2, b
    assert len(pipe.rec.results) == 20
