"""Evaluation: ATE / RPE of TUM trajectories, reconstruction metrics, headless plots.

``plots`` is not imported here (it pulls in matplotlib / Open3D on use); import
``profusion_live.eval.plots`` explicitly.
"""
from profusion_live.eval.reconstruction import load_points, reconstruction_metrics, sample_points
from profusion_live.eval.trajectory import (
    AteResult, RpeResult, TrajectoryError, associate, ate, evaluate, evaluate_files, format_report,
    read_tum, rpe, write_tum,
)

__all__ = [
    "AteResult", "RpeResult", "TrajectoryError", "associate", "ate", "evaluate", "evaluate_files",
    "format_report", "read_tum", "rpe", "write_tum", "reconstruction_metrics", "sample_points", "load_points",
]
