#!/usr/bin/env python3
"""Robustness suite (issue #3 §3): every start mode of profusion_live and Open3D dense SLAM (CPU),
on the same inputs in one run, at frame-drop rates 0-80 %.

Inputs
  synthetic  --scenes rooms x --motions {smooth, fast, shake, fast_rotation} x --sensors {raw, noisy},
             rendered by ``profusion_live.synth`` once and cached under ``OUT/sequences/``;
  real       the shared sequences (``../shared/data``: fr1_rpy_first40, fr1_desk_first9,
             7scenes_redkitchen_0000-0199, the first --real-max-frames frames of each);
  each at every --drops rate: frames dropped uniformly at random (seeded, the first frame kept;
  ``profusion_live.datasets.select_indices``, the rule of ``open_dataset(drop=)``).
Methods
  ours:<mode> for every mode in ``tracking.tracker.START_MODES`` (zero = RO only, as ROSEFusion;
             'imu' is skipped on inputs without IMU samples: there it would be 'zero' again);
  reference:zero  ``tracking.method: reference`` (the paper's tracker exactly, tracking/reference.py): without
             network weights its candidates are {previous pose} only, i.e. the zero-only (ROSEFusion) path with
             s0 smoothing / re-derivation, strides 32/16/8 unscaled, 20 iterations, fusion of every tracked
             frame, free-space carving (``--no-reference`` skips it; ``--reference-starts mix`` with weights);
  start-only:features  the feature start pose chained frame to frame, no RO (the "PR" of the ablation);
  open3d     Open3D 0.20 ``t.pipelines.slam.Model`` on CPU (benchmarks/bench_vs_open3d.run_open3d).
Metrics
  ATE-RMSE (cm, SE(3)-aligned), orientation RMSE (deg), failure (tracked < 40 % of the frames or
  ATE > 10 cm; "tracked" = frames the tracker trusted and fused; Open3D reports no tracking state, so
  only the ATE rule applies to it), FPS (frames / processing wall time, frames preloaded), RPE
  per consecutive kept frames (median / min / max) and, on synthetic inputs, completeness (share of
  the *visible* reference within 5 / 10 cm of our mesh) and accuracy (mean distance of mesh points
  to the reference, cm). The visible reference keeps the points of ``reference_mesh.ply`` within
  5 cm of the union of the sequence's own depth maps back-projected with the ground-truth poses.

Outputs in OUT (default out/robustness/): ``results.md`` (summary, ablation, per-group details and
real-data tables), ``runs.csv`` / ``runs.json`` (one row per input x method), ``ate_vs_drop.png``,
``failures_vs_drop.png``, ``trajectories/*.png``; ``--write-results`` also writes
benchmarks/RESULTS.md (command, machine, date, tables).

    python benchmarks/robustness.py --quick              # ~3 min subset
    python benchmarks/robustness.py --write-results      # full suite (target <= 30 min on 2 cores)
    python benchmarks/robustness.py --scenes 2 --motions fast --sensors raw --drops 0 0.5 --no-real
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import logging
import math
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
REAL_SEQS = ("tum_fr1_rpy_first40", "tum_fr1_desk_first9", "7scenes_redkitchen_0000-0199")
MOTIONS = ("smooth", "fast", "shake", "fast_rotation")
SENSORS = ("raw", "noisy")
DROPS = (0.0, 0.2, 0.5, 0.67, 0.8)
ROOM = (4.0, 5.0, 2.7)
MARGIN = 0.2
FAIL_TRACKED = 0.40
FAIL_ATE_M = 0.10
VISIBLE_TOL_M = 0.05
START_ONLY = "start-only:features"
OPEN3D = "open3d"

log = logging.getLogger("robustness")


# ---------------------------------------------------------------------------------------------- inputs

@dataclass
class Sequence_:
    """One preloaded input sequence (all frames, before dropping)."""

    name: str
    kind: str  # synthetic | real
    frames: list
    gt: tuple[np.ndarray, np.ndarray]
    layout: str
    ds: Any
    scene: int = -1
    motion: str = "-"
    sensor: str = "-"
    room: tuple[float, float, float] | None = None
    visible_ref: np.ndarray | None = None
    has_imu: bool = False


@dataclass
class Run:
    """One input x method."""

    input: str
    kind: str
    scene: int
    motion: str
    sensor: str
    drop: float
    method: str
    frames: int
    tracked: int = 0
    fps: float = float("nan")
    ate_cm: float = float("nan")
    rot_deg: float = float("nan")
    rpe_median_cm: float = float("nan")
    rpe_min_cm: float = float("nan")
    rpe_max_cm: float = float("nan")
    rpe_median_deg: float = float("nan")
    completeness_5cm: float = float("nan")
    completeness_10cm: float = float("nan")
    accuracy_cm: float = float("nan")
    failed: bool = True
    error: str = ""
    rpe_cm: list = field(default_factory=list, repr=False)
    rpe_deg: list = field(default_factory=list, repr=False)


def synth_name(scene: int, motion: str, sensor: str, n: int, w: int, h: int) -> str:
    return f"s{scene}_{motion}_{sensor}_{n}f_{w}x{h}"


def ensure_synthetic(cache: Path, scene: int, motion: str, sensor: str, n: int, w: int, h: int) -> Path:
    """Render (once) and return the TUM folder of one synthetic sequence."""
    from profusion_live.synth import generate_sequence

    d = cache / synth_name(scene, motion, sensor, n, w, h)
    if (d / "synth.json").is_file() and (d / "reference_mesh.ply").is_file():
        return d
    generate_sequence(d, scene_seed=scene, room_size=ROOM, motion=motion, n_frames=n, sensor=sensor,
                      width=w, height=h, seed=scene, overwrite=True)
    return d


def visible_reference(seq_dir: Path, frames: list, gt_poses: np.ndarray, depth_max: float,
                      n_ref: int = 100_000) -> np.ndarray:
    """Reference points the cameras could see: within 5 cm of the GT-posed back-projected depth maps.

    Cached as ``visible_ref.npy`` in the sequence folder.
    """
    from profusion_live.eval.reconstruction import load_points, visible_points

    cache = seq_dir / "visible_ref.npy"
    if cache.is_file():
        return np.load(cache)
    ref = load_points(seq_dir / "reference_mesh.ply", n_ref)
    vis = visible_points(ref, frames, gt_poses, depth_max, tol=VISIBLE_TOL_M)
    np.save(cache, vis)
    return vis


def load_sequence(path: Path, kind: str, max_frames: int | None = None, **meta) -> Sequence_:
    from profusion_live.datasets import open_dataset

    ds = open_dataset(path, max_frames=max_frames)
    frames = list(ds.iter_frames())
    gt = ds.groundtruth()
    has_imu = any(bool(getattr(f, "meta", {}) and f.meta.get("imu")) for f in frames[1:3])
    return Sequence_(ds.name if kind == "real" else path.name, kind, frames, gt, ds.layout, ds, has_imu=has_imu,
                     **meta)


def drop_frames(frames: list, drop: float, seed: int) -> list:
    from profusion_live.datasets.base import select_indices

    keep = select_indices(len(frames), drop=float(drop), seed=seed)
    return [frames[int(i)] for i in keep]


# --------------------------------------------------------------------------------------------- methods

def available_modes() -> list[str]:
    from profusion_live.tracking.tracker import START_MODES

    return list(START_MODES)


def _volume_overrides(seq: Sequence_, voxel: float, depth_max: float) -> dict:
    """Synthetic: a grid that holds the room, first camera at its GT pose (as ``profusion demo``)."""
    if seq.room is None:
        return {"voxel_size": voxel, "depth_max": depth_max}
    room = np.asarray(seq.room, dtype=np.float64)
    lo = -MARGIN * np.ones(3)
    dims = tuple(int(math.ceil((r + 2 * MARGIN) / voxel / 8) * 8) for r in room)
    extent = np.asarray(dims) * voxel
    cam0 = seq.gt[1][0][:3, 3]
    first_cam = tuple(float(x) for x in np.clip((cam0 - lo) / extent, 0.0, 1.0))
    return {"voxel_size": voxel, "dims": dims, "first_cam": first_cam, "depth_max": depth_max}


def _first_gt_pose(seq: Sequence_, frames: list) -> np.ndarray | None:
    if seq.room is None:
        return None
    T = frames[0].T_world_cam_gt
    return np.asarray(T if T is not None else seq.gt[1][0], dtype=np.float64)


CONFIG_PATH: str | None = None
"""--config: a YAML applied over the defaults for every run of ours (e.g. to compare tracking settings)."""


def run_ours(seq: Sequence_, frames: list, mode: str, voxel: float, depth_max: float, recon: bool,
             n_rec: int = 50_000):
    from profusion_live.config import load_config
    from profusion_live.eval.reconstruction import reconstruction_metrics, sample_points
    from profusion_live.pipeline.reconstruct import Reconstruction

    method = "ours"
    if mode.startswith("reference:"):
        method, mode = "reference", mode.split(":", 1)[1]
    cfg = load_config(CONFIG_PATH).with_overrides(volume=_volume_overrides(seq, voxel, depth_max),
                                                  tracking={"start": mode, "method": method})
    rec = Reconstruction(cfg, seq.layout, first_pose=_first_gt_pose(seq, frames))
    rec.run(frames, total=len(frames), progress=False)
    if cfg.tracking.global_pass and method != "reference":  # the offline global pass (issue #12); FPS: first pass
        from profusion_live.pipeline.refuse import global_pass

        global_pass(rec, lambda: iter(frames))
    t, p = rec.trajectory()
    tracked = sum(1 for r in rec.results if r.fused)
    fps = len(frames) / rec.wall_s if rec.wall_s > 0 else float("nan")
    rm = None
    if recon and seq.visible_ref is not None and rec.volume is not None:
        m = rec.volume.extract_mesh()
        pts = sample_points(m, n_rec) if len(m.faces) else np.zeros((0, 3))
        rm = reconstruction_metrics(pts, seq.visible_ref)
    return t, p, tracked, fps, rm


def run_start_only(seq: Sequence_, frames: list, depth_max: float):
    """Feature start pose (ORB + depth + RANSAC) chained frame to frame, no RO: the ablation's "PR"."""
    from profusion_live.config import load_config
    from profusion_live.tracking.initialisers import extract_features, feature_relative_pose

    c = load_config(CONFIG_PATH).tracking
    pose = _first_gt_pose(seq, frames)
    pose = np.eye(4) if pose is None else pose
    poses, tracked = [pose], 1
    t0 = time.perf_counter()
    prev = extract_features(frames[0], c.features, c.feature_count, c.feature_scale, 0.1, depth_max)
    for f in frames[1:]:
        cur = extract_features(f, c.features, c.feature_count, c.feature_scale, 0.1, depth_max)
        rp = feature_relative_pose(prev, cur, ratio=c.feature_ratio, inlier_m=c.feature_inlier_m,
                                   iters=c.feature_ransac_iters, min_inliers=c.feature_min_inliers)
        if rp is not None and rp.ok:
            pose = pose @ rp.T
            tracked += 1
        poses.append(pose)
        if cur is not None:
            prev = cur
    wall = time.perf_counter() - t0
    t = np.array([f.timestamp for f in frames])
    return t, np.array(poses), tracked, len(frames) / wall if wall > 0 else float("nan")


def run_peer(seq: Sequence_, frames: list, voxel: float, depth_max: float):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_vs_open3d import run_open3d

    fps, a = run_open3d(seq.ds, frames, voxel, depth_max)
    return fps, a


def evaluate_run(run: Run, t: np.ndarray, p: np.ndarray, gt: tuple[np.ndarray, np.ndarray]) -> None:
    from profusion_live.eval.trajectory import ate, rpe

    a = ate(t, p, *gt)
    r = rpe(t, p, *gt)
    run.ate_cm, run.rot_deg = a.rmse_m * 100, a.rot_rmse_rotalign_deg
    _set_rpe(run, r)


def _set_rpe(run: Run, r) -> None:
    run.rpe_median_cm, run.rpe_min_cm, run.rpe_max_cm = r.trans_median_cm, r.trans_min_cm, r.trans_max_cm
    run.rpe_median_deg = r.rot_median_deg
    run.rpe_cm = [round(float(x), 4) for x in r.trans_errors_cm]
    run.rpe_deg = [round(float(x), 4) for x in r.rot_errors_deg]


def judge(run: Run, has_states: bool = True) -> None:
    tracked_ok = (not has_states) or run.tracked >= FAIL_TRACKED * run.frames
    run.failed = bool(run.error) or not np.isfinite(run.ate_cm) or run.ate_cm > FAIL_ATE_M * 100 or not tracked_ok


def run_method(seq: Sequence_, frames: list, drop: float, method: str, args, plot_dir: Path | None) -> Run:
    run = Run(seq.name, seq.kind, seq.scene, seq.motion, seq.sensor, drop, method, len(frames))
    voxel = args.voxel if seq.kind == "synthetic" else args.real_voxel
    try:
        t, poses = None, None
        if method == OPEN3D:
            run.fps, a = run_peer(seq, frames, voxel, args.depth_max)
            run.ate_cm, run.rot_deg = a.rmse_m * 100, a.rot_rmse_rotalign_deg
            run.tracked = len(frames)
        elif method == START_ONLY:
            t, poses, run.tracked, run.fps = run_start_only(seq, frames, args.depth_max)
            evaluate_run(run, t, poses, seq.gt)
        else:
            mode = method.split(":", 1)[1] if method.startswith("ours:") else method
            recon = seq.kind == "synthetic" and any(abs(drop - d) < 1e-9 for d in args.recon_drops)
            t, poses, run.tracked, run.fps, rm = run_ours(seq, frames, mode, voxel, args.depth_max, recon)
            evaluate_run(run, t, poses, seq.gt)
            if rm is not None:
                run.completeness_5cm = rm["completeness"]["5cm"]
                run.completeness_10cm = rm["completeness"]["10cm"]
                run.accuracy_cm = rm["accuracy_mean_cm"]
    except Exception as e:  # noqa: BLE001 - one broken run must not stop the suite
        log.warning("%s drop %.0f%% %s: %s", seq.name, drop * 100, method, e)
        run.error = re.sub(r"\x1b\[[0-9;]*m", "", f"{type(e).__name__}: {e}")[:200]
    judge(run, has_states=method != OPEN3D)
    if plot_dir is not None and poses is not None and not run.error and len(poses) >= 3:
        _plot_traj(plot_dir, run, t, poses, seq)
    return run


def _plot_traj(plot_dir: Path, run: Run, t: np.ndarray, poses: np.ndarray, seq: Sequence_) -> None:
    from profusion_live.eval.plots import plot_trajectory_topdown
    from profusion_live.eval.trajectory import ate

    try:
        gt_t, gt_p = seq.gt
        a = ate(t, poses, gt_t, gt_p)
        plot_dir.mkdir(parents=True, exist_ok=True)
        name = f"{run.input}_drop{round(run.drop * 100)}_{run.method.replace(':', '-')}.png"
        plot_trajectory_topdown(plot_dir / name, poses, gt_p, alignment=a.alignment,
                                title=f"{run.input} drop {run.drop:.0%} {run.method}: ATE {a.rmse_m * 100:.1f} cm")
    except Exception as e:  # noqa: BLE001 - plots are a convenience
        log.info("plot failed: %s", e)


# ----------------------------------------------------------------------------------------------- tables

def _f(x: float, nd: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def _mean(xs: Sequence[float]) -> float:
    a = np.asarray([x for x in xs if np.isfinite(x)], dtype=np.float64)
    return float(a.mean()) if len(a) else float("nan")


def _median(xs: Sequence[float]) -> float:
    a = np.asarray([x for x in xs if np.isfinite(x)], dtype=np.float64)
    return float(np.median(a)) if len(a) else float("nan")


def method_order(methods: list[str]) -> list[str]:
    order = {m: i for i, m in enumerate(available_modes())}
    ours = sorted((m for m in methods if m.startswith("ours:")), key=lambda m: (order.get(m[5:], 99), m))
    ref = sorted(m for m in methods if m.startswith("reference:"))
    return ours + ref + [m for m in (START_ONLY, OPEN3D) if m in methods]


def summary_table(runs: list[Run], drops: Sequence[float]) -> str:
    methods = method_order(sorted({r.method for r in runs}))
    hdr = ["method", "runs", "failures", "mean ATE cm", "median ATE cm", "FPS"]
    hdr += [f"fail @{d:.0%}" for d in drops]
    hdr += ["compl. 5 cm", "compl. 10 cm", "acc. cm"]
    lines = ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for m in methods:
        rs = [r for r in runs if r.method == m]
        row = [m, str(len(rs)), str(sum(r.failed for r in rs)), _f(_mean([r.ate_cm for r in rs])),
               _f(_median([r.ate_cm for r in rs])), _f(_mean([r.fps for r in rs]), 1)]
        for d in drops:
            rd = [r for r in rs if abs(r.drop - d) < 1e-9]
            row.append(f"{sum(r.failed for r in rd)}/{len(rd)}" if rd else "-")
        syn = [r for r in rs if r.kind == "synthetic"]
        row += [_f(_mean([r.completeness_5cm for r in syn]), 3), _f(_mean([r.completeness_10cm for r in syn]), 3),
                _f(_mean([r.accuracy_cm for r in syn]))]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def details_table(runs: list[Run]) -> str:
    """Synthetic: per input group (motion x sensor x drop) and method, over scenes."""
    syn = [r for r in runs if r.kind == "synthetic"]
    if not syn:
        return "(no synthetic inputs)"
    methods = method_order(sorted({r.method for r in syn}))
    hdr = ["motion", "sensor", "drop", "method", "scenes", "mean ATE cm", "rot deg", "failures", "FPS",
           "compl. 10 cm", "acc. cm"]
    lines = ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    groups = sorted({(r.motion, r.sensor, r.drop) for r in syn},
                    key=lambda g: (MOTIONS.index(g[0]) if g[0] in MOTIONS else 9, g[1], g[2]))
    for mo, se, dr in groups:
        for m in methods:
            rs = [r for r in syn if (r.motion, r.sensor, r.drop, r.method) == (mo, se, dr, m)]
            if not rs:
                continue
            lines.append("| " + " | ".join([
                mo, se, f"{dr:.0%}", m, str(len(rs)), _f(_mean([r.ate_cm for r in rs])),
                _f(_mean([r.rot_deg for r in rs])), f"{sum(r.failed for r in rs)}/{len(rs)}",
                _f(_mean([r.fps for r in rs]), 1), _f(_mean([r.completeness_10cm for r in rs]), 3),
                _f(_mean([r.accuracy_cm for r in rs]))]) + " |")
    return "\n".join(lines)


def real_table(runs: list[Run]) -> str:
    real = [r for r in runs if r.kind == "real"]
    if not real:
        return "(no real inputs)"
    methods = method_order(sorted({r.method for r in real}))
    hdr = ["sequence", "drop", "frames", "method", "ATE cm", "rot deg", "RPE med cm", "tracked", "failed", "FPS"]
    lines = ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for name in sorted({r.input for r in real}):
        for dr in sorted({r.drop for r in real if r.input == name}):
            for m in methods:
                for r in (x for x in real if (x.input, x.drop, x.method) == (name, dr, m)):
                    lines.append("| " + " | ".join([
                        name, f"{dr:.0%}", str(r.frames), m, _f(r.ate_cm), _f(r.rot_deg), _f(r.rpe_median_cm),
                        f"{r.tracked}/{r.frames}", "yes" if r.failed else "no", _f(r.fps, 1)]) + " |")
    return "\n".join(lines)


ABLATION = (
    (START_ONLY, "PR only: feature start pose, no RO"),
    ("ours:zero", "RO only: zero start (ROSEFusion-style)"),
    ("ours:const_vel", "const. velocity start + RO"),
    ("ours:features", "PR + RO: feature start + RO"),
    ("ours:mix", "PR + RO: all starts (mix) + RO"),
    ("reference:zero", "the paper's tracker, zero-only (no weights): RO from the previous pose"),
    ("reference:mix", "the paper's tracker: previous + network starts"),
)


def ablation_table(runs: list[Run], drops: Sequence[float]) -> str:
    """RPE statistics pooled over all frame pairs of all inputs, per drop rate (the paper's PR / RO / PR+RO)."""
    hdr = ["variant", "method", "drop", "pairs", "RPE median cm", "min cm", "max cm", "median deg", "max deg"]
    lines = ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    present = {r.method for r in runs}
    extra = [(m, m) for m in method_order(sorted(present)) if m.startswith("ours:") and m not in dict(ABLATION)]
    for m, label in list(ABLATION) + extra:
        if m not in present:
            continue
        for d in list(drops) + [None]:
            rs = [r for r in runs if r.method == m and (d is None or abs(r.drop - d) < 1e-9)]
            tc = np.concatenate([np.asarray(r.rpe_cm, float) for r in rs]) if rs else np.zeros(0)
            td = np.concatenate([np.asarray(r.rpe_deg, float) for r in rs]) if rs else np.zeros(0)
            if len(tc) == 0:
                continue
            lines.append("| " + " | ".join([label, m, "all" if d is None else f"{d:.0%}", str(len(tc)),
                                             _f(np.median(tc)), _f(tc.min()), _f(tc.max()), _f(np.median(td)),
                                             _f(td.max())]) + " |")
    return "\n".join(lines)


def plots(out: Path, runs: list[Run], drops: Sequence[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = method_order(sorted({r.method for r in runs}))
    for what, fn, ylabel in (("ate_vs_drop", lambda rs: _median([r.ate_cm for r in rs]), "median ATE (cm)"),
                             ("failures_vs_drop", lambda rs: 100 * np.mean([r.failed for r in rs]) if rs else np.nan,
                              "failed runs (%)")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for m in methods:
            ys = [fn([r for r in runs if r.method == m and abs(r.drop - d) < 1e-9]) for d in drops]
            ax.plot([d * 100 for d in drops], ys, marker="o", label=m)
        ax.set_xlabel("frames dropped (%)")
        ax.set_ylabel(ylabel)
        if what == "ate_vs_drop":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"{what}.png", dpi=110)
        plt.close(fig)


# ------------------------------------------------------------------------------------------------ main

def machine_info() -> dict[str, str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        load = "?"
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False).stdout.strip()
    except Exception:  # noqa: BLE001
        rev = "?"
    return {"nproc": str(os.cpu_count()), "cpu": cpu, "platform": platform.platform(), "load_at_end": load,
            "git": rev or "?"}


def build_inputs(args, cache: Path, bar_desc: Callable[[str], None]) -> list[Sequence_]:
    seqs: list[Sequence_] = []
    for scene in range(args.scenes):
        for motion in args.motions:
            for sensor in args.sensors:
                bar_desc(f"render s{scene} {motion} {sensor}")
                d = ensure_synthetic(cache, scene, motion, sensor, args.frames, args.width, args.height)
                s = load_sequence(d, "synthetic", scene=scene, motion=motion, sensor=sensor, room=ROOM)
                s.visible_ref = visible_reference(d, s.frames, np.array([f.T_world_cam_gt for f in s.frames]),
                                                  args.depth_max)
                seqs.append(s)
    for name in args.real:
        p = Path(name) if Path(name).exists() else SHARED / name
        if not p.is_dir():
            log.warning("skip %s: %s not found", name, p)
            continue
        bar_desc(f"load {p.name}")
        seqs.append(load_sequence(p, "real", max_frames=args.real_max_frames))
    return seqs


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "robustness", help="output dir (sequences cached here)")
    ap.add_argument("--quick", action="store_true",
                    help="~3 min subset: 1 scene x {fast, shake} x noisy x drops {0, 50, 80} %% at 16 frames, "
                         "and fr1_desk_first9 at drops {0, 50} %%")
    ap.add_argument("--scenes", type=int, default=6, help="synthetic rooms (scene seeds 0..N-1)")
    ap.add_argument("--motions", nargs="*", default=list(MOTIONS), choices=MOTIONS)
    ap.add_argument("--sensors", nargs="*", default=list(SENSORS), choices=SENSORS)
    ap.add_argument("--frames", type=int, default=30, help="frames per synthetic sequence (before dropping)")
    ap.add_argument("--width", type=int, default=320, help="synthetic image width (RO strides scale with it)")
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--drops", nargs="*", type=float, default=list(DROPS), help="frame-drop shares")
    ap.add_argument("--recon-drops", nargs="*", type=float, default=[0.0],
                    help="drop shares at which our meshes are scored against the reference (mesh extraction costs)")
    ap.add_argument("--real", nargs="*", default=list(REAL_SEQS), help="real sequences (names under ../shared/data)")
    ap.add_argument("--no-real", action="store_true", help="synthetic inputs only")
    ap.add_argument("--real-max-frames", type=int, default=40, help="first N frames of each real sequence")
    ap.add_argument("--modes", nargs="*", default=None,
                    help="our start modes (default: every mode in tracking.tracker.START_MODES)")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--no-reference", action="store_true", help="skip the paper's reference tracker row(s)")
    ap.add_argument("--reference-starts", nargs="*", default=["zero"], choices=["zero", "mix"],
                    help="reference-mode rows (mix equals zero without network weights)")
    ap.add_argument("--no-start-only", action="store_true", help="skip the feature start-pose-only (no RO) baseline")
    ap.add_argument("--voxel", type=float, default=0.02, help="voxel size on synthetic rooms, both methods (m)")
    ap.add_argument("--real-voxel", type=float, default=0.01, help="voxel size on real sequences (m)")
    ap.add_argument("--depth-max", type=float, default=3.0, help="depth range, both methods (m)")
    ap.add_argument("--seed", type=int, default=0, help="frame-drop seed")
    ap.add_argument("--plots", type=int, default=8, help="trajectory plots to write (hardest inputs first)")
    ap.add_argument("--write-results", action="store_true", help="also write benchmarks/RESULTS.md")
    ap.add_argument("--results-path", type=Path, default=ROOT / "benchmarks" / "RESULTS.md")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--config", help="YAML config applied over the defaults for our runs (e.g. tracking settings)")
    ap.add_argument("--note", default="", help="a line written at the top of the tables (e.g. why a run is reduced)")
    a = ap.parse_args(argv)
    if a.quick:
        a.scenes, a.motions, a.sensors, a.frames = 1, ["fast", "shake"], ["noisy"], 16
        a.drops, a.real, a.plots = [0.0, 0.5, 0.8], ["tum_fr1_desk_first9"], 4
        a._real_drops = [0.0, 0.5]
    else:
        a._real_drops = list(a.drops)
    if a.no_real:
        a.real = []
    a.argv = list(sys.argv[1:] if argv is None else argv)
    return a


def run_suite(args: argparse.Namespace) -> dict[str, Any]:
    from tqdm import tqdm

    t_start = time.perf_counter()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "sequences"
    modes = args.modes if args.modes is not None else available_modes()
    pbar = tqdm(total=0, unit="run", disable=args.no_progress, dynamic_ncols=True)
    seqs = build_inputs(args, cache, lambda s: pbar.set_description_str(s, refresh=True))
    t_inputs = time.perf_counter() - t_start
    methods = [f"ours:{m}" for m in modes]
    if not args.no_reference:
        methods += [f"reference:{m}" for m in args.reference_starts]
    if not args.no_start_only:
        methods.append(START_ONLY)
    if not args.no_open3d:
        methods.append(OPEN3D)
    jobs = []
    for s in seqs:
        for d in (args.drops if s.kind == "synthetic" else args._real_drops):
            for m in methods:
                if m == "ours:imu" and not s.has_imu:
                    continue  # no IMU samples: 'imu' would run 'zero' again
                jobs.append((s, d, m))
    pbar.reset(total=len(jobs))
    runs: list[Run] = []
    skipped_imu = "imu" in modes and not any(s.has_imu for s in seqs)
    frames_cache: dict[tuple[str, float], list] = {}
    hardest = max((d for _, d, _ in jobs), default=0.0)
    plot_jobs = {id(j) for j in [j for j in jobs if j[2] in ("ours:mix", "ours:zero", START_ONLY) and j[1] == hardest]
                 [: args.plots]}
    for job in jobs:
        s, d, m = job
        pbar.set_description_str(f"{s.name} drop {d:.0%} {m}", refresh=False)
        key = (s.name, d)
        if key not in frames_cache:
            frames_cache.clear()
            frames_cache[key] = drop_frames(s.frames, d, args.seed)
        runs.append(run_method(s, frames_cache[key], d, m, args,
                               out / "trajectories" if id(job) in plot_jobs else None))
        pbar.update(1)
        pbar.set_postfix_str(f"{sum(r.failed for r in runs)} failed", refresh=False)
    pbar.close()
    wall = time.perf_counter() - t_start
    info = machine_info()
    res = {"runs": runs, "wall_s": wall, "inputs_s": t_inputs, "machine": info, "modes": modes,
           "skipped_imu": skipped_imu, "methods": methods, "n_inputs": len(seqs), "args": args}
    write_outputs(out, res, args)
    return res


def render_markdown(res: dict[str, Any], args: argparse.Namespace, for_results: bool = False) -> str:
    runs: list[Run] = res["runs"]
    info = res["machine"]
    drops = sorted({r.drop for r in runs})
    cmd = "python benchmarks/robustness.py " + " ".join(args.argv)
    syn = sorted({(r.scene, r.motion, r.sensor) for r in runs if r.kind == "synthetic"})
    real = sorted({r.input for r in runs if r.kind == "real"})
    head = [
        "# Robustness suite results" if for_results else "# Robustness suite",
        "",
        *([f"> {args.note}", ""] if args.note else []),
        f"- command: `{cmd.strip()}`",
        (f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='minutes')}; git {info['git']} "
        f"(plus uncommitted work in progress of the team)"),
        (f"- machine: {info['nproc']} cores, {info['cpu']}, {info['platform']}; **shared with other engineers, "
        f"timings noisy** (load average at the end: {info['load_at_end']}); compare FPS only within this run"),
        (f"- wall time: {res['wall_s'] / 60:.1f} min ({res['inputs_s']:.0f} s rendering/loading inputs); "
        f"{len(runs)} runs"),
        (f"- synthetic: {args.scenes} scenes x {sorted({m for _, m, _ in syn}, key=MOTIONS.index)} x "
        f"{sorted({s for _, _, s in syn})}, {args.frames} frames at {args.width}x{args.height} (30 fps), "
        f"voxel {args.voxel} m, first camera at its GT pose; real: {', '.join(real) or 'none'} "
        f"(first {args.real_max_frames} frames, voxel {args.real_voxel} m); depth <= {args.depth_max} m"),
        (f"- drops: {', '.join(f'{d:.0%}' for d in drops)} of the frames (seed {args.seed}, first frame kept)"
        + (f"; real inputs at {', '.join(f'{d:.0%}' for d in args._real_drops)}" if args.quick else "")),
        (f"- methods: {', '.join(res['methods'])}"
        + ("; `imu` skipped: no input carries IMU samples (it would run `zero` again)" if res["skipped_imu"] else "")),
        (f"- failure: tracked (fused) < {FAIL_TRACKED:.0%} of the frames or ATE > {FAIL_ATE_M * 100:.0f} cm "
        "(Open3D reports no tracking state: ATE rule only). Completeness/accuracy: synthetic runs at drop "
        f"{', '.join(f'{d:.0%}' for d in args.recon_drops)}, vs the reference points within 5 cm of the GT-posed "
        "depth (what the cameras saw); not computed for Open3D (run_open3d exposes no map). "
        "RPE: consecutive kept frames (not computed for Open3D: run_open3d returns the ATE only)."),
        "",
    ]
    body = [
        "## Summary (all inputs)", "", summary_table(runs, drops), "",
        ("![ATE vs drop](ate_vs_drop.png) ![failures vs drop](failures_vs_drop.png)" if not for_results else
         "Plots: `ate_vs_drop.png`, `failures_vs_drop.png`, `trajectories/` in the output dir."), "",
        "## Ablation: start pose only / RO only / start pose + RO (RPE over all frame pairs)", "",
        ablation_table(runs, drops), "",
        "## Real sequences", "", real_table(runs), "",
        "## Synthetic details (mean over scenes per motion x sensor x drop)", "", details_table(runs), "",
    ]
    errs = [r for r in runs if r.error]
    if errs:
        body += ["## Errors", ""] + [f"- {r.input} drop {r.drop:.0%} {r.method}: {r.error}" for r in errs[:30]] + [""]
    return "\n".join(head + body)


def write_outputs(out: Path, res: dict[str, Any], args: argparse.Namespace) -> None:
    runs: list[Run] = res["runs"]
    drops = sorted({r.drop for r in runs})
    rows = [{k: v for k, v in asdict(r).items() if k not in ("rpe_cm", "rpe_deg")} for r in runs]
    if rows:
        with open(out / "runs.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    (out / "runs.json").write_text(json.dumps({"machine": res["machine"], "wall_s": res["wall_s"],
                                               "runs": [asdict(r) for r in runs]}, indent=1))
    if runs:
        plots(out, runs, drops)
    (out / "results.md").write_text(render_markdown(res, args))
    if args.write_results:
        args.results_path.write_text(render_markdown(res, args, for_results=True))


def main(argv: Sequence[str] | None = None) -> int:
    global CONFIG_PATH
    args = parse_args(argv)
    CONFIG_PATH = args.config
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        from profusion_live.util import import_open3d

        o3d = import_open3d()  # the one door: loads a libusb first (a fresh machine has none)
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    except ImportError:
        args.no_open3d = True
    res = run_suite(args)
    runs: list[Run] = res["runs"]
    print(summary_table(runs, sorted({r.drop for r in runs})))
    print(f"\n{len(runs)} runs in {res['wall_s'] / 60:.1f} min; tables in {args.out / 'results.md'}"
          + (f" and {args.results_path}" if args.write_results else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
