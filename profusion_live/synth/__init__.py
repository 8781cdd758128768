"""Synthetic RGB-D sequences with exact ground truth: the embedded demo input and the
fast-motion benchmarks (no download, no camera).

>>> from profusion_live.synth import generate_sequence
>>> summary = generate_sequence("/tmp/demo", n_frames=40, width=320, height=240)  # doctest: +SKIP

Pieces: ``make_scene`` (procedural furnished room, ``scene``), ``make_rooms`` (a storey of connected
furnished rooms, ``rooms``), ``render`` (Open3D ray casting,
z-depth + shaded colour, ``render``), trajectories ``smooth | fast | shake | fast_rotation | walk``
(``trajectory``), sensor models ``raw | noisy`` (``sensor``), and the TUM writer (``writer``).
The function ``render`` lives in ``profusion_live.synth.render`` (not re-exported, so that the
module name stays importable). World frame: z up, metres; poses ``T_world_cam`` camera-to-world with OpenCV camera axes.
"""
from __future__ import annotations

from profusion_live.synth.render import RenderResult, default_intrinsics, render_full
from profusion_live.synth.rooms import RoomsLayout, make_rooms
from profusion_live.synth.scene import Scene, make_scene
from profusion_live.synth.sensor import SENSORS, NoisyParams, apply_sensor, depth_sigma
from profusion_live.synth.trajectory import (
    MOTIONS,
    drop_frames,
    fast,
    fast_rotation,
    make_trajectory,
    motion_stats,
    shake,
    smooth,
    walk,
    walk_frames,
)
from profusion_live.synth.writer import DEPTH_SCALE, SyntheticSequence, generate_sequence

__all__ = [
    "DEPTH_SCALE", "MOTIONS", "SENSORS", "NoisyParams", "RenderResult", "RoomsLayout", "Scene", "SyntheticSequence",
    "apply_sensor", "default_intrinsics", "depth_sigma", "drop_frames", "fast", "fast_rotation",
    "generate_sequence", "make_rooms", "make_scene", "make_trajectory", "motion_stats", "render_full",
    "shake", "smooth", "walk", "walk_frames",
]
