"""``profusion demo``: render a small fast-motion scene, reconstruct it, write pictures.

Needs no camera and no download: the input is rendered by ``profusion_live.synth``. The world
is the scene's frame (the first camera starts at its ground-truth pose), so the mesh can be
compared with the scene's reference mesh directly.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from profusion_live.config import Config

log = logging.getLogger(__name__)

ROOM = (4.0, 5.0, 2.7)
MARGIN = 0.2


def run_demo(out: Path, cfg: Config, *, frames: int = 90, width: int = 640, height: int = 480,
             motion: str = "fast", progress: bool = True, scene_seed: int = 0) -> dict:
    """Render, reconstruct and picture the demo scene into ``out`` (one output set, see outputs.py)."""
    from profusion_live.outputs import OutputSet

    with OutputSet(out) as outs:
        report = _demo(outs, cfg, frames=frames, width=width, height=height, motion=motion, progress=progress,
                       scene_seed=scene_seed)
    if outs.interrupted:
        report["interrupted_while_writing"] = True
    return report


def _demo(outs, cfg: Config, *, frames: int, width: int, height: int, motion: str, progress: bool,
          scene_seed: int) -> dict:
    from tqdm import tqdm

    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.reconstruct import Reconstruction
    from profusion_live.synth import generate_sequence
    from profusion_live.util import progress_enabled

    out = outs.dir  # the staging folder; committed whole at the end
    seq_dir = out / "sequence"
    bar = tqdm(total=frames, unit="frame", desc="render", disable=not progress_enabled(progress), leave=False)

    def rendered(k: int, n: int) -> None:
        bar.update(1)

    info = generate_sequence(seq_dir, scene_seed=scene_seed, room_size=ROOM, motion=motion, n_frames=frames,
                             width=width, height=height, progress=rendered)
    bar.close()
    ds = open_dataset(seq_dir, intrinsics=cfg.data.intrinsics)  # a profile (`--intrinsics`) replaces the exact one
    gt = ds.groundtruth()
    assert gt is not None, "a synthetic sequence always has its ground truth"
    gt_t, gt_p = gt
    room = np.asarray(info.get("room_size", ROOM), dtype=np.float64)
    voxel = cfg.volume.voxel_size or 0.02
    lo = -MARGIN * np.ones(3)
    dims = tuple(int(math.ceil((r + 2 * MARGIN) / voxel / 8) * 8) for r in room)
    extent = np.asarray(dims) * voxel
    cam0 = gt_p[0][:3, 3]
    first_cam = tuple(float(x) for x in (cam0 - lo) / extent)
    cfg = cfg.with_overrides(volume=dict(voxel_size=voxel, dims=dims, first_cam=first_cam,
                                         depth_max=cfg.volume.depth_max))
    rec = Reconstruction(cfg, ds.layout, first_pose=gt_p[0])
    log.info("demo: %d frames of a %.0fx%.0fx%.1f m room, %s motion (%.0f deg/s, %.2f m/s); volume %dx%dx%d at %.0f cm",
             len(ds), *room, motion, info.get("motion_stats", {}).get("mean_angular_speed_deg_s", float("nan")),
             info.get("motion_stats", {}).get("mean_linear_speed_m_s", float("nan")), *dims, voxel * 100)
    rec.run(ds.iter_frames(prefetch=4), total=len(ds), progress=progress)
    with outs.finishing():
        report = _finish(outs, rec, ds, info, cfg, motion, gt_t, gt_p)
        outs.commit()
    return report


def _finish(outs, rec, ds, info, cfg: Config, motion: str, gt_t, gt_p) -> dict:
    from profusion_live.datasets import open_dataset
    from profusion_live.eval.plots import plot_trajectory_topdown, render_mesh_png
    from profusion_live.eval.reconstruction import load_points, reconstruction_metrics, sample_points, visible_points
    from profusion_live.eval.trajectory import ate
    from profusion_live.pipeline.reconstruct import _atomic_write_text, write_outputs

    out = outs.dir
    seq_dir = out / "sequence"
    report = rec.report(groundtruth=(gt_t, gt_p), skipped=ds.skipped, source=f"synthetic demo ({motion})")
    report["synth"] = {k: v for k, v in info.items() if k in ("motion_stats", "room_size", "motion", "n_frames")}
    paths = write_outputs(rec, out, report)
    # Pictures a person would rather look at than read.
    from profusion_live.util import import_open3d

    o3d = import_open3d()

    m = o3d.io.read_triangle_mesh(str(paths["mesh"]))
    V, F = np.asarray(m.vertices), np.asarray(m.triangles)
    C = (np.asarray(m.vertex_colors) * 255).astype(np.uint8)
    if len(F):
        # The synthetic world is z-up: look down into the room from above one side.
        render_mesh_png(out / "mesh.png", V, F, C, up=(0.0, 0.0, 1.0), direction=(-0.35, -0.9, 1.4))
    t, p = rec.trajectory()
    a = ate(t, p, gt_t, gt_p)
    plot_trajectory_topdown(out / "trajectory.png", p, gt_p, alignment=a.alignment,
                            title=f"{motion} motion: ATE {a.rmse_m * 100:.2f} cm")
    ref = seq_dir / "reference_mesh.ply"
    if ref.is_file() and len(F):
        rec_pts = sample_points(m, 100_000)
        # Only the part of the room the camera saw can be complete: the reference points near the
        # ground-truth-posed depth of every 3rd frame.
        ref_pts = load_points(ref, 100_000)
        sub = open_dataset(seq_dir, stride=3)
        seen = list(sub)
        ref_pts = visible_points(ref_pts, seen, [f.T_world_cam_gt for f in seen], cfg.volume.depth_max)
        report["reconstruction"] = reconstruction_metrics(rec_pts, ref_pts)
        report["reconstruction"]["reference"] = "reference mesh points seen by the ground-truth cameras"
        _atomic_write_text(paths["report"], json.dumps(report, indent=2))
    return report
