"""Ablation of the start pose on real pairs: start only / RO only (zero start) / start + RO.

For each pair (i, i + gap) of a real sequence the model is the TSDF of frame i at its ground-truth
pose; we report the relative pose error (translation cm, rotation deg: median / min / max) of
  * ``features``      the feature pose alone (ORB + depth + RANSAC, no RO),
  * ``ro_zero``       RO started from the previous pose (ROSEFusion),
  * ``features+ro``   RO started from the feature pose,
  * ``mix+ro``        RO scoring zero + feature starts in one sweep (the tracker's 'mix'),
and the ms of each step. Usage:
  python benchmarks/bench_initialisers.py ../shared/data/tum_fr1_rpy_first40 --gap 3 [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from profusion_live.config import TrackingConfig
from profusion_live.datasets import open_dataset
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, rotation_angle
from profusion_live.tracking.initialisers import extract_features, feature_relative_pose
from profusion_live.tracking.ro import RandomizedOptimizer, prepare_points


def _err(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    E = inv_se3(T_gt) @ T_est
    return float(np.linalg.norm(E[:3, 3]) * 100), float(np.degrees(rotation_angle(E[:3, :3])))


def _summary(v: list[tuple[float, float]]) -> dict:
    a = np.asarray(v)
    return {"trans_cm": {"median": round(float(np.median(a[:, 0])), 3), "min": round(float(a[:, 0].min()), 3),
                         "max": round(float(a[:, 0].max()), 3)},
            "rot_deg": {"median": round(float(np.median(a[:, 1])), 3), "min": round(float(a[:, 1].min()), 3),
                        "max": round(float(a[:, 1].max()), 3)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path")
    ap.add_argument("--gap", type=int, default=3, help="frame gap of each pair")
    ap.add_argument("--step", type=int, default=2, help="first frames of consecutive pairs are this far apart")
    ap.add_argument("--max-pairs", type=int, default=15)
    ap.add_argument("--json")
    a = ap.parse_args()
    frames = list(open_dataset(a.path))
    cfg = TrackingConfig()
    errs: dict[str, list] = {"features": [], "ro_zero": [], "features+ro": [], "mix+ro": []}
    ms: dict[str, list] = {"extract": [], "match_ransac": [], "ro": []}
    motion = []
    for i in range(0, len(frames) - a.gap, a.step)[: a.max_pairs]:
        f0, f1 = frames[i], frames[i + a.gap]
        P0 = np.eye(4)
        T_gt = inv_se3(f0.T_world_cam_gt) @ f1.T_world_cam_gt
        motion.append(_err(np.eye(4), T_gt))
        vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), P0, trunc=0.04, depth_max=4.0)
        vol.integrate(f0.depth, f0.color, f0.intrinsics, P0)
        ro = RandomizedOptimizer(vol, cfg)
        t0 = time.perf_counter()
        F0, F1 = extract_features(f0), extract_features(f1)
        t1 = time.perf_counter()
        rp = feature_relative_pose(F0, F1)
        t2 = time.perf_counter()
        ms["extract"].append((t1 - t0) * 1e3 / 2)
        ms["match_ransac"].append((t2 - t1) * 1e3)
        T_f = rp.T if rp.ok else np.eye(4)
        fp = prepare_points(f1.depth, f1.intrinsics)
        errs["features"].append(_err(T_f, T_gt))
        t3 = time.perf_counter()
        errs["ro_zero"].append(_err(ro.optimize(fp, [P0], P0, f0.intrinsics).pose, T_gt))
        ms["ro"].append((time.perf_counter() - t3) * 1e3)
        errs["features+ro"].append(_err(ro.optimize(fp, [P0 @ T_f], P0, f0.intrinsics).pose, T_gt))
        errs["mix+ro"].append(_err(ro.optimize(fp, [P0, P0 @ T_f], P0, f0.intrinsics).pose, T_gt))
    out = {"sequence": a.path, "gap": a.gap, "pairs": len(motion), "gt_motion": _summary(motion),
           **{k: _summary(v) for k, v in errs.items()},
           "ms_median": {k: round(float(np.median(v)), 2) for k, v in ms.items()}}
    print(json.dumps(out, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
