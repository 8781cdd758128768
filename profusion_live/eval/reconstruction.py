"""Reconstruction quality against a reference surface (METHOD.md §6).

completeness(τ) = share of reference points within τ of the reconstruction;
accuracy = mean distance of reconstructed points to the reference. Both sides are point sets; sample
meshes first with :func:`sample_points` (area-uniform) so that dense and sparse regions weigh alike.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from profusion_live.errors import DatasetError

__all__ = ["reconstruction_metrics", "sample_points", "load_points"]


def _threshold_key(t: float) -> str:
    return f"{t * 100:g}cm"


def reconstruction_metrics(rec_points: np.ndarray, ref_points: np.ndarray,
                           thresholds: Sequence[float] = (0.05, 0.10)) -> dict[str, Any]:
    """Accuracy / completeness of ``rec_points`` [N,3] against ``ref_points`` [M,3] (metres).

    Returns a JSON-able dict: ``accuracy_mean_m`` / ``_cm``, ``accuracy_median_cm`` (rec → ref),
    ``completion_mean_cm`` (ref → rec), ``completeness`` {"5cm": share, ...}, ``precision``
    {"5cm": share of rec points within τ of the reference, ...} and the point counts.
    """
    rec = np.asarray(rec_points, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(ref_points, dtype=np.float64).reshape(-1, 3)
    rec = rec[np.all(np.isfinite(rec), axis=1)]
    ref = ref[np.all(np.isfinite(ref), axis=1)]
    if len(ref) == 0:
        raise ValueError("reference point set is empty")
    out: dict[str, Any] = {"n_rec": len(rec), "n_ref": len(ref),
                           "thresholds_m": [float(t) for t in thresholds]}
    if len(rec) == 0:
        out.update(accuracy_mean_m=float("nan"), accuracy_mean_cm=float("nan"), accuracy_median_cm=float("nan"),
                   completion_mean_cm=float("inf"),
                   completeness={_threshold_key(t): 0.0 for t in thresholds},
                   precision={_threshold_key(t): 0.0 for t in thresholds})
        return out
    d_rec_to_ref = np.asarray(cKDTree(ref).query(rec, k=1)[0])  # [N] distances (k=1 of an [N,3] query)
    d_ref_to_rec = np.asarray(cKDTree(rec).query(ref, k=1)[0])
    out.update(
        accuracy_mean_m=float(d_rec_to_ref.mean()),
        accuracy_mean_cm=float(d_rec_to_ref.mean() * 100),
        accuracy_median_cm=float(np.median(d_rec_to_ref) * 100),
        completion_mean_cm=float(d_ref_to_rec.mean() * 100),
        completeness={_threshold_key(t): float(np.mean(d_ref_to_rec <= t)) for t in thresholds},
        precision={_threshold_key(t): float(np.mean(d_rec_to_ref <= t)) for t in thresholds},
    )
    return out


def sample_points(mesh: Any, n_points: int = 200_000, seed: int = 0) -> np.ndarray:
    """Area-uniform samples [n,3] float64 of a triangle mesh.

    ``mesh``: anything with ``vertices`` [N,3] and ``faces`` [M,3] arrays (e.g. ``fusion.mesh.Mesh``),
    or an ``open3d.geometry.TriangleMesh``. A mesh without faces gives its vertices.
    Sampling is done in numpy (deterministic for a given seed); it matches Open3D's
    ``sample_points_uniformly`` in distribution.
    """
    if hasattr(mesh, "triangles") and not hasattr(mesh, "faces"):  # open3d legacy mesh
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.triangles, dtype=np.int64)
    else:
        V = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(F) == 0:
        return V.copy()
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        return V.copy()
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(F), size=int(n_points), p=area / total)
    r1 = np.sqrt(rng.random(int(n_points)))
    r2 = rng.random(int(n_points))
    w0 = 1.0 - r1
    w1 = r1 * (1.0 - r2)
    w2 = r1 * r2
    return w0[:, None] * a[fi] + w1[:, None] * b[fi] + w2[:, None] * c[fi]


def load_points(path: str | os.PathLike[str], n_points: int = 200_000, seed: int = 0) -> np.ndarray:
    """Points of a mesh or point-cloud file (PLY/OBJ/...) via Open3D; meshes are area-sampled."""
    from profusion_live.util import import_open3d

    o3d = import_open3d()

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"reference geometry {path} does not exist")
    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) > 0:
        return sample_points(m, n_points=n_points, seed=seed)
    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, dtype=np.float64)
    if len(pts) == 0:
        pts = np.asarray(m.vertices, dtype=np.float64)
    if len(pts) == 0:
        raise DatasetError(f"{path} holds no points or triangles")
    return pts


def visible_points(ref_points: np.ndarray, frames, poses, depth_max: float = 8.0, tol: float = 0.05,
                   cell: float = 0.02, step: int = 2) -> np.ndarray:
    """The reference points a camera could have seen: within ``tol`` of the union of the frames'
    depth maps back-projected with their (ground-truth) poses.

    Completeness is only meaningful against this part of a reference mesh (a handheld sequence
    never sees the whole room). ``frames`` yield RGBDFrame-like objects (``depth``, ``intrinsics``);
    ``poses`` are the matching 4x4 ``T_world_cam``; depth maps are subsampled by ``step`` and the
    union is kept on a ``cell`` grid (the rounding is added to the tolerance).
    """
    from scipy.spatial import cKDTree

    pts = []
    for f, T in zip(frames, poses):
        K = f.intrinsics
        d = f.depth[::step, ::step]
        v, u = np.nonzero((d > 0.1) & (d <= depth_max))
        z = d[v, u].astype(np.float64)
        x = (u * step - K.cx) / K.fx * z
        y = (v * step - K.cy) / K.fy * z
        pts.append(np.stack([x, y, z], 1) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3])
    if not pts:
        return np.zeros((0, 3))
    seen = np.unique(np.round(np.concatenate(pts) / cell).astype(np.int64), axis=0) * cell
    slack = tol + cell * np.sqrt(3) / 2
    dist, _ = cKDTree(seen).query(ref_points, k=1, distance_upper_bound=slack + cell)
    return np.asarray(ref_points)[dist <= slack]
