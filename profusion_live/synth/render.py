"""Ray-cast rendering of a synthetic scene with Open3D's CPU ``RaycastingScene``.

One ray per pixel through the pixel centre ``(u, v)`` (integer coordinates, OpenCV convention),
direction ``R_world_cam @ ((u - cx) / fx, (v - cy) / fy, 1)``. Because the direction has unit
*z* in the camera frame, the ray parameter of the hit is the **z-depth** directly (not the
ray length). Colour = procedural albedo x (ambient + Lambert from the scene's ceiling lights).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from profusion_live.util import import_open3d

o3d = import_open3d()

from profusion_live.frame import Intrinsics
from profusion_live.synth.scene import Scene

AMBIENT = 0.38
_N_WORKERS = max(1, min(4, os.cpu_count() or 1))
_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_N_WORKERS, thread_name_prefix="synth-render")
    return _POOL

DIFFUSE = 0.75


def default_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """The synthetic camera: fx = fy = 525 at 640x480 (scaled with the width), centred principal point."""
    f = 525.0 * width / 640.0
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


@lru_cache(maxsize=8)
def _pixel_dirs(fx: float, fy: float, cx: float, cy: float, w: int, h: int) -> np.ndarray:
    """Camera-frame ray directions (HxWx3 float32) with z = 1."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    d = np.stack([(u - np.float32(cx)) / np.float32(fx), (v - np.float32(cy)) / np.float32(fy),
                  np.ones_like(u)], axis=-1)
    d.setflags(write=False)
    return d


def pixel_dirs(K: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions (HxWx3, z = 1) of every pixel centre."""
    return _pixel_dirs(float(K.fx), float(K.fy), float(K.cx), float(K.cy), int(K.width), int(K.height))


@dataclass
class RenderResult:
    """Everything one ray-cast gives: ``depth`` (HxW float32 z-depth, 0 = no hit), ``color``
    (HxWx3 uint8 RGB), ``normals`` (HxWx3 float32, camera frame, facing the camera, 0 = no hit),
    ``surface_id`` (HxW int32, -1 = no hit), ``cos_incidence`` (HxW float32, |cos| of the angle
    between the viewing ray and the surface normal, 0 = no hit)."""

    depth: np.ndarray
    color: np.ndarray
    normals: np.ndarray
    surface_id: np.ndarray
    cos_incidence: np.ndarray


def render_full(scene: Scene, T_world_cam: np.ndarray, intrinsics: Intrinsics | None = None,
                *, shading: bool = True, nthreads: int = 0) -> RenderResult:
    """Ray-cast ``scene`` from camera pose ``T_world_cam`` (4x4 camera-to-world)."""
    K = intrinsics or default_intrinsics()
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_cam must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3].astype(np.float32)
    dcam = pixel_dirs(K)
    H, W = dcam.shape[:2]
    dw = (dcam.reshape(-1, 3) @ R.T).astype(np.float32, copy=False)   # world ray directions (z_cam = 1)
    rays = np.empty((H, W, 6), dtype=np.float32)
    rays[..., :3] = T[:3, 3].astype(np.float32)
    rays[..., 3:] = dw.reshape(H, W, 3)
    ans = scene.raycaster().cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
    t_hit = ans["t_hit"].numpy().reshape(-1)
    prim = ans["primitive_ids"].numpy().reshape(-1)
    hit = np.isfinite(t_hit)
    all_hit = bool(hit.all())
    depth = t_hit if all_hit else np.where(hit, t_hit, np.float32(0.0))
    depth = depth.astype(np.float32, copy=False)
    prim = prim if all_hit else np.where(hit, prim, 0)
    sid = scene.triangle_surface[prim.astype(np.int64)]
    org = T[:3, 3].astype(np.float32)
    nw = ans["primitive_normals"].numpy().reshape(-1, 3)

    # albedo + shading in two row chunks on two threads (numpy releases the GIL)
    color = np.empty((H * W, 3), dtype=np.uint8)
    normals = np.empty((H * W, 3), dtype=np.float32)
    cos_img = np.empty(H * W, dtype=np.float32)

    def work(a: int, b: int) -> None:
        d, n = dw[a:b], nw[a:b]
        dn = np.einsum("ij,ij->i", n, d)
        flip = np.where(dn > 0, np.float32(-1.0), np.float32(1.0))
        n = n * flip[:, None]                                         # face the camera
        cos_img[a:b] = np.abs(dn) / np.sqrt(np.einsum("ij,ij->i", d, d))
        pts = d * depth[a:b, None]
        pts += org
        alb = scene.albedo_at(pts, sid[a:b])
        if shading:
            shade = np.full(b - a, AMBIENT, dtype=np.float32)
            lights = np.asarray(scene.lights, dtype=np.float32)
            own = scene.light_index(pts)                              # multi-room: each room its own light
            w_l = np.float32(DIFFUSE / (max(1, len(lights)) ** 0.5 if own is None else 1.0))
            for L in (lights if own is None else [lights[own]]):
                lv = L - pts
                d2 = np.einsum("ij,ij->i", lv, lv)
                lam = np.maximum(np.einsum("ij,ij->i", n, lv), np.float32(0.0))
                lam *= w_l / (np.sqrt(d2) * (np.float32(1.0) + d2 * np.float32(1.0 / 16.0)))
                shade += lam
            np.minimum(shade, np.float32(1.4), out=shade)
            alb *= shade[:, None]
        alb *= np.float32(255.0)
        alb += np.float32(0.5)
        np.clip(alb, 0, 255, out=alb)
        color[a:b] = alb.astype(np.uint8)
        normals[a:b] = n @ R                                          # world -> camera (R^T n)

    n_px = H * W
    chunks = [(i * n_px // _N_WORKERS, (i + 1) * n_px // _N_WORKERS) for i in range(_N_WORKERS)]
    if n_px < 20000 or _N_WORKERS == 1:
        work(0, n_px)
    else:
        list(_pool().map(lambda ab: work(*ab), chunks))
    if not all_hit:
        miss = ~hit
        color[miss] = 0
        normals[miss] = 0.0
        cos_img[miss] = 0.0
        sid = np.where(hit, sid, -1)
    return RenderResult(depth.reshape(H, W), color.reshape(H, W, 3), normals.reshape(H, W, 3),
                        sid.astype(np.int32).reshape(H, W), cos_img.reshape(H, W))


def render(scene: Scene, T_world_cam: np.ndarray, intrinsics: Intrinsics | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(depth, color, normals)``: z-depth in metres (HxW float32, 0 = no hit), RGB (HxWx3 uint8),
    camera-frame unit normals facing the camera (HxWx3 float32). 640x480, fx = fy = 525 by default."""
    r = render_full(scene, T_world_cam, intrinsics)
    return r.depth, r.color, r.normals
