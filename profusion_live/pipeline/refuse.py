"""Offline global pass: pose graph over the first pass's poses, then re-fusion of the whole sequence.

After the frame-to-model first pass (:class:`profusion_live.pipeline.reconstruct.Reconstruction`), for offline
runs (``reconstruct``, ``replay``; ``tracking.global_pass``):

1. every processed frame becomes a node at its first-pass pose; edges come from point-to-plane ICP between the
   depth maps (:func:`profusion_live.tracking.posegraph.dense_icp`, started from the first-pass relative pose):
   consecutive frames, and every pair of *keyframes* (one every ``global_keyframe_every`` frames) whose views
   overlap, so that the first frames of a scan — tracked against a map of one or two views — are held by the
   later views of the same surfaces;
2. the pose graph is solved (:class:`profusion_live.tracking.posegraph.PoseGraph`, Huber kernel, first frame fixed);
3. the frames fused in the first pass are fused again at their new poses into a fresh volume (the first pass's
   map holds the ghosts of its early poses), optionally (``global_retrack``) each pose is then polished by the
   dense refinement against that volume and the volume is fused once more.
Nothing here imports Open3D.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from profusion_live.frame import RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3
from profusion_live.tracking.keyframes import pose_distance
from profusion_live.tracking.posegraph import ICP_LEVELS, DepthLevel, PoseGraph, dense_icp, depth_level

log = logging.getLogger(__name__)

__all__ = ["global_pass"]


def _pyramid(frame: RGBDFrame, depth_min: float, depth_max: float) -> dict[int, DepthLevel]:
    return {f: depth_level(frame.depth, frame.intrinsics, f, depth_min, depth_max)
            for f in sorted({lv[0] for lv in ICP_LEVELS})}


def _fresh_volume(vol: TSDFVolume) -> TSDFVolume:
    v = TSDFVolume(vol.dims, vol.voxel_size, vol.origin, vol.trunc, max_weight=vol.max_weight,
                   depth_max=vol.depth_max, mark_stride=vol.mark_stride, device=vol.device, weighting=vol.weighting)
    v.carve_free_space = vol.carve_free_space
    return v


def _fuse_all(vol: TSDFVolume, frames: Iterable[RGBDFrame], poses: dict[int, np.ndarray], depth_min: float) -> int:
    n = 0
    for fr in frames:
        P = poses.get(fr.index)
        if P is None:
            continue
        d = fr.depth
        if depth_min > 0:
            d = np.where(d >= np.float32(depth_min), d, np.float32(0))
        vol.integrate(d, fr.color, fr.intrinsics, P)
        n += 1
    return n


def global_pass(rec: Any, frames: Callable[[], Iterable[RGBDFrame]]) -> dict[str, Any]:
    """Run the global pass on a finished :class:`Reconstruction` ``rec`` (its results and volume are replaced).

    ``frames``: a callable returning a fresh iterator over the same frames the first pass saw (undistorted
    frames are matched by ``frame.index``). Returns a JSON-able summary (edges, costs, ms per step)."""
    from profusion_live.calib.undistort import undistort_frame

    tc = rec.cfg.tracking
    v = rec.vcfg
    res = rec.results
    idx = {r.index: k for k, r in enumerate(res)}
    t0 = time.perf_counter()
    pyr: dict[int, dict[int, DepthLevel]] = {}
    for fr in frames():
        if fr.index in idx:
            pyr[fr.index] = _pyramid(undistort_frame(fr), v.depth_min, min(v.depth_max, tc.global_depth_max))
    t1 = time.perf_counter()
    nodes = [r.index for r in res if r.index in pyr]
    pos = {fi: k for k, fi in enumerate(nodes)}
    P0 = [np.asarray(res[idx[fi]].pose, np.float64) for fi in nodes]
    g = PoseGraph(list(P0))
    every = max(1, int(tc.global_keyframe_every))
    kfs = [k for k in range(len(nodes)) if k % every == 0 or k == len(nodes) - 1]
    pairs = [(k, k + 1, "odometry") for k in range(len(nodes) - 1)]
    for a_i, a in enumerate(kfs):
        for b in kfs[a_i + 1:]:
            if b == a + 1:
                continue
            dt, dr = pose_distance(P0[a], P0[b])
            if dt <= tc.global_pair_max_m and dr <= tc.global_pair_max_deg:
                pairs.append((a, b, "loop"))
    n_ok = {"odometry": 0, "loop": 0}
    n_try = {"odometry": 0, "loop": 0}
    for a, b, kind in pairs:
        n_try[kind] += 1
        Z0 = inv_se3(P0[a]) @ P0[b]
        ic = dense_icp(pyr[nodes[b]], pyr[nodes[a]], Z0, min_overlap=tc.global_min_overlap)
        if not ic.ok:
            continue
        dt, dr = pose_distance(ic.T, Z0)
        if dt > tc.global_max_correction_m or dr > tc.global_max_correction_deg:
            continue  # ICP left the first pass's basin: not trusted
        g.add(a, b, ic.T, ic.info, kind)
        n_ok[kind] += 1
    t2 = time.perf_counter()
    summary: dict[str, Any] = {"nodes": len(nodes), "keyframes": len(kfs), "edges_tried": n_try, "edges": n_ok}
    if n_ok["odometry"] + n_ok["loop"] == 0:
        summary["skipped"] = "no edge"
        return summary
    opt = g.optimize(iterations=tc.global_iterations)
    t3 = time.perf_counter()
    # Frames with no edge at all keep their first-pass pose relative to the previous node.
    linked = {e.i for e in g.edges} | {e.j for e in g.edges}
    new = list(g.poses)
    for k in range(len(nodes)):
        if k not in linked and k > 0:
            new[k] = new[k - 1] @ inv_se3(P0[k - 1]) @ P0[k]
    moves = [pose_distance(a, b) for a, b in zip(P0, new)]
    summary.update(cost0=round(opt["cost0"], 3), cost=round(opt["cost"], 3), iterations=opt["iterations"],
                   max_move_cm=round(100 * max(m[0] for m in moves), 2),
                   max_move_deg=round(max(m[1] for m in moves), 2))
    fused = {r.index for r in res if r.fused}
    poses = {fi: new[pos[fi]] for fi in nodes if fi in fused}

    def und() -> Iterable[RGBDFrame]:
        return (undistort_frame(f) for f in frames())

    vol = _fresh_volume(rec.volume)
    _fuse_all(vol, und(), poses, v.depth_min)
    t4 = time.perf_counter()
    ms_retrack = 0.0
    if tc.global_retrack and rec.tracker is not None and getattr(rec.tracker, "refiner", None) is not None:
        from profusion_live.tracking.refine import DenseRefiner
        from profusion_live.tracking.ro import prepare_points

        ref = DenseRefiner(vol, tc)
        acc = 0
        for fr in und():
            k = pos.get(fr.index)
            if k is None:
                continue
            fp = prepare_points(fr.depth, fr.intrinsics, v.depth_min, v.depth_max, vol.device, vol.upload)
            rf = ref.refine(fp, new[k])
            if rf.accepted:
                new[k] = rf.pose
                acc += 1
        poses = {fi: new[pos[fi]] for fi in nodes if fi in fused}
        vol = _fresh_volume(rec.volume)
        _fuse_all(vol, und(), poses, v.depth_min)
        summary["retrack_accepted"] = acc
        ms_retrack = (time.perf_counter() - t4) * 1e3
    t5 = time.perf_counter()
    rec.results = [dataclasses.replace(r, pose=new[pos[r.index]]) if r.index in pos else r for r in res]
    rec.volume = vol
    summary["ms"] = {"pyramids": round((t1 - t0) * 1e3, 1), "edges": round((t2 - t1) * 1e3, 1),
                     "optimize": round((t3 - t2) * 1e3, 1), "refuse": round((t4 - t3) * 1e3, 1),
                     "retrack": round(ms_retrack, 1), "total": round((t5 - t0) * 1e3, 1)}
    log.info("global pass: %d nodes, %d odometry + %d loop edges, max move %.1f cm / %.2f deg, %.1f s",
             len(nodes), n_ok["odometry"], n_ok["loop"], summary["max_move_cm"], summary["max_move_deg"],
             (t5 - t0))
    return summary
