"""Keyframes for relocalisation: features + 3D points + pose of trusted (fused) frames.

When tracking is LOST the current frame is matched against the stored keyframes; each good feature
match gives a world pose hypothesis ``T_world_kf @ T_kf_cur`` which the tracker verifies with RO
against the TSDF (seen from the keyframe's camera) before trusting it.
"""
from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from profusion_live.frame import Intrinsics
from profusion_live.geometry import inv_se3, orthonormalize, rotation_angle
from profusion_live.tracking.initialisers import FeatureFrame, RelPose, feature_relative_pose


@dataclass
class Keyframe:
    index: int
    pose: np.ndarray
    """T_world_cam of the keyframe (refined, fused)."""
    intr: Intrinsics
    source: Any = field(repr=False, default=None)
    """A FeatureFrame, None, or a callable returning one (extracted on first use, thread-safe)."""

    @property
    def feats(self) -> FeatureFrame | None:
        if callable(self.source):
            self.source = self.source()
        return self.source


@dataclass
class RelocHypothesis:
    keyframe: Keyframe
    rel: RelPose
    pose: np.ndarray
    """T_world_cam hypothesis of the current frame."""


class KeyframeStore:
    """Keyframes of trusted frames. With ``background`` the features of a new keyframe are extracted in one
    worker thread (ORB: 10-25 ms per frame), off the tracking thread; :meth:`query` waits for them. A keyframe
    with fewer than ``min_features`` features is never stored (or, extracted in the background, never used)."""

    def __init__(self, every: int = 5, trans: float = 0.10, rot_deg: float = 10.0, max_size: int = 200,
                 background: bool = False, min_features: int = 20) -> None:
        self.every, self.trans, self.rot_deg, self.max_size = int(every), float(trans), float(rot_deg), int(max_size)
        self.min_features = int(min_features)
        self.frames: list[Keyframe] = []
        self._since = 0
        self.background = bool(background)
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.frames)

    def _submit(self, fn: Callable[[], Any]) -> None:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="profusion-keyframes")
                weakref.finalize(self, self._pool.shutdown, wait=False)  # a dropped store frees its thread
            self._pool.submit(fn)

    def close(self) -> None:
        """Stop the worker thread (pending extractions finish first)."""
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def maybe_add(self, index: int, pose: np.ndarray, intr: Intrinsics, feats) -> bool:
        """Offer a fused frame; stored every ``every`` offers or after enough motion since the last keyframe.

        ``feats`` is a FeatureFrame, None, or a callable returning one (features are then extracted
        only when the frame is actually stored: at once, or in the worker thread with ``background``;
        a keyframe whose extraction finds fewer than ``min_features`` features is never used).
        """
        self._since += 1
        if self.frames:
            last = self.frames[-1].pose
            moved = np.linalg.norm(pose[:3, 3] - last[:3, 3])
            turned = np.degrees(rotation_angle(pose[:3, :3] @ last[:3, :3].T))
            if self._since < self.every and moved < self.trans and turned < self.rot_deg:
                return False
        if callable(feats):
            if self.background:
                self._submit(feats)
            else:
                feats = feats()
        if not callable(feats) and (feats is None or len(feats) < self.min_features):
            return False
        self.frames.append(Keyframe(index, pose.copy(), intr, feats))
        self._since = 0
        if len(self.frames) > self.max_size:  # thin out: drop every other one of the older half
            half = len(self.frames) // 2
            self.frames = self.frames[:half][::2] + self.frames[half:]
        return True

    def query(self, feats: FeatureFrame | None, k: int = 3, **kw) -> list[RelocHypothesis]:
        """The ``k`` keyframes whose feature pose to ``feats`` has the most RANSAC inliers (ok ones only)."""
        if feats is None or len(feats) < 3 or not self.frames:
            return []
        hyps = []
        for kf in self.frames:
            kf_feats = kf.feats
            if kf_feats is None or len(kf_feats) < self.min_features:
                continue
            rp = feature_relative_pose(kf_feats, feats, **kw)
            if rp is not None and rp.ok:
                hyps.append(RelocHypothesis(kf, rp, orthonormalize(kf.pose @ rp.T)))
        hyps.sort(key=lambda h: -h.rel.inliers)
        return hyps[:k]


def pose_distance(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation degrees) between two poses."""
    E = inv_se3(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))
