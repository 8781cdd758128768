"""Offline reconstruction: dataset folder -> trajectory, mesh, config and report.

Outputs in ``out_dir``, written as one transaction (:class:`profusion_live.outputs.OutputSet`: staged in
``OUT.partial``, swapped in whole, the previous set kept until then): ``trajectory.txt`` (TUM, camera-to-world), ``mesh.ply`` (colored, same
frame as the trajectory), ``config.yaml`` (resolved configuration), ``report.json`` (frames,
failures, per-stage ms, FPS, ATE when ground truth exists), optionally ``volume.npz``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from profusion_live import ops
from profusion_live.config import Config, resolve_volume
from profusion_live.errors import DatasetError
from profusion_live.frame import RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.ops.device import resolve_device
from profusion_live.outputs import OutputSet
from profusion_live.tracking.tracker import Tracker, TrackResult, make_tracker
from profusion_live.util import atomic_write

if TYPE_CHECKING:
    from profusion_live.pipeline.bootstrap import BootstrapRevision
    from profusion_live.tracking.reference import ReferenceTracker

log = logging.getLogger(__name__)

GATE_PROBE_FRAMES = 10


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, text)


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"mean": 0.0, "median": 0.0, "p95": 0.0}
    a = np.asarray(values)
    return {"mean": round(float(a.mean()), 3), "median": round(float(np.median(a)), 3),
            "p95": round(float(np.percentile(a, 95)), 3)}


def _in_range_ratio(frame: RGBDFrame, dmin: float, dmax: float) -> float:
    d = frame.depth
    return float(np.count_nonzero((d > dmin) & (d <= dmax))) / max(1, d.size)


class Reconstruction:
    """Runs the tracker over frames and collects results; used by the CLI, benchmarks and tests."""

    def __init__(self, cfg: Config, layout: str | None = None, first_pose: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.first_pose = first_pose
        self.vcfg = resolve_volume(cfg.volume, layout)
        self.volume: TSDFVolume  # both set below, before __init__ returns
        self.tracker: Tracker | ReferenceTracker
        self.results: list[TrackResult] = []
        self.load_ms: list[float] = []
        self.frame_ms: list[float] = []
        self.wall_s = 0.0
        self.interrupted = False
        self._no_depth_run = 0
        self.no_depth_error: DatasetError | None = None
        self._started = False
        # Allocate the volume and load the particle sets up front: a grid that does not fit fails
        # before any frame is read, and setup time is kept out of the per-frame figures.
        t0 = time.perf_counter()
        # the reference tracker (free-space carving, its RO loop) runs on the CPU: 'auto' picks it there
        ref_cpu = cfg.tracking.method == "reference" and self.vcfg.device == "auto"
        dev = resolve_device("cpu" if ref_cpu else self.vcfg.device)
        self.vcfg = v = dataclasses.replace(self.vcfg, device=str(dev))  # config.yaml records the device used
        pose0 = np.eye(4) if first_pose is None else np.asarray(first_pose, dtype=np.float64)
        assert v.dims is not None and v.voxel_size is not None, "resolve_volume fills dims and voxel_size"
        self.volume = TSDFVolume.around_camera(
            v.dims, v.voxel_size, v.first_cam, pose0, trunc=v.trunc, max_weight=v.max_weight,
            depth_max=v.depth_max, mark_stride=v.mark_stride, device=dev, weighting=v.weighting,
            sparse=v.storage == "sparse", grow=v.storage == "sparse" and v.grow,
            max_memory=None if v.max_memory is None else v.max_memory * 2**30, spill=v.spill,
            ro_cache=v.ro_cache)
        self.volume.carve_free_space = bool(v.carve_free_space)
        self.tracker = make_tracker(self.volume, self.cfg.tracking, v)
        self.bootstrap: BootstrapRevision | None = None
        """The online revision of the first seconds (``tracking.bootstrap_revise``; pipeline/bootstrap.py)."""
        if cfg.tracking.bootstrap_revise:
            from profusion_live.pipeline.bootstrap import BootstrapRevision

            self.bootstrap = BootstrapRevision(self)
        self.setup_s = time.perf_counter() - t0

    def step(self, frame: RGBDFrame, deadline: float | None = None) -> TrackResult | None:
        """Process one frame. Before the world is defined, frames without usable depth are skipped.
        ``deadline``: see :meth:`Tracker.process` (the live pipeline's frame budget; None offline).
        A frame whose intrinsics carry lens distortion is undistorted first (cached remap tables), so the
        volume and RO always see pinhole images."""
        from profusion_live.calib.undistort import undistort_frame

        frame = undistort_frame(frame)
        boot = self.bootstrap
        if boot is not None:  # starts the reverse pass of the first seconds / re-integrates a finished one
            boot.before(frame, live=deadline is not None)
        first_pose = self.first_pose
        if not self._started:
            if _in_range_ratio(frame, self.vcfg.depth_min, self.vcfg.depth_max) < 0.05:
                self._no_depth_run += 1
                d = frame.depth[frame.depth > 0]
                med = f"{float(np.median(d)):.3g} m" if d.size else "no nonzero depth at all"
                self.no_depth_error = DatasetError(
                    f"none of the first {self._no_depth_run} frames has usable depth within "
                    f"{self.vcfg.depth_min}-{self.vcfg.depth_max} m (median depth: {med}); "
                    f"is the depth scale right? (--depth-scale sets raw units per metre)")
                if self._no_depth_run >= GATE_PROBE_FRAMES:
                    raise self.no_depth_error
                log.warning("frame %d: no usable depth before the first fused frame; skipped", frame.index)
                return None
            self._started = True
        res = self.tracker.process(frame, first_pose, deadline)
        self.results.append(res)
        if boot is not None:
            boot.keep(frame, res)
        return res

    def close(self) -> None:
        """Finish the online revision of the first seconds (``tracking.bootstrap_revise``: revise a stream that ended
        inside the window, apply a running revision; abandon it when ``interrupted``) and stop the tracker's keyframe
        worker thread (pending feature extractions finish first). The reconstruction stays usable: a later keyframe
        starts the worker again."""
        if self.bootstrap is not None:
            self.bootstrap.finish(self.interrupted)
        kf = getattr(self.tracker, "keyframes", None)
        if kf is not None and hasattr(kf, "close"):  # the reference tracker keeps no keyframes
            kf.close()

    def run(self, frames: Iterable[RGBDFrame], total: int | None = None, progress: bool = True,
            on_result: Callable[[TrackResult], None] | None = None) -> None:
        from tqdm import tqdm

        from profusion_live.util import progress_enabled

        bar = tqdm(total=total, unit="frame", disable=not progress_enabled(progress), dynamic_ncols=True, leave=True)
        t_start = time.perf_counter()
        t_prev = t_start
        it = iter(frames)
        try:
            while True:
                try:
                    frame = next(it)
                except StopIteration:
                    break
                t_loaded = time.perf_counter()
                self.load_ms.append((t_loaded - t_prev) * 1e3)
                res = self.step(frame)
                t_done = time.perf_counter()
                self.frame_ms.append((t_done - t_loaded) * 1e3)
                t_prev = t_done
                bar.update(1)
                if res is not None:
                    if on_result is not None:
                        on_result(res)
                    el = t_done - t_start
                    bar.set_postfix_str(f"{len(self.frame_ms) / max(el, 1e-9):.1f} fps, {res.state}", refresh=False)
        except KeyboardInterrupt:
            self.interrupted = True
            log.warning("interrupted: writing the outputs of the %d frames processed so far", len(self.results))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
            bar.close()
            self.close()
            self.wall_s = time.perf_counter() - t_start

    # ------------------------------------------------------------------ outputs
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        t = np.array([r.timestamp for r in self.results], dtype=np.float64)
        p = np.array([r.pose for r in self.results], dtype=np.float64).reshape(-1, 4, 4)
        return t, p

    def report(self, groundtruth=None, skipped: list | None = None, source: str = "") -> dict[str, Any]:
        res = self.results
        states: list[str] = [r.state for r in res]  # TrackState is a str enum
        stage: dict[str, list[float]] = {"load": self.load_ms}
        for r in res:
            for k, v in r.ms.items():
                stage.setdefault(k, []).append(v)
        stage["frame"] = self.frame_ms
        n = len(self.frame_ms)
        lookups = sum(r.ro.lookups for r in res if r.ro is not None)
        ro_s = sum(r.ms.get("ro", 0.0) for r in res) / 1e3
        rep: dict[str, Any] = {
            "source": source,
            "frames": len(res),
            "frames_read": n,
            "tracked": states.count("tracked"),
            "failed": states.count("failed"),
            "gated": states.count("gated"),
            "unfused_frames": [r.index for r in res if not r.fused],
            "skipped_unreadable": [{"index": i, "reason": why} for i, why in (skipped or [])],
            "start_modes_won": {m: sum(1 for r in res if r.start_mode == m) for m in {r.start_mode for r in res} if m},
            "poor": states.count("poor"),
            "lost": states.count("lost"),
            "relocalising": states.count("relocalising"),
            "quality_counts": {q: sum(1 for r in res if getattr(r, "quality", "GOOD") == q) for q in ("GOOD", "POOR", "LOST")},
            "fused_while_lost": sum(1 for r in res if r.fused and getattr(r, "quality", "GOOD") == "LOST"),
            "relocalised_frames": [r.index for r in res if getattr(r, "relocalised", False)],
            "stage_ms": {k: _stats(v) for k, v in stage.items()},
            "wall_s": round(self.wall_s, 3),
            "setup_s": round(self.setup_s, 3),
            "fps": round(n / self.wall_s, 2) if self.wall_s > 0 else 0.0,
            "ro_lookups_per_s": round(lookups / ro_s) if ro_s > 0 else 0,
            "ro_lookups_per_frame": round(lookups / max(1, sum(r.ro is not None for r in res))),
            "ro_iterations_mean": round(float(np.mean([r.ro.iterations for r in res if r.ro is not None] or [0])), 2),
            "kernel_backend": ops.backend() if self.volume.device.type == "cpu" else f"CUDA ({self.volume.device})",
            "device": str(self.volume.device),
            "interrupted": self.interrupted,
            "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
        }
        if self.tracker is not None:
            pol = self.tracker.counters.as_dict()
            pol["regressor_ms"] = round(pol["regressor_ms"], 1)
            pol["regressor_frames"] = sum(1 for r in res if getattr(r, "regressor_used", False))
            pol["keyframes"] = len(self.tracker.keyframes)
            rep["tracking_policy"] = pol
        if self.bootstrap is not None:
            rep["bootstrap"] = self.bootstrap.report()
        if self.volume is not None:
            vol = self.volume
            rep["volume"] = {"dims": list(vol.dims), "voxel_size": vol.voxel_size, "trunc": vol.trunc,
                             "storage": "sparse" if vol.sparse else "dense",
                             "memory_mb": round(vol.memory_bytes / 2**20, 1),
                             "bricks_touched": int(vol.touched.sum()), "bricks_allocated": vol.n_allocated}
        if groundtruth is not None and len(res) >= 3:
            from profusion_live.eval.trajectory import ate, rpe
            gt_t, gt_p = groundtruth
            t, p = self.trajectory()
            try:
                a = ate(t, p, gt_t, gt_p)
                rp = rpe(t, p, gt_t, gt_p)
                # Orientation RMSE after a rotation fitted to the orientations: well defined even when
                # the camera barely translates (there the position-based SE(3) fit leaves the rotation free).
                rep["ate"] = {"rmse_cm": round(a.rmse_m * 100, 3), "rot_rmse_deg": round(a.rot_rmse_rotalign_deg, 3),
                              "rot_rmse_se3align_deg": round(a.rot_rmse_deg, 3), "n_matched": a.n_matched}
                rep["rpe"] = {"trans_median_cm": round(rp.trans_median_cm, 3),
                              "trans_max_cm": round(rp.trans_max_cm, 3),
                              "rot_median_deg": round(rp.rot_median_deg, 3), "rot_max_deg": round(rp.rot_max_deg, 3)}
            except Exception as e:  # noqa: BLE001 - evaluation must never lose the reconstruction
                log.warning("ATE could not be computed: %s", e)
                rep["ate"] = {"error": str(e)}
            # Clock offset between depth and ground truth: the best shift within +-50 ms beside offset 0.
            from profusion_live.eval.trajectory import TrajectoryError, time_offset_scan
            try:
                b = time_offset_scan(t, p, gt_t, gt_p)["best"]
                rep["ate_best_offset"] = {"offset_ms": b["offset_ms"], "rmse_cm": round(b["rmse_cm"], 3),
                                          "rot_rmse_deg": round(b["rot_rmse_deg"], 3),
                                          "rpe_rot_median_deg": round(b["rpe_rot_median_deg"], 3)}
            except TrajectoryError as e:
                log.info("no time-offset scan: %s", e)
            except Exception as e:  # noqa: BLE001 - evaluation must never lose the reconstruction
                log.warning("time-offset scan failed: %s", e)
        return rep


def write_outputs(rec: Reconstruction, out_dir: Path, report: dict[str, Any], *, mesh: bool = True,
                  save_volume: bool = False) -> dict[str, Path]:
    """Write trajectory, mesh, config and report (each atomically) into ``out_dir``."""
    from profusion_live.eval.trajectory import write_tum
    from profusion_live.fusion.mesh import write_ply

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"trajectory": out_dir / "trajectory.txt", "config": out_dir / "config.yaml",
             "report": out_dir / "report.json"}
    t, p = rec.trajectory()
    write_tum(paths["trajectory"], t, p)
    cfg = rec.cfg.to_dict()
    cfg["volume"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in rec.vcfg.__dict__.items()}
    _atomic_write_text(paths["config"], yaml.safe_dump(cfg, sort_keys=False))
    if mesh and rec.volume is not None:
        t0 = time.perf_counter()
        m = rec.volume.extract_mesh()
        paths["mesh"] = out_dir / "mesh.ply"
        write_ply(paths["mesh"], m)
        report["mesh"] = {"vertices": len(m.vertices), "faces": len(m.faces),
                          "extract_ms": round((time.perf_counter() - t0) * 1e3, 1)}
    if save_volume and rec.volume is not None:
        paths["volume"] = out_dir / "volume.npz"
        rec.volume.save(paths["volume"])
    _atomic_write_text(paths["report"], json.dumps(report, indent=2))
    return paths


def reconstruct_dataset(ds, out_dir: str | Path | OutputSet, cfg: Config, *, progress: bool = True,
                        save_volume: bool = False, mesh: bool = True, first_pose: np.ndarray | None = None,
                        extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Reconstruct any frame source with the dataset interface and write the outputs.

    ``ds`` needs: ``name``, ``layout``, ``len()``, ``iter_frames(prefetch=)``, ``groundtruth()``
    (None or (timestamps, poses)) and ``skipped`` (list of (index, reason)) — folder datasets
    (:func:`profusion_live.datasets.open_dataset`) and recordings alike.
    ``out_dir``: a folder (locked and staged here, before any frame is read) or an open
    :class:`OutputSet` of the caller (committed here).
    """
    if not isinstance(out_dir, OutputSet):
        with OutputSet(out_dir) as outs:
            return reconstruct_dataset(ds, outs, cfg, progress=progress, save_volume=save_volume, mesh=mesh,
                                       first_pose=first_pose, extra=extra)
    from profusion_live.fusion.volume import volume_memory_bytes

    outs = out_dir
    rec = Reconstruction(cfg, ds.layout, first_pose=first_pose)
    v = rec.vcfg
    assert v.dims is not None and v.voxel_size is not None, "resolve_volume fills dims and voxel_size"
    mem = (f"volume memory {volume_memory_bytes(v.dims) / 2**20:.0f} MiB" if v.storage == "dense" else
           f"sparse bricks{', growing' if v.grow else ''}, volume memory cap {rec.volume.max_memory / 2**30:.1f} GiB"
           f"{f', spilling to {v.spill}' if v.spill else ''}")
    log.info("%s: %d frames (%s), %dx%dx%d voxels at %.1f cm (%.1f x %.1f x %.1f m), %s, kernels: %s",
             ds.name, len(ds), ds.layout, *v.dims, v.voxel_size * 100, *(np.asarray(v.dims) * v.voxel_size),
             mem, ops.backend())
    global_pass_on = cfg.tracking.global_pass and cfg.tracking.method != "reference"
    if rec.bootstrap is not None and global_pass_on:
        rec.bootstrap.defer_fusion = True  # the global pass fuses the sequence again and reuses the revision
    rec.run(ds.iter_frames(prefetch=4), total=len(ds), progress=progress)
    if not rec.results:
        if rec.no_depth_error is not None:
            raise rec.no_depth_error
        raise DatasetError(f"no frame of {ds.name} could be processed ({len(ds.skipped)} unreadable)")
    gp = None
    if global_pass_on and not rec.interrupted:
        from profusion_live.pipeline.refuse import global_pass  # offline only: reverse pass, re-fusion

        try:
            gp = global_pass(rec, lambda: ds.iter_frames(prefetch=4))
        except KeyboardInterrupt:  # the first pass's trajectory is kept; the volume may be partly re-fused
            rec.interrupted = True
            gp = {"interrupted": True}
            log.warning("interrupted during the global pass: writing the first pass's trajectory (the mesh may be "
                        "incomplete)")
    with outs.finishing():
        gt = ds.groundtruth()
        report = rec.report(groundtruth=gt, skipped=ds.skipped, source=str(getattr(ds, "path", ds.name)))
        if gp is not None:
            report["global_pass"] = gp
        d = cfg.data
        report["dataset"] = {"name": ds.name, "layout": ds.layout, "frames_in_selection": len(ds),
                             "stride": d.stride, "drop": d.drop}
        if extra:
            report.update(extra)
        write_outputs(rec, outs.dir, report, mesh=mesh, save_volume=save_volume)
        outs.commit()
    if outs.interrupted:
        report["interrupted_while_writing"] = True
    return report


def reconstruct(path: str | Path, out_dir: str | Path | OutputSet, cfg: Config, *, progress: bool = True,
                save_volume: bool = False, mesh: bool = True) -> dict[str, Any]:
    """Reconstruct a dataset folder; returns the report (also written to ``out_dir/report.json``)."""
    from profusion_live.datasets import open_dataset

    d = cfg.data
    ds = open_dataset(path, stride=d.stride, drop=d.drop, seed=d.seed, max_frames=d.max_frames,
                      depth_scale=d.depth_scale, intrinsics=d.intrinsics, intrinsics_scale=d.intrinsics_scale)
    return reconstruct_dataset(ds, out_dir, cfg, progress=progress, save_volume=save_volume, mesh=mesh)
