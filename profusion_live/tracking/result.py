"""The types our tracker and the paper's reference tracker share: the per-frame result, the run's counters,
the pose-regressor interface they take.

The state and quality names are the strings written to ``report.json`` (``str`` enums: a member equals, hashes,
prints and serialises as its value).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from profusion_live.frame import RGBDFrame
    from profusion_live.tracking.ro import ROResult

__all__ = ["PoseModel", "Quality", "TrackCounters", "TrackResult", "TrackState"]


class _StrEnum(str, Enum):
    """A ``str`` enum whose ``str()`` and ``format()`` give the value (as ``enum.StrEnum``, Python >= 3.11)."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return str(self.value).__format__(spec)


class TrackState(_StrEnum):
    """What happened to one frame."""

    FIRST = "first"
    """The first frame: defines the world, fused."""
    TRACKED = "tracked"
    """GOOD: refined and fused."""
    POOR = "poor"
    """RO improved the pose but it is not trusted: not fused."""
    FAILED = "failed"
    """RO found no improvement: start pose kept, not fused."""
    GATED = "gated"
    """Too little valid depth: last fused pose kept, not fused."""
    LOST = "lost"
    """LOST and relocalisation found nothing: last pose kept, not fused."""
    RELOCALISING = "relocalising"
    """A verified relocalisation awaiting confirmation: not fused."""


class Quality(_StrEnum):
    """How far the tracker trusts a frame's pose."""

    GOOD = "GOOD"
    """Fused (or counted towards a relocalisation's confirmation)."""
    POOR = "POOR"
    """Not fused."""
    LOST = "LOST"
    """Tracking lost: relocalising against the keyframes."""


@dataclass(kw_only=True)
class TrackResult:
    """One frame's outcome."""

    index: int
    timestamp: float
    pose: np.ndarray
    """T_world_cam the frame is given (the trajectory)."""
    state: TrackState
    fused: bool
    fit: float = 1.0
    """RO's fitness at the end (mean |tsdf| / trunc, lower is better); 0 on the first frame."""
    start_fit: float = 1.0
    """RO's fitness of the winning start pose."""
    start_mode: str = ""
    """Name of the winning start candidate ('zero', 'features', ..., 'keyframe:N', 'features_only')."""
    valid_ratio: float = 0.0
    ms: dict[str, float] = field(default_factory=dict)
    """Per-step milliseconds (prepare, candidates, ro, refine, integrate, ...)."""
    ro: ROResult | None = None
    quality: Quality = Quality.GOOD
    stats: dict[str, Any] = field(default_factory=dict)
    """Quality statistics: overlap, inlier, fit, successes, coverage ratio, disagreement, candidates."""
    relocalised: bool = False
    """This frame's pose came from a keyframe relocalisation."""
    regressor_used: bool = False
    """The pose regressor ran on this frame."""


@dataclass(kw_only=True)
class TrackCounters:
    """What a tracker did over a run beyond tracking (``report.json`` "tracking_policy")."""

    regressor_runs: int = 0
    """Network runs (frame pairs given to the pose regressor)."""
    regressor_wins: int = 0
    """Frames whose winning start was the regressor's."""
    regressor_ms: float = 0.0
    """Time spent in the regressor (ms, summed)."""
    relocalisations: int = 0
    """Verified relocalisations (LOST -> confirming)."""
    reloc_attempts: int = 0
    """LOST frames matched against the keyframes."""
    feature_retries: int = 0
    """Frames re-scored with the feature pose after the cheap starts fell short ('on_demand')."""
    budget_skipped_retries: int = 0
    """Feature retries skipped because the live frame budget was spent."""
    budget_skipped_refine: int = 0
    """Dense refinements skipped because the live frame budget was spent."""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class PoseModel(Protocol):
    """What the trackers need of the pose regressor (:class:`~profusion_live.tracking.regressor.PoseRegressor`)."""

    def relative_pose(self, prev: RGBDFrame, cur: RGBDFrame) -> np.ndarray:
        """``T_prev_cur`` (4x4): maps points of the current camera into the previous camera."""
        ...
