"""Tracking states and relocalisation on a real sequence with a blank gap and a teleport.

Sequence (7-Scenes redkitchen): frames 0-60 (mapped), 4 blank frames (no depth, black color), a jump
to frames 150-170 (far from the map), then back to frames 30-60 (a place the map has seen). The
tracker must go LOST, never fuse while LOST or while a relocalisation is unconfirmed, relocalise
from keyframes once the camera is back, and resume fusing with correct poses.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.config import load_config
from profusion_live.geometry import inv_se3, rotation_angle
from profusion_live.pipeline.reconstruct import Reconstruction


def _frames(n_blank: int = 4):
    from profusion_live.datasets import open_dataset

    ds = open_dataset(shared_seq("7scenes_redkitchen_0000-0199"))
    by_idx = {}
    wanted = set(range(0, 61, 3)) | set(range(150, 171, 5)) | set(range(30, 61, 3))
    for f in ds:
        if f.index in wanted:
            by_idx[f.index] = f
        if f.index > 170:
            break
    first = [by_idx[i] for i in range(0, 61, 3)]
    blank = [dataclasses.replace(first[-1], depth=np.zeros_like(first[-1].depth),
                                 color=np.zeros_like(first[-1].color), T_world_cam_gt=None) for _ in range(n_blank)]
    far = [by_idx[i] for i in range(150, 171, 5)]
    back = [by_idx[i] for i in range(30, 61, 3)]
    seq = first + blank + far + back
    return [dataclasses.replace(f, index=k, timestamp=float(k)) for k, f in enumerate(seq)], len(first), len(first) + n_blank + len(far)


def _err(A, B):
    E = inv_se3(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


@pytest.mark.slow
@pytest.mark.parametrize("n_blank", [4, 0], ids=["blank-gap+teleport", "teleport-only"])
def test_gap_and_teleport_lost_then_relocalised_without_corrupting_the_map(n_blank):
    frames, n_first, back_start = _frames(n_blank)
    cfg = load_config().with_overrides(tracking=dict(start="mix"))
    rec = Reconstruction(cfg, "7scenes")
    for f in frames:
        rec.step(f)
    res = rec.results
    G0 = inv_se3(frames[0].T_world_cam_gt)
    quality = [r.quality for r in res]
    # 1. The gap is detected: LOST during the blank frames or the teleport.
    assert "LOST" in quality[n_first:back_start], quality
    # 2. Nothing fused while LOST or unconfirmed; nothing fused from the far-away part unless its pose is right.
    for r, f in zip(res, frames):
        if r.fused:
            assert r.quality == "GOOD" and r.state in ("first", "tracked")
            assert f.T_world_cam_gt is not None
            et, er = _err(G0 @ f.T_world_cam_gt, r.pose)
            assert et < 0.06 and er < 4.0, (r.index, et, er)
    # 3. Recovered: a relocalisation happened on the revisited part, then fusion resumed.
    back = res[back_start:]
    assert any(r.relocalised for r in back), [(r.state, r.quality) for r in back]
    k = next(i for i, r in enumerate(back) if r.relocalised)
    assert any(r.fused for r in back[k:]), [(r.state, r.quality) for r in back]
    assert not back[k].fused  # confirmation frames are not fused
    assert back[-1].quality == "GOOD" and back[-1].fused
    # 4. The trajectory of the tracked frames stays accurate (ATE over the fused frames).
    from profusion_live.eval.trajectory import ate

    fused = [(r, f) for r, f in zip(res, frames) if r.fused]
    t = np.array([r.timestamp for r, _ in fused])
    a = ate(t, np.array([r.pose for r, _ in fused]), t, np.array([G0 @ f.T_world_cam_gt for _, f in fused]))
    assert a.rmse_m < 0.04, a
    rep = rec.report()
    # "nothing fused while LOST", checked on the map itself: the volume integrated exactly the frames flagged
    # fused (all GOOD, checked above), and the report lists every LOST frame as unfused
    assert rec.volume.frames_integrated == sum(r.fused for r in res)
    assert {r.index for r in res if r.quality == "LOST"} <= set(rep["unfused_frames"])
    assert rep["quality_counts"] == {q: quality.count(q) for q in ("GOOD", "POOR", "LOST")}
    assert rep["quality_counts"]["LOST"] >= 1
    assert rep["tracking_policy"]["relocalisations"] >= 1
