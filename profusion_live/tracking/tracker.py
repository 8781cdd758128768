"""Frame-to-model tracking: start-pose candidates, RO refinement, tracking quality, relocalisation.

The tracker knows nothing of threads or files: feed it frames, it returns a pose per frame and
fuses the frames it trusts into the volume it owns a reference to.

Per frame (:meth:`Tracker.process`, one step per method):
1. Candidates (:meth:`~Tracker.candidates`, ``tracking.start``): zero motion, constant velocity, feature pose
   (ORB/SIFT + depth + RANSAC), IMU gyro rotation, the learned regressor (when weights are given, by policy).
2. First sweep and RO (:meth:`~Tracker._score`): one (10240, 32) RO sweep scores them all, the best continues
   (METHOD §3 "mix"). When the cheap starts fall short, the feature pose and then the regressor are tried
   (:meth:`~Tracker._retry_features`, :meth:`~Tracker._retry_regressor`).
3. Quality (:meth:`~Tracker.assess`) from RO statistics and a probe of the refined pose against the map:
   ``GOOD`` (fused), ``POOR`` (not fused) or ``LOST`` (after ``lost_after`` consecutive non-GOOD frames). Then
   (``tracking.refine``) a dense point-to-TSDF Gauss-Newton polish of RO's pose below the voxel size;
   RO's pose is kept when the polish is rejected (see :mod:`profusion_live.tracking.refine`) and, in live
   mode, when the frame budget is already spent.
4. Fuse (:meth:`~Tracker._settle`) a GOOD frame; or, while LOST, relocalise (:meth:`~Tracker._relocalise`): match
   the frame against stored keyframes (features + RANSAC), verify each hypothesis with RO against the TSDF seen
   from that keyframe; fusion resumes only after ``reloc_confirm`` consecutive GOOD frames. No frame is fused
   while LOST or confirming.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from profusion_live.config import TrackingConfig, VolumeConfig
from profusion_live.errors import ConfigError
from profusion_live.frame import ImuSample, Intrinsics, RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, make_se3, orthonormalize
from profusion_live.tracking.initialisers import (
    FeatureFrame,
    RelPose,
    extract_features,
    feature_relative_pose,
    frame_time_ns,
    imu_relative_rotation,
)
from profusion_live.tracking.keyframes import KeyframeStore, pose_distance
from profusion_live.tracking.reference import ReferenceTracker
from profusion_live.tracking.refine import DenseRefiner, refine_enabled
from profusion_live.tracking.result import PoseModel, Quality, TrackCounters, TrackResult, TrackState
from profusion_live.tracking.ro import FramePoints, RandomizedOptimizer, ROResult, prepare_points

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

__all__ = ["START_MODES", "Candidate", "Quality", "TrackCounters", "TrackResult", "TrackState", "Tracker",
           "make_tracker"]

START_MODES = ("zero", "const_vel", "features", "imu", "mix")

Candidate = tuple[str, np.ndarray]
"""A named start pose (T_world_cam) for RO."""


class _LazyFeatures:
    """Features of one frame, extracted on first use (ORB costs 10-25 ms per 640x480 frame here).

    Thread-safe: the keyframe store may extract them in its background thread while the tracker asks
    for them; the first caller computes, a concurrent caller waits for that result.
    """

    def __init__(self, fn: Callable[[RGBDFrame], FeatureFrame | None], frame: RGBDFrame) -> None:
        self._fn = fn
        self._frame: RGBDFrame | None = frame
        self._done = False
        self._val: FeatureFrame | None = None
        self._lock = threading.Lock()

    def __call__(self) -> FeatureFrame | None:
        if not self._done:
            with self._lock:
                if not self._done:
                    if self._frame is not None:
                        self._val = self._fn(self._frame)
                    self._done, self._frame = True, None
        return self._val


@dataclass(kw_only=True)
class _Frame:
    """One tracked frame on its way through the steps."""

    frame: RGBDFrame
    valid_ratio: float
    fp: FramePoints
    feats: _LazyFeatures
    ms: dict[str, float]
    deadline: float | None
    feat: RelPose | None = None
    """The latest feature match previous -> current frame (None: not matched)."""
    regressor_used: bool = False


@dataclass(kw_only=True)
class _Scored:
    """One candidate set scored by RO, and the quality of its result."""

    cands: list[Candidate]
    res: ROResult
    quality: Quality
    stats: dict[str, Any]
    feat_pose: np.ndarray | None
    """The confident feature pose the quality test compared with (None: none)."""


class Tracker:
    """PROFusion tracking loop with weight-free initialisers, tracking states and relocalisation."""

    def __init__(self, volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig,
                 extra_starts: Callable[[RGBDFrame, Tracker], list[Candidate]] | None = None,
                 regressor: PoseModel | None = None) -> None:
        if tcfg.start not in START_MODES:
            raise ValueError(f"tracking.start must be one of {START_MODES}, got {tcfg.start!r}")
        if tcfg.regressor_policy not in ("auto", "always"):
            raise ValueError(f"tracking.regressor_policy must be 'auto' or 'always', got {tcfg.regressor_policy!r}")
        self.vol = volume
        self.cfg = tcfg
        self.vcfg = vcfg
        self.ro = RandomizedOptimizer(volume, tcfg)
        on_gpu = volume.device.type != "cpu"
        # the refinement kernel has a CPU body only so far: GPU volumes keep RO's pose (issue: CUDA refine)
        self.refiner = DenseRefiner(volume, tcfg) if refine_enabled(tcfg) and not on_gpu else None
        self.extra_starts = extra_starts
        """More start candidates per frame: ``extra_starts(frame, tracker) -> [(name, T_world_cam), ...]``."""
        self.regressor = regressor if regressor is not None else _load_regressor(tcfg, volume.device)
        # 'auto' on a GPU: the network scores every frame pair, as in the paper.
        self._regressor_every_frame = tcfg.regressor_policy == "always" or (tcfg.regressor_policy == "auto" and on_gpu)
        self.poses: list[np.ndarray] = []
        self.pose_ok: list[bool] = []
        self.last_fused_pose: np.ndarray | None = None
        self.last_fused_intr: Intrinsics | None = None
        self.ref_pose: np.ndarray | None = None
        """The camera whose frustum RO restricts the map to (the last fused frame, or a keyframe)."""
        self.ref_intr: Intrinsics | None = None
        self.keyframes = KeyframeStore(tcfg.keyframe_every, tcfg.keyframe_trans, tcfg.keyframe_rot_deg,
                                       tcfg.keyframe_max, background=tcfg.keyframe_background,
                                       min_features=tcfg.keyframe_min_features)
        self.prev_feats: _LazyFeatures | None = None
        self.prev_feat_pose: np.ndarray | None = None
        """Pose of the frame ``prev_feats`` belong to (the previous tracked frame)."""
        self.prev_frame: RGBDFrame | None = None
        self.bad_run = 0
        """Consecutive non-GOOD frames (LOST at ``lost_after``)."""
        self.lost = False
        self.confirm = 0
        """> 0 while a relocalisation awaits confirmation: the GOOD frames since it."""
        self.counters = TrackCounters()
        self._imu: list[ImuSample] = []  # samples since the previous tracked frame (frames in between may be gated)

    # ------------------------------------------------------------------ main
    def process(self, frame: RGBDFrame, first_pose: np.ndarray | None = None,
                deadline: float | None = None) -> TrackResult:
        """Track (and maybe fuse) one frame. ``deadline`` (``time.perf_counter()`` time; the live pipeline's
        frame budget): RO stops refining once it has passed (after one full level cycle), and the optional
        retries (feature matching, the regressor, the refinement) are skipped past it. None: no time limit
        (offline)."""
        vr = frame.valid_ratio
        self._imu.extend(frame.meta.get("imu") or ())
        if not self.poses:
            return self._first(frame, first_pose, vr)
        if vr < self.cfg.min_valid_depth:
            return self._gated(frame, vr)
        t0 = time.perf_counter()
        fp = prepare_points(frame.depth, frame.intrinsics, self.vcfg.depth_min, self.vcfg.depth_max,
                            self.vol.device, self.vol.upload)
        w = _Frame(frame=frame, valid_ratio=vr, fp=fp, feats=_LazyFeatures(self._features, frame), deadline=deadline,
                   ms={"prepare": (time.perf_counter() - t0) * 1e3})
        if self.lost:
            return self._relocalise(w)
        t1 = time.perf_counter()
        cands = self._start_candidates(w)
        t2 = time.perf_counter()
        w.ms["candidates"] = (t2 - t1) * 1e3
        sc = self._score(w, cands)
        late = deadline is not None and time.perf_counter() >= deadline
        sc = self._retry_features(w, sc, late)
        sc = self._retry_regressor(w, sc, late)
        w.ms["ro"] = (time.perf_counter() - t2) * 1e3
        return self._conclude(w, sc)

    def _first(self, frame: RGBDFrame, first_pose: np.ndarray | None, vr: float) -> TrackResult:
        """The first frame defines the world (at ``first_pose``, default identity) and is fused."""
        pose = np.eye(4) if first_pose is None else np.asarray(first_pose, dtype=np.float64)
        feats = _LazyFeatures(self._features, frame)
        ms = {"integrate": self._fuse(frame, pose, feats)}
        self._remember(frame, pose, True, feats)
        return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=pose, state=TrackState.FIRST,
                           fused=True, fit=0.0, start_fit=0.0, valid_ratio=vr, ms=ms)

    def _gated(self, frame: RGBDFrame, vr: float) -> TrackResult:
        """Too little valid depth: not tracked, not fused; the last fused pose (the last pose while LOST) kept."""
        pose = self.poses[-1] if self.lost else self.last_fused_pose
        assert pose is not None  # the first frame is fused
        self._bad()
        self.confirm = 0
        self.poses.append(pose)
        self.pose_ok.append(False)
        log.info("frame %d: only %.0f%% valid depth (< %.0f%%): not tracked, not fused",
                 frame.index, 100 * vr, 100 * self.cfg.min_valid_depth)
        return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=pose, state=TrackState.GATED,
                           fused=False, valid_ratio=vr, quality=Quality.LOST if self.lost else Quality.POOR)

    def _conclude(self, w: _Frame, sc: _Scored) -> TrackResult:
        """Refine the winner, pick the frame's pose, fuse (or not) and record it."""
        res = self._refine(w, sc)
        mode = sc.cands[res.start_index][0]
        if w.regressor_used and mode == "regressor":
            self.counters.regressor_wins += 1
        st = sc.stats
        st["candidates"] = [n for n, _ in sc.cands]
        if w.feat is not None:
            st["feature_inliers"] = w.feat.inliers
            st["feature_confidence"] = round(w.feat.confidence, 3)
            w.ms["features_match"] = w.feat.ms
        pose = res.pose if res.ok else sc.cands[res.start_index][1]
        if st["in_volume"] < self.cfg.min_in_volume and sc.feat_pose is not None:
            pose, mode = orthonormalize(sc.feat_pose), "features_only"  # the map cannot judge this view
        state, fused = self._settle(w, pose, sc.quality, res.ok, bool(st.get("feature_agrees")))
        self._remember(w.frame, pose, sc.quality == Quality.GOOD, w.feats)
        return TrackResult(index=w.frame.index, timestamp=w.frame.timestamp, pose=pose, state=state, fused=fused,
                           fit=res.fit, start_fit=res.start_fit, start_mode=mode, valid_ratio=w.valid_ratio,
                           ms=w.ms, ro=res, quality=Quality.LOST if self.lost else sc.quality, stats=st,
                           regressor_used=w.regressor_used)

    # ------------------------------------------------------------------ candidates
    def _uses(self, name: str) -> bool:
        return self.cfg.start in (name, "mix")

    def _eager_features(self) -> bool:
        """Features matched up front: in 'features' mode, or with feature_policy 'always'. In 'mix' with the
        'on_demand' policy only when the cheap candidates do not give a GOOD frame (:meth:`_retry_features`)."""
        return self.cfg.start == "features" or (self._uses("features") and self.cfg.feature_policy == "always")

    def _start_candidates(self, w: _Frame) -> list[Candidate]:
        """This frame's first candidate set: :meth:`candidates`, plus the regressor's when the policy asks."""
        if self._eager_features():
            w.feat = self._match(w.feats)
        cands = self.candidates(w.frame, w.feat)
        if self.regressor is not None and (self._regressor_every_frame or self._cheap_disagree(cands, w.feat)):
            rc = self._regressor_candidate(w.frame)
            if rc is not None:
                cands.append(rc)
                w.regressor_used = True
        return cands

    def candidates(self, frame: RGBDFrame, feat: RelPose | None = None) -> list[Candidate]:
        """The weight-free start poses of ``tracking.start`` (``feat``: the feature match previous -> current)."""
        prev = self.poses[-1]
        out = self._motion_candidates()
        fc = self._feature_candidate(feat, out)
        if fc is not None:
            out.append(fc)
        if self._uses("imu") and self.prev_frame is not None:
            R = imu_relative_rotation(self.prev_frame, frame, self._imu)
            if R is not None:
                out.append(("imu", orthonormalize(self._prev_base() @ make_se3(R, np.zeros(3)))))
        if self.extra_starts is not None:
            out.extend(self.extra_starts(frame, self))
        if not out:  # e.g. 'features' without a usable feature pose: fall back to zero motion
            out.append(("zero", prev))
        return out

    def _motion_candidates(self) -> list[Candidate]:
        """Zero motion and constant velocity (when the last two poses were trusted), as ``tracking.start`` asks."""
        prev = self.poses[-1]
        out: list[Candidate] = []
        if self.cfg.start in ("zero", "mix"):
            out.append(("zero", prev))
        if self._uses("const_vel") and len(self.poses) >= 2 and self.pose_ok[-1] and self.pose_ok[-2]:
            vel = inv_se3(self.poses[-2]) @ prev  # T_prev2_prev
            out.append(("const_vel", orthonormalize(prev @ vel)))
        return out

    def _feature_candidate(self, feat: RelPose | None, cheaper: list[Candidate]) -> Candidate | None:
        """The feature start pose, when the match is usable and (in 'mix') not within its own noise of a
        ``cheaper`` candidate (it would add nothing but noise to the first sweep)."""
        if not self._uses("features") or feat is None or not feat.ok or self.prev_feat_pose is None:
            return None
        fpose = orthonormalize(self.prev_feat_pose @ feat.T)
        c = self.cfg
        if c.start != "features":
            for _, p in cheaper:
                dt, dr = pose_distance(fpose, p)
                if not (dt > c.feature_dedup_m or dr > c.feature_dedup_deg):
                    return None
        return ("features", fpose)

    def _prev_base(self) -> np.ndarray:
        """The pose of ``prev_frame``, which relative-pose candidates (IMU, regressor) start from."""
        return self.poses[-1] if self.prev_feat_pose is None else self.prev_feat_pose

    def _agree_bounds(self) -> tuple[float, float]:
        """(metres, degrees) within which two poses agree: the POOR bounds over ``agree_divisor``."""
        c = self.cfg
        return c.max_disagreement_m / c.agree_divisor, c.max_disagreement_deg / c.agree_divisor

    def _cheap_disagree(self, cands: list[Candidate], feat: RelPose | None) -> bool:
        """Weight-free candidates disagree (or the feature pose is missing): worth a network run."""
        if feat is None or not feat.ok:
            return True
        agree_m, agree_deg = self._agree_bounds()
        poses = [p for n, p in cands if n != "zero"]
        for i in range(len(poses)):
            for j in range(i + 1, len(poses)):
                dt, dr = pose_distance(poses[i], poses[j])
                if dt > agree_m or dr > agree_deg:
                    return True
        return False

    def _regressor_candidate(self, frame: RGBDFrame) -> Candidate | None:
        if self.regressor is None or self.prev_frame is None:
            return None
        t0 = time.perf_counter()
        T = self.regressor.relative_pose(self.prev_frame, frame)
        self.counters.regressor_runs += 1
        self.counters.regressor_ms += (time.perf_counter() - t0) * 1e3
        return ("regressor", orthonormalize(self._prev_base() @ np.asarray(T, np.float64)))

    # ------------------------------------------------------------------ first sweep + RO
    def _score(self, w: _Frame, cands: list[Candidate]) -> _Scored:
        """RO from ``cands`` (one first sweep scores them all, the best continues), and the result's quality."""
        assert self.ref_pose is not None and self.ref_intr is not None  # set by the first frame
        res = self.ro.optimize(w.fp, [p for _, p in cands], self.ref_pose, self.ref_intr, w.deadline)
        feat_pose = self._feature_pose(w.feat)
        quality, st = self.assess(res, w.fp, feat_pose)
        return _Scored(cands=cands, res=res, quality=quality, stats=st, feat_pose=feat_pose)

    def _feature_pose(self, feat: RelPose | None) -> np.ndarray | None:
        """The feature pose of the current frame when confident enough to judge RO (``feature_min_confidence``)."""
        if feat is None or not feat.ok or feat.confidence < self.cfg.feature_min_confidence \
                or self.prev_feat_pose is None:
            return None
        return self.prev_feat_pose @ feat.T

    def _retry_features(self, w: _Frame, sc: _Scored, late: bool) -> _Scored:
        """'on_demand' features: after a non-GOOD frame, or a large correction from the winning start (fast motion,
        dropped frames: exactly where RO from a cheap start may settle in a wrong minimum), add the feature pose
        and score all candidates again; the new result wins when it is better. Skipped past the deadline."""
        c = self.cfg
        moved_t, moved_r = pose_distance(sc.res.pose, sc.cands[sc.res.start_index][1])
        big_move = moved_t > c.feature_trigger_m or moved_r > c.feature_trigger_deg
        if not ((sc.quality != Quality.GOOD or big_move) and not self._eager_features() and self._uses("features")):
            return sc
        if late:
            self.counters.budget_skipped_retries += 1
            return sc
        w.feat = self._match(w.feats)
        fc = self._feature_candidate(w.feat, self._motion_candidates())
        if fc is None:
            return sc
        self.counters.feature_retries += 1
        sc2 = self._score(w, [*sc.cands, fc])
        r1, r2 = sc.res, sc2.res
        better = sc2.quality == Quality.GOOD or (r2.ok and not r1.ok) or (r2.ok and r2.fit < r1.fit)
        return sc2 if better else sc

    def _retry_regressor(self, w: _Frame, sc: _Scored, late: bool) -> _Scored:
        """'auto' policy: the cheap candidates scored badly and the network has not run: RO from its pose alone,
        taken when GOOD. Skipped past the deadline."""
        if sc.quality == Quality.GOOD or self.regressor is None or w.regressor_used \
                or self.cfg.regressor_policy != "auto" or late:
            return sc
        rc = self._regressor_candidate(w.frame)
        if rc is None:
            return sc
        w.regressor_used = True
        assert self.ref_pose is not None and self.ref_intr is not None
        res = self.ro.optimize(w.fp, [rc[1]], self.ref_pose, self.ref_intr, w.deadline)
        quality, st = self.assess(res, w.fp, None)
        if quality != Quality.GOOD:
            return sc
        # the feature pose (if any) stays the fallback of a view the map cannot judge
        return _Scored(cands=[rc], res=res, quality=quality, stats=st, feat_pose=sc.feat_pose)

    def _refine(self, w: _Frame, sc: _Scored) -> ROResult:
        """Sub-voxel polish of RO's pose (RO's pose kept when rejected, or past the deadline)."""
        res = sc.res
        if self.refiner is None or not res.ok:
            return res
        if w.deadline is not None and time.perf_counter() >= w.deadline:
            self.counters.budget_skipped_refine += 1
            return res
        rf = self.refiner.refine(w.fp, res.pose)
        w.ms["refine"], w.ms["refine_cpu"], sc.stats["refine"] = rf.ms, rf.cpu_ms, rf.reason
        return dataclasses.replace(res, pose=rf.pose)

    # ------------------------------------------------------------------ quality
    def probe(self, fp: FramePoints, pose: np.ndarray, stride: int = 16) -> tuple[float, float, float]:
        """(overlap, inlier, in_volume): share of the frame's in-volume points that land in observed voxels
        at ``pose``, share of those within half the truncation of the surface, and share of the frame's
        points inside the volume (points outside can be neither judged nor fused)."""
        if self.vol.device.type != "cpu":
            return self._probe_torch(fp, pose, stride)
        c = self.cfg
        pts = fp.sample(stride, 5).astype(np.float64)
        if len(pts) == 0:
            return 0.0, 0.0, 0.0
        vol = self.vol
        g = ((pts @ pose[:3, :3].T + pose[:3, 3]) - vol.origin) / vol.voxel_size
        dims = np.asarray(vol.dims)
        inside = np.all((g >= 0) & (g < dims), axis=1)
        gi = g[inside].astype(np.int64)
        in_vol = len(gi) / len(pts)
        if len(gi) < c.min_in_volume * len(pts):
            return 0.0, 0.0, in_vol
        i, j, k = gi[:, 0], gi[:, 1], gi[:, 2]
        idx = vol.voxel_index(i, j, k)
        w = vol.weight.numpy()[idx] > 0
        n_obs = int(w.sum())
        if n_obs == 0:
            return 0.0, 0.0, in_vol
        ts = np.abs(vol.tsdf.numpy()[idx[w]].astype(np.float32))
        return n_obs / len(gi), float((ts < c.inlier_band).mean()), in_vol

    def _probe_torch(self, fp: FramePoints, pose: np.ndarray, stride: int) -> tuple[float, float, float]:
        """:meth:`probe` on the volume's device (GPU): the points and the volume stay there, three numbers return."""
        import torch
        vol, c = self.vol, self.cfg
        pts = fp.sample_tensor(stride, 5).double()
        n = int(pts.shape[0])
        if n == 0:
            return 0.0, 0.0, 0.0
        P = torch.from_numpy(np.ascontiguousarray(pose, dtype=np.float64)).to(pts.device)
        org = torch.from_numpy(vol.origin).to(pts.device)
        g = ((pts @ P[:3, :3].T + P[:3, 3]) - org) / vol.voxel_size
        dims = torch.tensor(vol.dims, dtype=torch.float64, device=pts.device)
        gi = g[((g >= 0) & (g < dims)).all(1)].long()
        n_in = int(gi.shape[0])
        in_vol = n_in / n
        if n_in < c.min_in_volume * n:
            return 0.0, 0.0, in_vol
        i, j, k = gi[:, 0], gi[:, 1], gi[:, 2]
        idx = vol.voxel_index(i, j, k)
        w = vol.weight[idx] > 0
        ts = vol.tsdf[idx[w]].float().abs()
        n_obs, n_in_band = (int(v) for v in torch.stack([w.sum(), (ts < c.inlier_band).sum()]).tolist())
        if n_obs == 0:
            return 0.0, 0.0, in_vol
        return n_obs / n_in, n_in_band / n_obs, in_vol

    def assess(self, res: ROResult, fp: FramePoints, feat_pose: np.ndarray | None = None) -> tuple[Quality,
                                                                                                     dict[str, Any]]:
        """GOOD / POOR for one RO result (LOST is decided by the run of non-GOOD frames)."""
        c = self.cfg
        overlap, inlier, in_vol = self.probe(fp, res.pose)
        st: dict[str, Any] = {"overlap": round(overlap, 3), "inlier": round(inlier, 3), "in_volume": round(in_vol, 3),
                              "fit": round(res.fit, 4),
                              "successes": res.successes,
                              "coverage_ratio": round(res.coverage / max(1, res.n_points), 3)}
        good = res.ok and overlap >= c.good_overlap and inlier >= c.good_inlier
        st["feature_agrees"] = False
        if feat_pose is not None:
            dt, dr = pose_distance(res.pose, feat_pose)
            st["feature_disagreement"] = [round(dt, 4), round(dr, 3)]
            if dt > c.max_disagreement_m or dr > c.max_disagreement_deg:
                good = False
            else:
                agree_m, agree_deg = self._agree_bounds()
                st["feature_agrees"] = bool(dt < agree_m and dr < agree_deg)
        return (Quality.GOOD if good else Quality.POOR), st

    # ------------------------------------------------------------------ fuse / LOST
    def _settle(self, w: _Frame, pose: np.ndarray, quality: Quality, ro_ok: bool,
               feature_agrees: bool) -> tuple[TrackState, bool]:
        """(state, fused) of a tracked frame at ``pose``; fuses it when GOOD and no relocalisation awaits
        confirmation.

        Not GOOD: a relocalisation that does not hold goes back to LOST; otherwise the frame counts towards LOST,
        unless RO improved the pose and a confident feature pose agrees with it (e.g. the view leaves the mapped
        volume: visual odometry goes on, not fused)."""
        if quality == Quality.GOOD:
            self.bad_run = 0
            if self.confirm > 0:
                self.confirm += 1
                if self.confirm >= self.cfg.reloc_confirm:
                    self.confirm = 0
                    log.info("frame %d: relocalisation confirmed: fusion resumes", w.frame.index)
            if self.confirm > 0:
                return TrackState.RELOCALISING, False
            w.ms["integrate"] = self._fuse(w.frame, pose, w.feats)
            return TrackState.TRACKED, True
        if self.confirm > 0:
            self.confirm = 0
            self.lost = True
        elif not (ro_ok and feature_agrees):
            self._bad()
        if not ro_ok:
            log.info("frame %d: RO found no improving particle: start pose kept, not fused", w.frame.index)
            return TrackState.FAILED, False
        return TrackState.POOR, False

    def _bad(self) -> None:
        self.bad_run += 1
        if not self.lost and self.bad_run >= self.cfg.lost_after:
            self.lost = True
            log.info("tracking LOST after %d non-GOOD frames: relocalising against %d keyframes",
                     self.bad_run, len(self.keyframes))

    def _relocalise(self, w: _Frame) -> TrackResult:
        """LOST: hypotheses from keyframes (and the last fused pose), each verified by RO against the map."""
        frame, ms = w.frame, w.ms
        t0 = time.perf_counter()
        self.counters.reloc_attempts += 1
        hyps = self.keyframes.query(w.feats(), self.cfg.reloc_candidates, **self._feat_kw())
        assert self.last_fused_pose is not None and self.last_fused_intr is not None
        trials: list[tuple[str, np.ndarray, np.ndarray, Intrinsics]] = [
            (f"keyframe:{h.keyframe.index}", h.pose, h.keyframe.pose, h.keyframe.intr) for h in hyps]
        trials.append(("last_fused", self.last_fused_pose, self.last_fused_pose, self.last_fused_intr))
        t1 = time.perf_counter()
        best = self._best_trial(w.fp, trials)
        ms.update({"reloc_match": (t1 - t0) * 1e3, "ro": (time.perf_counter() - t1) * 1e3})
        if best is None:
            pose = self.poses[-1]
            self.poses.append(pose)
            self.pose_ok.append(False)
            self.prev_frame = frame
            return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=pose, state=TrackState.LOST,
                               fused=False, valid_ratio=w.valid_ratio, ms=ms, quality=Quality.LOST,
                               stats={"reloc_hypotheses": len(hyps)})
        name, res, st, ref, ref_intr = best
        self.counters.relocalisations += 1
        log.info("frame %d: relocalised from %s (overlap %.2f, inlier %.2f); confirming", frame.index, name,
                 st["overlap"], st["inlier"])
        self.lost, self.bad_run = False, 0
        self.ref_pose, self.ref_intr = ref, ref_intr
        st["reloc_hypotheses"] = len(hyps)
        fused, state, self.confirm = False, TrackState.RELOCALISING, 1
        if self.cfg.reloc_confirm <= 1:
            self.confirm = 0
            ms["integrate"] = self._fuse(frame, res.pose, w.feats)
            fused, state = True, TrackState.TRACKED
        self._remember(frame, res.pose, True, w.feats)
        return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=res.pose, state=state, fused=fused,
                           fit=res.fit, start_fit=res.start_fit, start_mode=name, valid_ratio=w.valid_ratio,
                           ms=ms, ro=res, quality=Quality.GOOD, stats=st, relocalised=True)

    def _best_trial(self, fp: FramePoints, trials: list[tuple[str, np.ndarray, np.ndarray, Intrinsics]]
                    ) -> tuple[str, ROResult, dict[str, Any], np.ndarray, Intrinsics] | None:
        """The GOOD relocalisation trial (name, start, reference pose, its intrinsics) of the highest
        overlap x inlier, as (name, RO result, stats, reference pose, intrinsics); None when none is GOOD."""
        best: tuple[float, tuple[str, ROResult, dict[str, Any], np.ndarray, Intrinsics]] | None = None
        for name, start, ref, ref_intr in trials:
            res = self.ro.optimize(fp, [start], ref, ref_intr)
            q, st = self.assess(res, fp, None)
            score = st["overlap"] * st["inlier"]
            if q == Quality.GOOD and (best is None or score > best[0]):
                best = (score, (name, res, st, ref, ref_intr))
        return None if best is None else best[1]

    # ------------------------------------------------------------------ state
    def _fuse(self, frame: RGBDFrame, pose: np.ndarray, feats: _LazyFeatures) -> float:
        t0 = time.perf_counter()
        depth = frame.depth
        if self.vcfg.depth_min > 0:
            depth = np.where(depth >= np.float32(self.vcfg.depth_min), depth, np.float32(0))
        self.vol.integrate(depth, frame.color, frame.intrinsics, pose)
        self.last_fused_pose = pose
        self.last_fused_intr = frame.intrinsics
        self.ref_pose, self.ref_intr = pose, frame.intrinsics
        self.keyframes.maybe_add(frame.index, pose, frame.intrinsics, feats)
        return (time.perf_counter() - t0) * 1e3

    def _features(self, frame: RGBDFrame) -> FeatureFrame | None:
        c = self.cfg
        return extract_features(frame, c.features, c.feature_count, c.feature_scale, self.vcfg.depth_min,
                                self.vcfg.depth_max)

    def _match(self, feats: _LazyFeatures) -> RelPose | None:
        """Feature relative pose previous -> current frame (extracting either side's features if needed)."""
        prev = self.prev_feats() if self.prev_feats is not None else None
        cur = feats()
        if prev is None or cur is None or len(prev) < 3 or len(cur) < 3:
            return None
        return feature_relative_pose(prev, cur, **self._feat_kw())

    def _feat_kw(self) -> dict[str, Any]:
        c = self.cfg
        return {"ratio": c.feature_ratio, "inlier_m": c.feature_inlier_m, "iters": c.feature_ransac_iters,
                "min_inliers": c.feature_min_inliers}

    def _remember(self, frame: RGBDFrame, pose: np.ndarray, ok: bool, feats: _LazyFeatures) -> None:
        self.poses.append(pose)
        self.pose_ok.append(ok)
        self.prev_feats, self.prev_feat_pose = feats, pose
        self.prev_frame = frame
        if self._imu:  # keep the samples from the last one at or before this frame on (it covers the next window)
            t = frame_time_ns(frame)
            i = max(0, sum(1 for s in self._imu if s.t_ns <= t) - 1)
            self._imu = self._imu[i:][-self.cfg.imu_max_samples:]


def _load_regressor(tcfg: TrackingConfig, device: torch.device) -> PoseModel | None:
    """The pose regressor of ``tracking.regressor_weights`` on ``device`` (None without weights)."""
    if not tcfg.regressor_weights:
        return None
    try:
        from profusion_live.tracking.regressor import load_regressor
    except ImportError as e:
        raise ConfigError(f"tracking.regressor_weights is set but the pose regressor is unavailable: {e}") from None
    # On the volume's device: with a GPU the network runs there on every frame pair it is asked for.
    return load_regressor(tcfg.regressor_weights, tcfg.regressor_arch, device=device,
                          ignore_keys=tuple(tcfg.regressor_ignore_keys))


def make_tracker(volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig,
                 **kw: Any) -> Tracker | ReferenceTracker:
    """The tracker ``tracking.method`` names: :class:`Tracker` ('ours') or the paper's reference tracker."""
    if tcfg.method == "reference":
        return ReferenceTracker(volume, tcfg, vcfg, **kw)
    if tcfg.method != "ours":
        raise ConfigError(f"tracking.method must be 'ours' or 'reference', got {tcfg.method!r}")
    return Tracker(volume, tcfg, vcfg, **kw)
