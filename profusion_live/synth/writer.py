"""Synthetic sequences: in memory (``SyntheticSequence``) and written as TUM RGB-D folders.

Folder layout written by ``generate_sequence`` (readable by any TUM RGB-D reader)::

    rgb/<t>.png          uint8 RGB colour (PNG, stored as usual BGR by OpenCV)
    depth/<t>.png        uint16 depth * 5000 (0 = invalid; depth >= 13.107 m is stored as 0)
    rgb.txt, depth.txt   "t rgb/<t>.png" lines after the usual 3-line '#' header
    groundtruth.txt      "t tx ty tz qx qy qz qw", T_world_cam (camera-to-world), every frame
                         index 0..n_frames-1 (dropped frames included: GT runs at the full rate)
    calibration.txt      "fx fy cx cy" (ETH3D style)
    reference_mesh.ply   the scene mesh (world frame, metres), vertex colours from the texture
    synth.json           every parameter, the scene summary and the motion statistics

with ``t = i / fps`` written with 6 decimals. The folder is built under ``<out_dir>.tmp-<hex>`` and
renamed into place at the end, so a crash never leaves a partial folder under the final name.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from profusion_live.util import import_open3d

o3d = import_open3d()

from profusion_live.errors import DatasetError
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.geometry.se3 import pose_to_tum
from profusion_live.synth.render import default_intrinsics, render_full
from profusion_live.synth.scene import Scene, make_scene
from profusion_live.synth.sensor import SENSORS, NoisyParams, apply_sensor
from profusion_live.synth.trajectory import MOTIONS, drop_frames, make_trajectory, motion_stats

DEPTH_SCALE = 5000.0
FORMAT_VERSION = 1


def timestamp_str(i: int, fps: float) -> str:
    """TUM timestamp of frame ``i``: ``i / fps`` with 6 decimals."""
    return f"{i / fps:.6f}"


def depth_to_png16(depth: np.ndarray, scale: float = DEPTH_SCALE) -> np.ndarray:
    """uint16 depth image (``round(depth * scale)``, 0 where invalid or out of range)."""
    d = np.asarray(depth, dtype=np.float64)
    q = np.round(np.where(np.isfinite(d) & (d > 0), d, 0.0) * scale)
    q[(q > 65535) | (q < 0)] = 0
    return q.astype(np.uint16)


class SyntheticSequence:
    """A rendered sequence, frame by frame, without touching the disk.

    Iterating yields ``RGBDFrame`` objects (depth float32 metres, colour RGB, GT pose, timestamp
    ``i / fps``) for the kept frame indices ``kept`` (all of them unless ``drop_rate`` > 0).
    """

    def __init__(self, *, scene_seed: int = 0, room_size: tuple[float, float, float] | None = (4.0, 5.0, 2.7),
                 motion: str = "fast", n_frames: int = 60, fps: float = 30.0, sensor: str = "raw",
                 width: int = 640, height: int = 480, intrinsics: Intrinsics | None = None, seed: int = 0,
                 drop_rate: float = 0.0, scene: Scene | None = None,
                 noisy_params: NoisyParams | None = None) -> None:
        if motion not in MOTIONS:
            raise ValueError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}")
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.scene_seed, self.room_size, self.motion = int(scene_seed), room_size, motion
        self.n_frames, self.fps, self.sensor, self.seed = int(n_frames), float(fps), sensor, int(seed)
        self.drop_rate = float(drop_rate)
        self.intrinsics = intrinsics or default_intrinsics(width, height)
        self.noisy_params = noisy_params or NoisyParams()
        self.scene = scene if scene is not None else make_scene(self.scene_seed, room_size)
        self.poses = make_trajectory(motion, self.scene, self.n_frames, self.fps, self.seed)
        self.kept = drop_frames(self.n_frames, self.drop_rate, self.seed + 104729)

    def __len__(self) -> int:
        return len(self.kept)

    def timestamp(self, i: int) -> float:
        return float(timestamp_str(i, self.fps))

    def render_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(depth, color)`` of frame index ``i`` through the sensor model."""
        T = self.poses[i]
        r = render_full(self.scene, T, self.intrinsics)
        if self.sensor == "raw":
            return r.depth, r.color
        if self.n_frames > 1:
            j, dt = (i - 1, -1.0 / self.fps) if i > 0 else (i + 1, 1.0 / self.fps)
            Tn = self.poses[j]
        else:
            Tn, dt = None, 1.0 / self.fps
        return apply_sensor(self.sensor, r.depth, r.color, r.cos_incidence, intrinsics=self.intrinsics,
                            T_world_cam=T, T_world_neighbor=Tn, neighbor_dt=dt, seed=self.seed,
                            frame_index=i, params=self.noisy_params)

    def frame(self, i: int) -> RGBDFrame:
        depth, color = self.render_frame(i)
        return RGBDFrame(index=int(i), timestamp=self.timestamp(i), depth=depth, color=color,
                         intrinsics=self.intrinsics, T_world_cam_gt=self.poses[i].copy(),
                         meta={"source": "synth", "motion": self.motion, "sensor": self.sensor})

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in self.kept:
            yield self.frame(int(i))

    def params(self) -> dict:
        K = self.intrinsics
        return {
            "scene_seed": self.scene_seed, "room_size": list(self.scene.size), "motion": self.motion,
            "n_frames": self.n_frames, "fps": self.fps, "sensor": self.sensor, "seed": self.seed,
            "drop_rate": self.drop_rate,
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height},
            "noisy_params": asdict(self.noisy_params) if self.sensor == "noisy" else None,
        }


def _layout_json(scene: Scene) -> dict | None:
    """The floor plan of a multi-room scene (walls, doors, walk order), None for a single room."""
    L = scene.layout
    if L is None:
        return None
    return {"rooms": [L.nx, L.ny], "x_walls": list(L.x_walls), "y_walls": list(L.y_walls), "wall": L.wall,
            "order": list(L.order),
            "doors": [{"centre": list(d.centre), "axis": d.axis, "width": d.width, "height": d.height,
                       "rooms": list(d.rooms)} for d in L.doors]}


def _write_list(path: Path, title: str, rows: list[tuple[str, str]]) -> None:
    with open(path, "w") as f:
        f.write(f"# {title}\n# synthetic sequence generated by profusion_live.synth\n# timestamp filename\n")
        f.writelines(f"{t} {name}\n" for t, name in rows)


def _imwrite(path: Path, img: np.ndarray) -> None:
    from profusion_live.util import write_image

    try:
        write_image(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    except OSError as e:
        raise DatasetError(f"could not write {path}: {e}") from None


def generate_sequence(out_dir: str | os.PathLike, *, scene_seed: int = 0,
                      room_size: tuple[float, float, float] | None = (4.0, 5.0, 2.7), motion: str = "fast",
                      n_frames: int = 60, fps: float = 30.0, sensor: str = "raw", width: int = 640,
                      height: int = 480, intrinsics: Intrinsics | None = None, seed: int = 0,
                      drop_rate: float = 0.0, write_reference_mesh: bool = True,
                      progress: Callable[[int, int], None] | None = None, overwrite: bool = False,
                      imu: bool = False, imu_per_frame: int = 8, scene: Scene | None = None) -> dict:
    """Render a synthetic sequence and write it as a TUM RGB-D folder at ``out_dir``.

    ``motion``: smooth | fast | shake | fast_rotation; ``sensor``: raw | noisy; ``drop_rate``:
    share of frames dropped at random (their timestamps are missing from rgb.txt / depth.txt,
    groundtruth.txt keeps every frame). ``progress(k, n)`` is called after each written frame.
    An existing ``out_dir`` raises ``DatasetError`` unless ``overwrite``. ``imu``: also write ``imu.txt``
    (gyro + accel, ``imu_per_frame`` samples per frame interval, see :mod:`profusion_live.synth.imu`).
    ``scene``: render this scene instead of ``make_scene(scene_seed, room_size)`` (e.g. a multi-room
    :func:`profusion_live.synth.rooms.make_rooms` scene, walked with ``motion='walk'``).
    Returns a summary: paths, counts, motion statistics, timings.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} exists; pass overwrite=True to replace it")
    seq = SyntheticSequence(scene_seed=scene_seed, room_size=room_size, motion=motion, n_frames=n_frames,
                            fps=fps, sensor=sensor, width=width, height=height, intrinsics=intrinsics,
                            seed=seed, drop_rate=drop_rate, scene=scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f"{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        (tmp / "rgb").mkdir(parents=True)
        (tmp / "depth").mkdir()
        rows: list[tuple[str, str]] = []
        t_render = 0.0
        for k, i in enumerate(seq.kept):
            i = int(i)
            t0 = time.perf_counter()
            depth, color = seq.render_frame(i)
            t_render += time.perf_counter() - t0
            ts = timestamp_str(i, seq.fps)
            _imwrite(tmp / "rgb" / f"{ts}.png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
            _imwrite(tmp / "depth" / f"{ts}.png", depth_to_png16(depth))
            rows.append((ts, f"{ts}.png"))
            if progress is not None:
                progress(k + 1, len(seq.kept))
        _write_list(tmp / "rgb.txt", "color images", [(t, "rgb/" + n) for t, n in rows])
        _write_list(tmp / "depth.txt", "depth maps", [(t, "depth/" + n) for t, n in rows])
        with open(tmp / "groundtruth.txt", "w") as f:
            f.write("# ground truth trajectory (T_world_cam, camera-to-world)\n"
                    "# synthetic sequence generated by profusion_live.synth\n"
                    "# timestamp tx ty tz qx qy qz qw\n")
            for i, T in enumerate(seq.poses):
                f.write(timestamp_str(i, seq.fps) + " " + " ".join(f"{v:.9f}" for v in pose_to_tum(T)) + "\n")
        K = seq.intrinsics
        with open(tmp / "calibration.txt", "w") as f:
            f.write(f"{K.fx:.6f} {K.fy:.6f} {K.cx:.6f} {K.cy:.6f}\n")
        if write_reference_mesh and not o3d.io.write_triangle_mesh(
                str(tmp / "reference_mesh.ply"), seq.scene.legacy_mesh(), write_ascii=False):
            raise DatasetError(f"could not write {tmp / 'reference_mesh.ply'}")
        stats_all = motion_stats(seq.poses, seq.fps)
        lo, hi = seq.scene.free_box
        meta = {
            "format_version": FORMAT_VERSION,
            "generator": "profusion_live.synth.generate_sequence",
            "params": seq.params() | {"width": K.width, "height": K.height,
                                      "write_reference_mesh": bool(write_reference_mesh)},
            "depth_scale": DEPTH_SCALE,
            "conventions": "T_world_cam camera-to-world, OpenCV camera axes (x right, y down, z forward), "
                           "world z up, room spans [0,w]x[0,d]x[0,h] metres; depth = z-depth",
            "depth_noise": "sigma(z) = 0.0012 + 0.0019 * (z - 0.4)^2 m" if sensor == "noisy" else None,
            "scene": {"seed": seq.scene.seed, "size": list(seq.scene.size), "n_triangles": seq.scene.n_triangles,
                      "n_surfaces": len(seq.scene.surfaces), "free_box": [lo.tolist(), hi.tolist()],
                      "clearance": seq.scene.clearance, "layout": _layout_json(seq.scene)},
            "n_frames": seq.n_frames, "n_written": len(seq.kept),
            "kept_indices": seq.kept.tolist(),
            "dropped_indices": sorted(set(range(seq.n_frames)) - set(seq.kept.tolist())),
            "motion_stats": stats_all,
            "motion_stats_kept": motion_stats(seq.poses[seq.kept], seq.fps) if len(seq.kept) else None,
        }
        if imu:
            from profusion_live.synth.imu import R_CAM_IMU, imu_samples, write_imu_txt

            noise: dict[str, Any] = {"gyro_noise": 0.003, "gyro_bias": 0.002, "accel_noise": 0.02}
            write_imu_txt(tmp / "imu.txt", *imu_samples(seq.poses, seq.fps, imu_per_frame, seed=seq.seed, **noise))
            meta["imu"] = {"file": "imu.txt", "rate_hz": seq.fps * imu_per_frame, "axes": "imu",
                           "units": "t_ns, gyro rad/s, accel m/s^2", "R_cam_imu": R_CAM_IMU.tolist(), **noise}
        with open(tmp / "synth.json", "w") as f:
            json.dump(meta, f, indent=2)
        # move into place (atomic rename of the whole folder)
        if out.exists():
            old = out.parent / f"{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    elapsed = time.perf_counter() - t_start
    return {
        "out_dir": str(out),
        "rgb_txt": str(out / "rgb.txt"), "depth_txt": str(out / "depth.txt"),
        "groundtruth": str(out / "groundtruth.txt"), "calibration": str(out / "calibration.txt"),
        "reference_mesh": str(out / "reference_mesh.ply") if write_reference_mesh else None,
        "synth_json": str(out / "synth.json"),
        "n_frames": seq.n_frames, "n_written": len(seq.kept),
        "motion_stats": stats_all,
        "elapsed_s": elapsed, "render_s": t_render,
        "intrinsics": seq.params()["intrinsics"],
    }
