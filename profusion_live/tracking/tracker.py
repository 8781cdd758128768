"""Frame-to-model tracking: start-pose candidates, RO refinement, tracking quality, relocalisation.

The tracker knows nothing of threads or files: feed it frames, it returns a pose per frame and
fuses the frames it trusts into the volume it owns a reference to.

Per frame:
1. Candidate start poses (``tracking.start``): zero motion, constant velocity, feature pose
   (ORB/SIFT + depth + RANSAC), IMU gyro rotation, the learned regressor (when weights are given,
   by policy) — one (10240, 32) RO sweep scores them all and the best continues (METHOD §3 "mix").
2. Quality from RO statistics and a probe of the refined pose against the map: ``GOOD`` (fused),
   ``POOR`` (not fused) or ``LOST`` (after ``lost_after`` consecutive non-GOOD frames). Then
   (``tracking.refine``) a dense point-to-TSDF Gauss-Newton polish of RO's pose below the voxel size;
   RO's pose is kept when the polish is rejected (see :mod:`profusion_live.tracking.refine`) and, in live
   mode, when the frame budget is already spent.
3. While LOST: match the frame against stored keyframes (features + RANSAC), verify each hypothesis
   with RO against the TSDF seen from that keyframe; fusion resumes only after ``reloc_confirm``
   consecutive GOOD frames. No frame is fused while LOST or confirming.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from profusion_live.config import TrackingConfig, VolumeConfig
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, make_se3, orthonormalize
from profusion_live.tracking.initialisers import (FeatureFrame, RelPose, extract_features, feature_relative_pose,
                                                  frame_time_ns, imu_relative_rotation)
from profusion_live.tracking.keyframes import KeyframeStore, pose_distance
from profusion_live.tracking.ro import FramePoints, RandomizedOptimizer, ROResult, prepare_points
from profusion_live.tracking.refine import DenseRefiner, refine_enabled

log = logging.getLogger(__name__)

START_MODES = ("zero", "const_vel", "features", "imu", "mix")
QUALITIES = ("GOOD", "POOR", "LOST")


@dataclass
class TrackResult:
    index: int
    timestamp: float
    pose: np.ndarray
    state: str
    """'first' (defines the world), 'tracked' (GOOD: refined and fused), 'poor' (RO improved but the pose is
    not trusted: not fused), 'failed' (RO found no improvement: start pose kept, not fused), 'gated' (too little
    valid depth: last fused pose kept, not fused), 'lost' (LOST, relocalisation found nothing: last pose kept)
    or 'relocalising' (a verified relocalisation awaiting confirmation: not fused)."""
    fused: bool
    fit: float = 1.0
    start_fit: float = 1.0
    start_mode: str = ""
    valid_ratio: float = 0.0
    ms: dict = field(default_factory=dict)
    ro: ROResult | None = None
    quality: str = "GOOD"
    """GOOD (fused), POOR (not fused) or LOST (tracking lost; relocalising)."""
    stats: dict = field(default_factory=dict)
    """Quality statistics: overlap, inlier, fit, successes, coverage ratio, disagreement, candidates."""
    relocalised: bool = False
    """This frame's pose came from a keyframe relocalisation."""
    regressor_used: bool = False


class _LazyFeatures:
    """Features of one frame, extracted on first use (ORB costs 10-25 ms per 640x480 frame here).

    Thread-safe: the keyframe store may extract them in its background thread while the tracker asks
    for them; the first caller computes, a concurrent caller waits for that result.
    """

    def __init__(self, fn, frame: RGBDFrame) -> None:
        self._fn, self._frame = fn, frame
        self._done = False
        self._val: FeatureFrame | None = None
        self._lock = threading.Lock()

    def __call__(self) -> FeatureFrame | None:
        if not self._done:
            with self._lock:
                if not self._done:
                    self._val = self._fn(self._frame)
                    self._done, self._frame = True, None
        return self._val


class Tracker:
    """PROFusion tracking loop with weight-free initialisers, tracking states and relocalisation."""

    def __init__(self, volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig,
                 extra_starts=None, regressor=None) -> None:
        if tcfg.start not in START_MODES:
            raise ValueError(f"tracking.start must be one of {START_MODES}, got {tcfg.start!r}")
        if tcfg.regressor_policy not in ("auto", "always"):
            raise ValueError(f"tracking.regressor_policy must be 'auto' or 'always', got {tcfg.regressor_policy!r}")
        self.vol = volume
        self.cfg = tcfg
        self.vcfg = vcfg
        self.ro = RandomizedOptimizer(volume, tcfg)
        # the refinement kernel has a CPU body only so far: GPU volumes keep RO's pose (issue: CUDA refine)
        on_cpu = getattr(getattr(volume, "device", None), "type", "cpu") == "cpu"
        self.refiner = DenseRefiner(volume, tcfg) if refine_enabled(tcfg) and on_cpu else None
        self.extra_starts = extra_starts  # callable(frame, tracker) -> list[(name, pose)]
        self.regressor = regressor  # object with relative_pose(prev_frame, cur_frame) -> T_prev_cur
        if self.regressor is None and tcfg.regressor_weights:
            try:
                from profusion_live.tracking.regressor import load_regressor  # type: ignore[import-not-found]
            except ImportError as e:
                from profusion_live.errors import ConfigError
                raise ConfigError(f"tracking.regressor_weights is set but the pose regressor is unavailable: {e}") from None
            # On the volume's device: with a GPU the network runs there on every frame pair it is asked for.
            self.regressor = load_regressor(tcfg.regressor_weights, tcfg.regressor_arch,
                                            device=getattr(volume, "device", None),
                                            ignore_keys=tuple(getattr(tcfg, "regressor_ignore_keys", ())))
        # 'auto' on a GPU: the network scores every frame pair, as in the paper.
        on_gpu = getattr(getattr(volume, "device", None), "type", "cpu") != "cpu"
        self._regressor_every_frame = tcfg.regressor_policy == "always" or (tcfg.regressor_policy == "auto" and on_gpu)
        self.poses: list[np.ndarray] = []
        self.pose_ok: list[bool] = []
        self.last_fused_pose: np.ndarray | None = None
        self.last_fused_intr: Intrinsics | None = None
        self.ref_pose: np.ndarray | None = None
        self.ref_intr: Intrinsics | None = None
        self.keyframes = KeyframeStore(tcfg.keyframe_every, tcfg.keyframe_trans, tcfg.keyframe_rot_deg,
                                       tcfg.keyframe_max, background=tcfg.keyframe_background)
        self.prev_feats: _LazyFeatures | None = None
        self.prev_feat_pose: np.ndarray | None = None
        self.prev_frame: RGBDFrame | None = None
        self.bad_run = 0
        self.lost = False
        self.confirm = 0  # > 0 while a relocalisation awaits confirmation
        self.policy = {"regressor_runs": 0, "regressor_wins": 0, "regressor_ms": 0.0, "relocalisations": 0,
                       "reloc_attempts": 0}
        self._feat: RelPose | None = None
        self._imu: list = []  # IMU samples since the previous tracked frame (frames in between may be gated)

    # ------------------------------------------------------------------ candidates
    def _uses(self, name: str) -> bool:
        return self.cfg.start in (name, "mix")

    def candidates(self, frame: RGBDFrame) -> list[tuple[str, np.ndarray]]:
        prev = self.poses[-1]
        out: list[tuple[str, np.ndarray]] = []
        start = self.cfg.start
        if start in ("zero", "mix"):
            out.append(("zero", prev))
        if self._uses("const_vel") and len(self.poses) >= 2 and self.pose_ok[-1] and self.pose_ok[-2]:
            vel = inv_se3(self.poses[-2]) @ prev  # T_prev2_prev
            out.append(("const_vel", orthonormalize(prev @ vel)))
        if self._uses("features") and self._feat is not None and self._feat.ok and self.prev_feat_pose is not None:
            fpose = orthonormalize(self.prev_feat_pose @ self._feat.T)
            # In 'mix', a feature pose within its own noise (~1 cm, 1 deg) of a cheaper candidate adds nothing
            # but noise to the first sweep: drop it.
            if start == "features" or all(pose_distance(fpose, p)[0] > 0.01 or pose_distance(fpose, p)[1] > 1.0
                                          for _, p in out):
                out.append(("features", fpose))
        if self._uses("imu") and self.prev_frame is not None:
            R = imu_relative_rotation(self.prev_frame, frame, self._imu)
            if R is not None:
                base = prev if self.prev_feat_pose is None else self.prev_feat_pose  # the pose of prev_frame
                out.append(("imu", orthonormalize(base @ make_se3(R, np.zeros(3)))))
        if self.extra_starts is not None:
            out.extend(self.extra_starts(frame, self))
        if not out:  # e.g. 'features' without a usable feature pose: fall back to zero motion
            out.append(("zero", prev))
        return out

    def _cheap_disagree(self, cands: list[tuple[str, np.ndarray]]) -> bool:
        """Weight-free candidates disagree (or the feature pose is missing): worth a network run."""
        if self._feat is None or not self._feat.ok:
            return True
        poses = [p for n, p in cands if n != "zero"]
        for i in range(len(poses)):
            for j in range(i + 1, len(poses)):
                dt, dr = pose_distance(poses[i], poses[j])
                if dt > self.cfg.max_disagreement_m / 3 or dr > self.cfg.max_disagreement_deg / 3:
                    return True
        return False

    def _regressor_candidate(self, frame: RGBDFrame) -> tuple[str, np.ndarray] | None:
        if self.regressor is None or self.prev_frame is None:
            return None
        t0 = time.perf_counter()
        T = self.regressor.relative_pose(self.prev_frame, frame)
        self.policy["regressor_runs"] += 1
        self.policy["regressor_ms"] += (time.perf_counter() - t0) * 1e3
        base = self.poses[-1] if self.prev_feat_pose is None else self.prev_feat_pose
        return ("regressor", orthonormalize(base @ np.asarray(T, np.float64)))

    # ------------------------------------------------------------------ quality
    def probe(self, fp: FramePoints, pose: np.ndarray, stride: int = 16) -> tuple[float, float, float]:
        """(overlap, inlier, in_volume): share of the frame's in-volume points that land in observed voxels
        at ``pose``, share of those within half the truncation of the surface, and share of the frame's
        points inside the volume (points outside can be neither judged nor fused)."""
        if self.vol.device.type != "cpu":
            return self._probe_torch(fp, pose, stride)
        pts = fp.sample(stride, 5).astype(np.float64)
        if len(pts) == 0:
            return 0.0, 0.0, 0.0
        vol = self.vol
        g = ((pts @ pose[:3, :3].T + pose[:3, 3]) - vol.origin) / vol.voxel_size
        dims = np.asarray(vol.dims)
        inside = np.all((g >= 0) & (g < dims), axis=1)
        gi = g[inside].astype(np.int64)
        in_vol = len(gi) / len(pts)
        if len(gi) < 0.1 * len(pts):
            return 0.0, 0.0, in_vol
        i, j, k = gi[:, 0], gi[:, 1], gi[:, 2]
        idx = vol.voxel_index(i, j, k)
        w = vol.weight.numpy()[idx] > 0
        n_obs = int(w.sum())
        if n_obs == 0:
            return 0.0, 0.0, in_vol
        ts = np.abs(vol.tsdf.numpy()[idx[w]].astype(np.float32))
        return n_obs / len(gi), float((ts < 0.5).mean()), in_vol

    def _probe_torch(self, fp: FramePoints, pose: np.ndarray, stride: int) -> tuple[float, float, float]:
        """:meth:`probe` on the volume's device (GPU): the points and the volume stay there, three numbers return."""
        import torch
        vol = self.vol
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
        if n_in < 0.1 * n:
            return 0.0, 0.0, in_vol
        i, j, k = gi[:, 0], gi[:, 1], gi[:, 2]
        idx = vol.voxel_index(i, j, k)
        w = vol.weight[idx] > 0
        ts = vol.tsdf[idx[w]].float().abs()
        n_obs, n_in_band = (int(v) for v in torch.stack([w.sum(), (ts < 0.5).sum()]).tolist())
        if n_obs == 0:
            return 0.0, 0.0, in_vol
        return n_obs / n_in, n_in_band / n_obs, in_vol

    def assess(self, res: ROResult, fp: FramePoints, feat_pose: np.ndarray | None = None) -> tuple[str, dict]:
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
                st["feature_agrees"] = bool(dt < c.max_disagreement_m / 3 and dr < c.max_disagreement_deg / 3)
        return ("GOOD" if good else "POOR"), st

    # ------------------------------------------------------------------ fusion
    def _fuse(self, frame: RGBDFrame, pose: np.ndarray, feats: FeatureFrame | None = None) -> float:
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

    def _match(self, feats: "_LazyFeatures") -> RelPose | None:
        """Feature relative pose previous -> current frame (extracting either side's features if needed)."""
        prev = self.prev_feats() if self.prev_feats is not None else None
        cur = feats()
        if prev is None or cur is None or len(prev) < 3 or len(cur) < 3:
            return None
        return feature_relative_pose(prev, cur, **self._feat_kw())

    def _feat_kw(self) -> dict:
        c = self.cfg
        return dict(ratio=c.feature_ratio, inlier_m=c.feature_inlier_m, iters=c.feature_ransac_iters,
                    min_inliers=c.feature_min_inliers)

    def _remember(self, frame: RGBDFrame, pose: np.ndarray, ok: bool, feats: FeatureFrame | None) -> None:
        self.poses.append(pose)
        self.pose_ok.append(ok)
        self.prev_feats, self.prev_feat_pose = feats, pose
        self.prev_frame = frame
        if self._imu:  # keep the samples from the last one at or before this frame on (it covers the next window)
            t = frame_time_ns(frame)
            i = max(0, sum(1 for s in self._imu if s.t_ns <= t) - 1)
            self._imu = self._imu[i:][-20000:]

    # ------------------------------------------------------------------ main
    def process(self, frame: RGBDFrame, first_pose: np.ndarray | None = None,
                deadline: float | None = None) -> TrackResult:
        """Track (and maybe fuse) one frame. ``deadline`` (``time.perf_counter()`` time; the live pipeline's
        frame budget): RO stops refining once it has passed (after one full level cycle), and the optional
        retries (feature matching, the regressor) are skipped past it. None: no time limit (offline)."""
        vr = frame.valid_ratio
        c = self.cfg
        self._imu.extend(frame.meta.get("imu") or ())
        if not self.poses:
            pose = np.eye(4) if first_pose is None else np.asarray(first_pose, dtype=np.float64)
            feats = _LazyFeatures(self._features, frame)
            ms = {"integrate": self._fuse(frame, pose, feats)}
            self._remember(frame, pose, True, feats)
            return TrackResult(frame.index, frame.timestamp, pose, "first", True, 0.0, 0.0, "", vr, ms)
        if vr < c.min_valid_depth:
            pose = self.poses[-1] if self.lost else self.last_fused_pose
            self._bad()
            self.confirm = 0
            self.poses.append(pose)
            self.pose_ok.append(False)
            log.info("frame %d: only %.0f%% valid depth (< %.0f%%): not tracked, not fused",
                     frame.index, 100 * vr, 100 * c.min_valid_depth)
            return TrackResult(frame.index, frame.timestamp, pose, "gated", False, 1.0, 1.0, "", vr, {},
                               quality="LOST" if self.lost else "POOR")
        t0 = time.perf_counter()
        fp = prepare_points(frame.depth, frame.intrinsics, self.vcfg.depth_min, self.vcfg.depth_max,
                            self.vol.device, self.vol.upload)
        feats = _LazyFeatures(self._features, frame)
        t1 = time.perf_counter()
        ms = {"prepare": (t1 - t0) * 1e3}
        if self.lost:
            return self._relocalise(frame, fp, feats, ms, vr)
        # Features are matched up front in 'features' mode (or feature_policy 'always'); in 'mix' with the
        # 'on_demand' policy only when the cheap candidates do not give a GOOD frame (retry below).
        eager = c.start == "features" or (self._uses("features") and c.feature_policy == "always")
        self._feat = self._match(feats) if eager else None
        cands = self.candidates(frame)
        reg_used = False
        if self.regressor is not None and (self._regressor_every_frame or self._cheap_disagree(cands)):
            rc = self._regressor_candidate(frame)
            if rc is not None:
                cands.append(rc)
                reg_used = True
        t2 = time.perf_counter()
        ms["candidates"] = (t2 - t1) * 1e3
        res = self.ro.optimize(fp, [p for _, p in cands], self.ref_pose, self.ref_intr, deadline)
        feat_pose = None
        if self._feat is not None and self._feat.ok and self._feat.confidence >= 0.3 and self.prev_feat_pose is not None:
            feat_pose = self.prev_feat_pose @ self._feat.T
        quality, st = self.assess(res, fp, feat_pose)
        # On-demand trigger: a non-GOOD frame, or a large correction from the winning start (fast motion,
        # dropped frames: exactly where RO from a cheap start may settle in a wrong minimum).
        moved_t, moved_r = pose_distance(res.pose, cands[res.start_index][1])
        big_move = moved_t > c.feature_trigger_m or moved_r > c.feature_trigger_deg
        late = deadline is not None and time.perf_counter() >= deadline
        want_retry = (quality != "GOOD" or big_move) and not eager and self._uses("features")
        if want_retry and late:
            self.policy["budget_skipped_retries"] = self.policy.get("budget_skipped_retries", 0) + 1
        if want_retry and not late:
            # Cheap starts were not good enough: add the feature pose and score all candidates again.
            self._feat = self._match(feats)
            fc = [cd for cd in self.candidates(frame) if cd[0] == "features"]
            if fc:
                self.policy["feature_retries"] = self.policy.get("feature_retries", 0) + 1
                cands2 = cands + fc
                res2 = self.ro.optimize(fp, [p for _, p in cands2], self.ref_pose, self.ref_intr, deadline)
                fpose = self.prev_feat_pose @ self._feat.T if self._feat.confidence >= 0.3 else None
                q2, st2 = self.assess(res2, fp, fpose)
                if q2 == "GOOD" or (res2.ok and not res.ok) or (res2.ok and res2.fit < res.fit):
                    cands, res, quality, st, feat_pose = cands2, res2, q2, st2, fpose
        if quality != "GOOD" and self.regressor is not None and not reg_used and c.regressor_policy == "auto" \
                and not late:
            rc = self._regressor_candidate(frame)  # cheap candidates scored badly: try the network
            if rc is not None:
                reg_used = True
                res2 = self.ro.optimize(fp, [rc[1]], self.ref_pose, self.ref_intr, deadline)
                q2, st2 = self.assess(res2, fp, None)
                if q2 == "GOOD":
                    cands, res, quality, st = [rc], res2, q2, st2
        t3 = time.perf_counter()
        ms["ro"] = (t3 - t2) * 1e3
        if self.refiner is not None and res.ok and deadline is not None and t3 >= deadline:
            self.policy["budget_skipped_refine"] = self.policy.get("budget_skipped_refine", 0) + 1
        elif self.refiner is not None and res.ok:  # sub-voxel polish of RO's pose; RO's pose kept when rejected
            rf = self.refiner.refine(fp, res.pose)
            res = dataclasses.replace(res, pose=rf.pose)
            ms["refine"], ms["refine_cpu"], st["refine"] = rf.ms, rf.cpu_ms, rf.reason
        mode = cands[res.start_index][0]
        if reg_used and mode == "regressor":
            self.policy["regressor_wins"] += 1
        st["candidates"] = [n for n, _ in cands]
        if self._feat is not None:
            st["feature_inliers"] = self._feat.inliers
            st["feature_confidence"] = round(self._feat.confidence, 3)
            ms["features_match"] = self._feat.ms
        pose = res.pose if res.ok else cands[res.start_index][1]
        if st["in_volume"] < 0.1 and feat_pose is not None:
            pose, mode = orthonormalize(feat_pose), "features_only"  # the map cannot judge this view
        fused, relocalised = False, False
        if quality == "GOOD":
            self.bad_run = 0
            if self.confirm > 0:
                self.confirm += 1
                if self.confirm >= c.reloc_confirm:
                    self.confirm = 0
                    log.info("frame %d: relocalisation confirmed: fusion resumes", frame.index)
            if self.confirm == 0:
                ms["integrate"] = self._fuse(frame, pose, feats)
                fused = True
                state = "tracked"
            else:
                state = "relocalising"
        else:
            if self.confirm > 0:  # a relocalisation that does not hold: back to LOST
                self.confirm = 0
                self.lost = True
            elif not (res.ok and st.get("feature_agrees")):
                # A POOR frame on which a confident feature pose agrees with RO (e.g. the view leaves the
                # mapped volume) keeps visual odometry going: not fused, but not counted towards LOST.
                self._bad()
            state = "failed" if not res.ok else "poor"
            if not res.ok:
                log.info("frame %d: RO found no improving particle: start pose kept, not fused", frame.index)
        self._remember(frame, pose, quality == "GOOD", feats)
        if self.lost:
            quality = "LOST"
        return TrackResult(frame.index, frame.timestamp, pose, state, fused, res.fit, res.start_fit, mode, vr, ms, res,
                           quality, st, relocalised, reg_used)

    def _bad(self) -> None:
        self.bad_run += 1
        if not self.lost and self.bad_run >= self.cfg.lost_after:
            self.lost = True
            log.info("tracking LOST after %d non-GOOD frames: relocalising against %d keyframes",
                     self.bad_run, len(self.keyframes))

    def _relocalise(self, frame: RGBDFrame, fp: FramePoints, feats: FeatureFrame | None, ms: dict,
                    vr: float) -> TrackResult:
        """LOST: hypotheses from keyframes (and the last fused pose), each verified by RO against the map."""
        c = self.cfg
        t0 = time.perf_counter()
        self.policy["reloc_attempts"] += 1
        hyps = self.keyframes.query(feats(), c.reloc_candidates, **self._feat_kw())
        trials: list[tuple[str, np.ndarray, np.ndarray, Intrinsics]] = [
            (f"keyframe:{h.keyframe.index}", h.pose, h.keyframe.pose, h.keyframe.intr) for h in hyps]
        trials.append(("last_fused", self.last_fused_pose, self.last_fused_pose, self.last_fused_intr))
        t1 = time.perf_counter()
        best = None
        for name, start, ref, ref_intr in trials:
            res = self.ro.optimize(fp, [start], ref, ref_intr)
            q, st = self.assess(res, fp, None)
            score = st["overlap"] * st["inlier"]
            if q == "GOOD" and (best is None or score > best[0]):
                best = (score, name, res, st, ref, ref_intr)
        t2 = time.perf_counter()
        ms.update({"reloc_match": (t1 - t0) * 1e3, "ro": (t2 - t1) * 1e3})
        if best is None:
            pose = self.poses[-1]
            self.poses.append(pose)
            self.pose_ok.append(False)
            self.prev_frame = frame
            return TrackResult(frame.index, frame.timestamp, pose, "lost", False, 1.0, 1.0, "", vr, ms, None, "LOST",
                               {"reloc_hypotheses": len(hyps)})
        _, name, res, st, ref, ref_intr = best
        self.policy["relocalisations"] += 1
        log.info("frame %d: relocalised from %s (overlap %.2f, inlier %.2f); confirming", frame.index, name,
                 st["overlap"], st["inlier"])
        self.lost, self.bad_run = False, 0
        self.ref_pose, self.ref_intr = ref, ref_intr
        st["reloc_hypotheses"] = len(hyps)
        fused = False
        state = "relocalising"
        self.confirm = 1
        if c.reloc_confirm <= 1:
            self.confirm = 0
            ms["integrate"] = self._fuse(frame, res.pose, feats)
            fused, state = True, "tracked"
        self._remember(frame, res.pose, True, feats)
        return TrackResult(frame.index, frame.timestamp, res.pose, state, fused, res.fit, res.start_fit, name, vr, ms,
                           res, "GOOD", st, True)


def make_tracker(volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig, **kw):
    """The tracker ``tracking.method`` names: :class:`Tracker` ('ours') or the paper's reference tracker."""
    method = getattr(tcfg, "method", "ours")
    if method == "reference":
        from profusion_live.tracking.reference import ReferenceTracker

        return ReferenceTracker(volume, tcfg, vcfg, **kw)
    if method != "ours":
        from profusion_live.errors import ConfigError

        raise ConfigError(f"tracking.method must be 'ours' or 'reference', got {method!r}")
    return Tracker(volume, tcfg, vcfg, **kw)
