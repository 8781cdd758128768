"""Tracking: randomized optimization (RO) against the TSDF, start-pose initialisers, tracker state."""
from profusion_live.tracking.result import Quality, TrackCounters, TrackResult, TrackState
from profusion_live.tracking.ro import RandomizedOptimizer, ROResult, prepare_points
from profusion_live.tracking.tracker import START_MODES, Tracker

__all__ = ["START_MODES", "Quality", "ROResult", "RandomizedOptimizer", "TrackCounters", "TrackResult", "TrackState",
           "Tracker", "prepare_points"]
