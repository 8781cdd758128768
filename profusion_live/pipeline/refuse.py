"""Offline global pass: the first seconds tracked again backwards, optionally a pose graph, then re-fusion.

Under fast motion the first frames of a scan are registered against a map of one or two views, and the first
pass (:class:`profusion_live.pipeline.reconstruct.Reconstruction`) cannot undo that: re-tracking them against its
finished map fails (their ghosts are in it, their poses outside the basin). For offline runs (``reconstruct``,
``replay``; ``tracking.global_pass``) this pass, after the first one:

1. **reverse pass**: the frames among the first ``global_reverse_frames`` of the source are tracked again by a fresh tracker
   (the same method, RO + refinement) in reverse order into the emptied volume, starting from the first pass's pose of
   the last of them: each early frame is then registered against the map of all the frames after it. Those
   frames that it tracks take its poses (the last of them keeps its first-pass pose, so the trajectory joins; a
   frame it did not track, not fused, keeps its first-pass pose too), and
   the whole trajectory is moved so that the first frame, which defines the world, keeps its pose;
2. optionally (``global_pose_graph``) a pose graph over all frames: point-to-plane ICP edges between consecutive
   frames and between overlapping keyframes (:mod:`profusion_live.tracking.posegraph`), Cauchy kernel, first node
   fixed;
3. the frames are fused again at their new poses into the emptied volume; optionally (``global_retrack``) each
   frame is then de-integrated, registered again (RO + refinement) against the map of all the others and
   integrated at its new pose (re-integration, as BundleFusion does).
Each step's wall time is in the summary (``report.json`` ``global_pass.ms``). Nothing here imports Open3D.
The online revision of the first seconds (:mod:`profusion_live.pipeline.bootstrap`, ``tracking.bootstrap_revise``)
runs step 1 during the run with the same functions (:func:`reverse_pass`, :func:`adopt_reverse`, :func:`keep_world`);
when it ran, step 1 here reuses its poses instead of tracking the frames backwards a second time.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from profusion_live.frame import RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, orthonormalize
from profusion_live.tracking.keyframes import pose_distance
from profusion_live.tracking.posegraph import ICP_LEVELS, DepthLevel, PoseGraph, dense_icp, depth_level

log = logging.getLogger(__name__)

__all__ = ["adopt_reverse", "fusion_depth", "global_pass", "keep_world", "pose_graph_pass", "reverse_pass"]


def _pyramid(frame: RGBDFrame, depth_min: float, depth_max: float) -> dict[int, DepthLevel]:
    return {f: depth_level(frame.depth, frame.intrinsics, f, depth_min, depth_max)
            for f in sorted({lv[0] for lv in ICP_LEVELS})}


def _clear(vol: TSDFVolume) -> TSDFVolume:
    """Empty ``vol`` in place (every voxel unobserved again): the passes reuse the first pass's volume, so that
    no second grid is allocated (a 512³ TUM grid is 768 MiB)."""
    vol.clear()
    return vol


def fusion_depth(depth: np.ndarray, depth_min: float) -> np.ndarray:
    """The depth a frame is fused with (as the tracker fuses it): depth below ``depth_min`` dropped. De-integration
    must subtract exactly what was integrated, so every re-fusion here goes through this."""
    if depth_min > 0:
        return np.where(depth >= np.float32(depth_min), depth, np.float32(0))
    return depth


def _fuse_all(vol: TSDFVolume, frames: Iterable[RGBDFrame], poses: dict[int, np.ndarray], depth_min: float) -> int:
    n = 0
    for fr in frames:
        P = poses.get(fr.index)
        if P is None:
            continue
        vol.integrate(fusion_depth(fr.depth, depth_min), fr.color, fr.intrinsics, P)
        n += 1
    return n


def reverse_pass(rec: Any, frames: list[RGBDFrame], *, pose0: np.ndarray | None = None, vol: TSDFVolume | None = None,
                 stop: threading.Event | None = None) -> tuple[list[Any], dict[str, Any]]:
    """Track ``frames`` (in their order; the caller passes them reversed) with a fresh tracker into ``vol`` (default:
    ``rec``'s volume, emptied first), the first of them at ``pose0`` (default: its pose in ``rec``). ``stop``: when
    set, the pass ends after the current frame (summary ``stopped``). Returns the results in the order processed."""
    from profusion_live.tracking.tracker import make_tracker

    if vol is None:
        vol = _clear(rec.volume)
    tr = make_tracker(vol, rec.cfg.tracking, rec.vcfg)
    if pose0 is None:
        pose0 = {r.index: r.pose for r in rec.results}[frames[0].index]
    out = []
    try:
        for fr in frames:
            if stop is not None and stop.is_set():
                break
            out.append(tr.process(fr, pose0))
    finally:
        kf = getattr(tr, "keyframes", None)
        if kf is not None and hasattr(kf, "close"):
            kf.close()
    states: list[str] = [r.state for r in out]  # TrackState is a str enum
    summary = {"frames": len(out), "tracked": states.count("tracked"), "unfused": sum(not r.fused for r in out)}
    if len(out) < len(frames):
        summary["stopped"] = True
    return out, summary


def adopt_reverse(first: list[Any], rev: list[Any]) -> tuple[list[Any], int]:
    """The results of a window of frames after its reverse pass. ``first``: the first pass's results of the window, in
    order (the last is the joint, where the reverse pass started); ``rev``: the reverse pass's results. A frame the
    reverse pass tracked takes its result; the joint keeps its first-pass result (the trajectory joins there), and
    so does a frame the reverse pass did not track (not fused: POOR, FAILED, GATED); then single mis-registered
    frames are fixed (:func:`_fix_spikes`). Returns (results, spikes fixed)."""
    n = len(first)
    by_index = {r.index: r for r in rev}
    results = list(first)
    for k in range(n - 1):
        r = by_index.get(first[k].index)
        if r is not None and r.state == "tracked":
            results[k] = r
    return results, _fix_spikes(first, results, n)


def keep_world(first0: Any, results: list[Any]) -> list[Any]:
    """Move ``results`` rigidly so that the first frame is back at ``first0``'s pose (its first-pass result): the
    first camera defines the world (identity, or a given gravity-aligned pose)."""
    G = first0.pose @ inv_se3(results[0].pose)
    out = [dataclasses.replace(r, pose=orthonormalize(G @ r.pose)) for r in results]
    out[0] = first0
    return out


def pose_graph_pass(rec: Any, frames: Callable[[], Iterable[RGBDFrame]], poses: list[np.ndarray],
                    nodes: list[int]) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Pose graph over ``nodes`` (frame indices) at ``poses``: ICP edges between consecutive nodes and overlapping
    keyframes, solved with the first node fixed. Returns the new poses and a summary."""
    tc, v = rec.cfg.tracking, rec.vcfg
    t0 = time.perf_counter()
    pos = {fi: k for k, fi in enumerate(nodes)}
    pyr: dict[int, dict[int, DepthLevel]] = {}
    for fr in frames():
        if fr.index in pos:
            pyr[fr.index] = _pyramid(fr, v.depth_min, min(v.depth_max, tc.global_depth_max))
    P0 = [np.asarray(p, np.float64) for p in poses]
    g = PoseGraph(list(P0))
    every = max(1, int(tc.global_keyframe_every))
    kfs = [k for k in range(len(nodes)) if k % every == 0 or k == len(nodes) - 1]
    pairs = [(k, k + 1, "odometry") for k in range(len(nodes) - 1)]
    for a_i, a in enumerate(kfs):
        near = []
        for b in kfs[a_i + 1:]:
            if b == a + 1:
                continue
            dt, dr = pose_distance(P0[a], P0[b])
            if dt <= tc.global_pair_max_m and dr <= tc.global_pair_max_deg:
                near.append((dt / tc.global_pair_max_m + dr / tc.global_pair_max_deg, b))
        pairs.extend((a, b, "loop") for _, b in sorted(near)[: max(0, tc.global_loops_per_keyframe)])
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
    t1 = time.perf_counter()
    summary: dict[str, Any] = {"nodes": len(nodes), "keyframes": len(kfs), "edges_tried": n_try, "edges": n_ok}
    if not g.edges:
        summary["skipped"] = "no edge"
        return P0, summary
    opt = g.optimize(iterations=tc.global_iterations)
    linked = {e.i for e in g.edges} | {e.j for e in g.edges}
    new = list(g.poses)
    for k in range(1, len(nodes)):  # a frame with no edge keeps its pose relative to the previous node
        if k not in linked:
            new[k] = new[k - 1] @ inv_se3(P0[k - 1]) @ P0[k]
    summary.update(cost0=round(opt["cost0"], 3), cost=round(opt["cost"], 3), iterations=opt["iterations"],
                   edges_ms=round((t1 - t0) * 1e3, 1), optimize_ms=round((time.perf_counter() - t1) * 1e3, 1))
    return new, summary


def _retrack(rec: Any, vol: TSDFVolume, frames: Iterable[RGBDFrame], results: list[Any]) -> dict[str, Any]:
    """Re-integration (BundleFusion's): per fused frame, in order, de-integrate it from ``vol``, register it again by
    RO + refinement against the map of all the other frames from its current pose, integrate it at the new pose
    (``results`` updated in place). De-integration is exact while no voxel weight hit the cap."""
    from profusion_live.tracking.refine import DenseRefiner, refine_enabled
    from profusion_live.tracking.ro import RandomizedOptimizer, prepare_points

    tc, v = rec.cfg.tracking, rec.vcfg
    ro = RandomizedOptimizer(vol, tc)
    ref = DenseRefiner(vol, tc) if refine_enabled(tc) and vol.device.type == "cpu" else None
    pos = {r.index: k for k, r in enumerate(results)}
    moved = 0
    for fr in frames:
        k = pos[fr.index]
        r = results[k]
        if not r.fused:
            continue
        d = fusion_depth(fr.depth, v.depth_min)
        vol.deintegrate(d, fr.color, fr.intrinsics, r.pose)
        fp = prepare_points(fr.depth, fr.intrinsics, v.depth_min, v.depth_max, vol.device, vol.upload)
        res = ro.optimize(fp, [r.pose], r.pose, fr.intrinsics)
        pose = res.pose if res.ok else r.pose
        if ref is not None:
            pose = ref.refine(fp, pose).pose
        vol.integrate(d, fr.color, fr.intrinsics, pose)
        if pose is not r.pose:
            moved += 1
            results[k] = dataclasses.replace(r, pose=pose)
    return {"moved": moved}


SPIKE_M, SPIKE_DEG = 0.015, 1.5
"""A reverse-pass pose whose motion to both neighbours disagrees with the first pass's by more than this is a spike."""


def _fix_spikes(first: list[Any], results: list[Any], n: int) -> int:
    """A single frame mis-registered by the reverse pass shows as a spike: its relative motion to both neighbours
    disagrees with the first pass's by more than SPIKE_M / SPIKE_DEG. Such a frame takes its next neighbour's pose
    (registered before it in reverse) times the first pass's motion between them. Returns the number fixed."""
    fixed = 0
    for k in range(n - 2, 0, -1):
        def off(a: int, b: int) -> bool:
            dt, dr = pose_distance(inv_se3(results[a].pose) @ results[b].pose,
                                   inv_se3(first[a].pose) @ first[b].pose)
            return dt > SPIKE_M or dr > SPIKE_DEG
        if off(k - 1, k) and off(k, k + 1):
            P = results[k + 1].pose @ inv_se3(first[k + 1].pose) @ first[k].pose
            results[k] = dataclasses.replace(results[k], pose=orthonormalize(P))
            fixed += 1
    return fixed


def global_pass(rec: Any, frames: Callable[[], Iterable[RGBDFrame]]) -> dict[str, Any]:
    """Run the global pass on a finished :class:`Reconstruction` ``rec``: its results (poses) are replaced at the end
    and its volume is fused again. ``frames``: a callable returning a fresh iterator over the frames the first pass
    saw (matched by ``frame.index``; undistorted here as in the first pass). Returns a JSON-able summary."""
    from profusion_live.calib.undistort import undistort_frame

    tc, v = rec.cfg.tracking, rec.vcfg
    seen = {r.index for r in rec.results}

    def und() -> Iterable[RGBDFrame]:
        return (undistort_frame(f) for f in frames() if f.index in seen)

    t0 = time.perf_counter()
    summary: dict[str, Any] = {"ms": {}}
    results = list(rec.results)
    first_pass = list(rec.results)
    # the frames of the first global_reverse_frames of the source (frame.index counts the source's frames,
    # whatever the stride): the first seconds, where the map is thin
    n_rev = sum(1 for r in results if r.index - results[0].index < tc.global_reverse_frames)
    boot = getattr(rec, "bootstrap", None)
    if n_rev >= 2 and boot is not None and boot.revised:
        # the online revision (pipeline/bootstrap.py) ran the same reverse pass of the same frames already
        first_pass[:len(boot.first)] = boot.first
        summary["reverse"] = {**boot.summary.get("reverse", {}), "online": True}
        results = keep_world(first_pass[0], results)
    elif n_rev >= 2:
        head = {r.index for r in results[:n_rev]}
        early = [f for f in und() if f.index in head]
        rev, summary["reverse"] = reverse_pass(rec, early[::-1])
        del early
        results[:n_rev], summary["reverse"]["spikes"] = adopt_reverse(results[:n_rev], rev)
        # The first camera defines the world: move the trajectory so that frame 0 is back at its first-pass pose.
        results = keep_world(first_pass[0], results)
    t1 = time.perf_counter()
    summary["ms"]["reverse"] = round((t1 - t0) * 1e3, 1)
    if tc.global_pose_graph:
        nodes = [r.index for r in results]
        new, summary["pose_graph"] = pose_graph_pass(rec, und, [r.pose for r in results], nodes)
        results = [dataclasses.replace(r, pose=p) for r, p in zip(results, new)]
    t2 = time.perf_counter()
    summary["ms"]["pose_graph"] = round((t2 - t1) * 1e3, 1)
    moves = [pose_distance(a.pose, b.pose) for a, b in zip(first_pass, results)]
    summary["max_move_cm"] = round(100 * max((m[0] for m in moves), default=0.0), 2)
    summary["max_move_deg"] = round(max((m[1] for m in moves), default=0.0), 2)
    poses = {r.index: r.pose for r in results if r.fused}
    vol = _clear(rec.volume)
    summary["fused"] = _fuse_all(vol, und(), poses, v.depth_min)
    t3 = time.perf_counter()
    summary["ms"]["refuse"] = round((t3 - t2) * 1e3, 1)
    if tc.global_retrack:
        summary["retrack"] = _retrack(rec, vol, und(), results)
    t4 = time.perf_counter()
    summary["ms"]["retrack"] = round((t4 - t3) * 1e3, 1)
    summary["ms"]["total"] = round((t4 - t0) * 1e3, 1)
    rec.results = results
    log.info("global pass: %d frames re-tracked backwards, poses moved up to %.1f cm / %.2f deg, %.1f s", n_rev,
             summary["max_move_cm"], summary["max_move_deg"], t4 - t0)
    return summary
