"""Evaluation: ATE / RPE of TUM trajectories, reconstruction metrics, headless plots.

``plots`` is not imported here (it pulls in matplotlib / Open3D on use); import
``profusion_live.eval.plots`` explicitly.
"""
from profusion_live.eval.reconstruction import load_points, reconstruction_metrics, sample_points
from profusion_live.eval.trajectory import (
    AteResult,
    RpeResult,
    TrajectoryError,
    associate,
    ate,
    evaluate,
    evaluate_files,
    format_report,
    interpolate_poses,
    read_tum,
    rpe,
    time_offset_scan,
    write_tum,
)

__all__ = [
    "AteResult", "RpeResult", "TrajectoryError", "associate", "ate", "evaluate", "evaluate_files",
    "format_report", "read_tum", "rpe", "write_tum", "interpolate_poses", "time_offset_scan", "reconstruction_metrics", "sample_points", "load_points",
]
