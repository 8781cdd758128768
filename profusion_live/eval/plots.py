"""Headless figures: top-down trajectory plots (matplotlib Agg) and mesh renderings (Open3D ray casting, CPU)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_trajectory_topdown", "render_mesh_png", "default_view"]

_AXES = "xyz"


def _positions(poses: np.ndarray) -> np.ndarray:
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim == 3:
        return P[:, :3, 3]
    return P.reshape(-1, 3)


def plot_trajectory_topdown(path_png: str | os.PathLike[str], est_poses: np.ndarray,
                            gt_poses: np.ndarray | None = None, title: str = "",
                            alignment: np.ndarray | None = None, dpi: int = 120) -> Path:
    """Top-down plot of an estimate (optionally with ground truth) written to ``path_png``.

    ``est_poses`` / ``gt_poses``: [N,4,4] poses or [N,3] positions. ``alignment``: 4x4 (e.g.
    ``AteResult.alignment``) applied to the estimate so that it lies in the ground-truth frame.
    The plotted plane is spanned by the two axes of largest extent of the ground truth (else of the
    estimate) — x-z for an OpenCV-style world whose camera moves on the floor plane.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    est = _positions(est_poses)
    if alignment is not None:
        A = np.asarray(alignment, dtype=np.float64)
        est = est @ A[:3, :3].T + A[:3, 3]
    gt = _positions(gt_poses) if gt_poses is not None else None
    ref = gt if gt is not None and len(gt) > 1 else est
    ext = ref.max(0) - ref.min(0) if len(ref) else np.ones(3)
    a0, a1 = sorted(np.argsort(-ext, kind="stable")[:2])

    fig = Figure(figsize=(6.4, 5.6), dpi=dpi)
    ax = fig.add_subplot(111)
    if gt is not None and len(gt):
        ax.plot(gt[:, a0], gt[:, a1], "-", color="0.35", lw=1.6, label="ground truth")
        ax.plot(gt[0, a0], gt[0, a1], "o", color="0.35", ms=7, mfc="none", mew=1.6, label="gt start")
    if len(est):
        lab = "estimate (aligned)" if alignment is not None else "estimate"
        ax.plot(est[:, a0], est[:, a1], "-", color="tab:red", lw=1.2, label=lab)
        ax.plot(est[0, a0], est[0, a1], "^", color="tab:red", ms=7, label="est start")
        ax.plot(est[-1, a0], est[-1, a1], "s", color="tab:red", ms=5, label="est end")
    ax.set_xlabel(f"{_AXES[a0]} [m]")
    ax.set_ylabel(f"{_AXES[a1]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


def _K_from(intrinsics: Any, width: int, height: int) -> np.ndarray:
    if intrinsics is None:
        f = 0.5 * width / np.tan(np.radians(55.0) / 2)  # 55 deg horizontal field of view
        return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])
    if hasattr(intrinsics, "K"):
        return np.asarray(intrinsics.K, dtype=np.float64)
    arr = np.asarray(intrinsics, dtype=np.float64)
    if arr.shape == (3, 3):
        return arr
    if arr.shape == (4,):
        fx, fy, cx, cy = arr
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    raise ValueError(f"intrinsics must be an Intrinsics, a 3x3 K or (fx, fy, cx, cy), got shape {arr.shape}")


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``T_world_cam`` (OpenCV axes: x right, y down, z forward) of a camera at ``eye`` looking at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)  # camera y points down (-up); x = y cross z
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def default_view(vertices: np.ndarray, K: np.ndarray, width: int, height: int,
                 up: tuple[float, float, float] = (0.0, -1.0, 0.0),
                 direction: tuple[float, float, float] | None = None) -> np.ndarray:
    """A ``T_world_cam`` looking at the mesh's bounding-box centre from the front and above.

    By default assumes an OpenCV-style world (the first camera's frame: y down, z forward): the viewer
    stands on the -z side (where the first camera was), raised along -y, slightly to the left, so that
    the whole bounding sphere fits in the image. ``up`` and ``direction`` (centre -> eye) set another
    view, e.g. ``up=(0, 0, 1), direction=(-0.3, -0.8, 1.2)`` for a z-up world seen from above.
    """
    V = np.asarray(vertices, dtype=np.float64)
    lo, hi = V.min(0), V.max(0)
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    d = np.array([-0.35, -0.55, -1.0] if direction is None else direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    # tight, centred framing with the viewing direction fixed: eye = c - D*z + a*x + b*y, chosen so that
    # every vertex projects inside 92% of the image and the projected extent is centred
    T = _look_at(c + r * d, c, up=np.asarray(up, dtype=np.float64))
    R = T[:3, :3]
    q = (V[:: max(1, len(V) // 20000)] - c) @ R  # coordinates along the camera axes, relative to c
    a = b = 0.0
    D = r
    for _ in range(6):
        qx, qy = q[:, 0] - a, q[:, 1] - b
        need = np.maximum(np.abs(qx) * K[0, 0] / (0.46 * width), np.abs(qy) * K[1, 1] / (0.46 * height)) - q[:, 2]
        D = max(float(need.max()), float(np.max(-q[:, 2])) + 0.05 * r, 0.1 * r)
        z = q[:, 2] + D
        u, v = qx / z, qy / z
        zm = float(np.median(z))
        a += 0.5 * (u.max() + u.min()) * zm
        b += 0.5 * (v.max() + v.min()) * zm
    T[:3, 3] = c - D * R[:, 2] + a * R[:, 0] + b * R[:, 1]
    return T


def render_mesh_png(path_png: str | os.PathLike[str], vertices: np.ndarray, faces: np.ndarray,
                    colors: np.ndarray | None, width: int = 800, height: int = 600,
                    T_world_cam: np.ndarray | None = None, intrinsics: Any = None,
                    supersample: int = 2, background: tuple[int, int, int] = (255, 255, 255),
                    up: tuple[float, float, float] = (0.0, -1.0, 0.0),
                    direction: tuple[float, float, float] | None = None) -> Path:
    """Render a vertex-colored triangle mesh to a PNG on the CPU (no display needed).

    Rays from a pinhole camera (``T_world_cam`` OpenCV axes, ``intrinsics`` an ``Intrinsics``, a 3x3 K
    or (fx, fy, cx, cy) for a ``width`` x ``height`` image; default: :func:`default_view`) are cast
    with ``open3d.t.geometry.RaycastingScene``; hit colors are the vertex colors interpolated with
    the hit's barycentric coordinates, shaded with a two-sided Lambert headlight. ``supersample``
    renders at k-times the resolution and box-filters down (anti-aliasing).
    """
    import cv2

    from profusion_live.util import import_open3d

    o3d = import_open3d()

    V = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    F = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
    C = (np.full((len(V), 3), 180, np.uint8) if colors is None else np.asarray(colors).reshape(-1, 3))
    C = C.astype(np.float32) / (255.0 if C.dtype == np.uint8 else 1.0)
    K = _K_from(intrinsics, width, height)
    bg = np.asarray(background, np.float32)[::-1]  # BGR
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)

    if len(F) == 0 or len(V) == 0:
        img = np.broadcast_to(bg, (height, width, 3)).astype(np.uint8)
    else:
        T = default_view(V, K, width, height, up, direction) if T_world_cam is None else np.asarray(T_world_cam, np.float64)
        s = max(1, int(supersample))
        W, H = width * s, height * s
        Ks = K.copy()
        Ks[0, 0] *= s
        Ks[1, 1] *= s
        Ks[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        Ks[1, 2] = (K[1, 2] + 0.5) * s - 0.5
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        d_cam = np.stack([(u - Ks[0, 2]) / Ks[0, 0], (v - Ks[1, 2]) / Ks[1, 1], np.ones_like(u)], -1)
        d_w = d_cam.reshape(-1, 3) @ T[:3, :3].T
        d_w /= np.linalg.norm(d_w, axis=1, keepdims=True)
        rays = np.empty((len(d_w), 6), np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = d_w

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        pid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        uv = ans["primitive_uvs"].numpy()[hit].astype(np.float32)
        nrm = ans["primitive_normals"].numpy()[hit].astype(np.float32)
        tri = F[pid].astype(np.int64)
        # Open3D/Embree barycentrics: p = (1-u-v) a + u b + v c
        w0 = (1.0 - uv[:, 0] - uv[:, 1])[:, None]
        col = w0 * C[tri[:, 0]] + uv[:, :1] * C[tri[:, 1]] + uv[:, 1:2] * C[tri[:, 2]]
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        # headlight slightly above-left of the viewer, two-sided (back faces of open meshes stay visible)
        light = -(d_w[hit] + 0.25 * T[:3, 1] - 0.15 * T[:3, 0]).astype(np.float32)
        light /= np.linalg.norm(light, axis=1, keepdims=True)
        lam = np.abs(np.sum(nrm * light, axis=1))
        shade = (0.30 + 0.70 * lam)[:, None]
        img_f: np.ndarray = np.empty((H * W, 3), np.float32)
        img_f[:] = bg / 255.0
        img_f[hit] = np.clip(col * shade, 0.0, 1.0)[:, ::-1]  # RGB -> BGR
        img_f = img_f.reshape(H, W, 3)
        if s > 1:
            img_f = cv2.resize(img_f, (width, height), interpolation=cv2.INTER_AREA)
        img = np.clip(np.rint(img_f * 255.0), 0, 255).astype(np.uint8)

    tmp = path.with_name(path.name + ".tmp.png")
    from profusion_live.util import write_image

    write_image(tmp, img)
    os.replace(tmp, path)
    return path
