"""Tracking: randomized optimization (RO) against the TSDF, start-pose initialisers, tracker state."""
from profusion_live.tracking.ro import RandomizedOptimizer, ROResult, prepare_points
from profusion_live.tracking.tracker import START_MODES, Tracker, TrackResult

__all__ = ["RandomizedOptimizer", "ROResult", "prepare_points", "Tracker", "TrackResult", "START_MODES"]
