"""Board views rendered with known intrinsics, distortion and pose: the ground truth of the calibration tests
and of the README pictures.

The printed page (board + white margin) is a textured plane z = 0 in the board frame (x along the columns,
y along the rows, metres). Each output pixel is mapped through the *inverse* lens model (distorted pixel ->
ideal ray) onto the plane and the texture is sampled there (``cv2.remap``), i.e. the distortion is applied
by remap. Rendering is supersampled (``ss`` x ``ss``) and area-averaged so that corners have sub-pixel
positions, as in a real camera. Depth renders give the plane's z-depth per pixel (pinhole, in metres).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from profusion_live.calib.board import BoardSpec, board_image
from profusion_live.frame import Intrinsics

__all__ = [
    "BoardTexture",
    "board_poses",
    "look_at_board",
    "render_board_depth",
    "render_board_view",
    "undistort_normalized",
]


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: tuple[float, ...], iters: int = 40
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Ideal normalised coordinates from distorted ones (OpenCV plumb_bob / rational model, fixed point)."""
    d = list(dist) + [0.0] * (8 - len(dist))
    k1, k2, p1, p2, k3, k4, k5, k6 = d[:8]
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        rad = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / rad, (yd - dy) / rad
    return x, y


@dataclass
class BoardTexture:
    """The page texture: ``image`` (uint8) at ``px_per_mm``; board square corner (0, 0) at pixel ``origin_px``."""

    image: np.ndarray
    px_per_mm: float
    origin_px: float

    @staticmethod
    def of(spec: BoardSpec, px_per_mm: float = 8.0, margin_squares: float = 1.0) -> BoardTexture:
        margin = margin_squares * spec.square_mm
        img = board_image(spec, px_per_mm, margin_mm=margin)
        return BoardTexture(img, px_per_mm, round(margin * px_per_mm))


def _rays(intr: Intrinsics, ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Ideal normalised coordinates of the supersample centres (cached per camera)."""
    return _rays_cached(float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width),
                        int(intr.height), tuple(float(x) for x in intr.dist), int(ss))


@lru_cache(maxsize=8)
def _rays_cached(fx: float, fy: float, cx: float, cy: float, W: int, H: int, dist: tuple[float, ...], ss: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    u = (np.arange(W * ss, dtype=np.float64) + 0.5) / ss - 0.5
    v = (np.arange(H * ss, dtype=np.float64) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    if dist and any(dist):
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        n = cv2.undistortPoints(pts, K, np.asarray(dist, np.float64), criteria=crit).reshape(H * ss, W * ss, 2)
        x, y = n[..., 0].copy(), n[..., 1].copy()
    else:
        x, y = (uu - cx) / fx, (vv - cy) / fy
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def _plane_hits(intr: Intrinsics, T_cam_board: np.ndarray, ss: int):
    x, y = _rays(intr, ss)
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    n = R[:, 2]                       # board normal in the camera frame
    denom = n[0] * x + n[1] * y + n[2]
    s = (n @ t) / np.where(np.abs(denom) < 1e-12, 1e-12, denom)   # z of the hit (ray has unit z)
    X = np.stack([x * s - t[0], y * s - t[1], s - t[2]], axis=-1) @ R  # board frame (R^T (p - t))
    return X, s


def render_board_view(spec: BoardSpec, intr: Intrinsics, T_cam_board: np.ndarray, *, texture: BoardTexture | None = None,
                      ss: int = 3, background: int = 90, noise: float = 1.5, seed: int = 0,
                      brightness: float = 0.9) -> np.ndarray:
    """Grey uint8 image (H x W) of the board seen by a camera ``intr`` (with its distortion) at ``T_cam_board``."""
    import cv2

    tex = texture or BoardTexture.of(spec)
    X, s = _plane_hits(intr, np.asarray(T_cam_board, dtype=np.float64), ss)
    mx = (X[..., 0] * 1000.0 * tex.px_per_mm + tex.origin_px - 0.5).astype(np.float32)
    my = (X[..., 1] * 1000.0 * tex.px_per_mm + tex.origin_px - 0.5).astype(np.float32)
    mx[s <= 0] = -1e6
    # Pre-blur the texture to the footprint of one supersample (no aliasing of the fine texture).
    ts = float(np.median(s[s > 0])) if np.any(s > 0) else 1.0
    fp = tex.px_per_mm * 1000.0 * ts / (intr.fx * ss)  # texture pixels per supersample
    t_img = tex.image
    if fp > 1.5:
        t_img = cv2.GaussianBlur(t_img, (0, 0), 0.45 * fp)
    hi = cv2.remap(t_img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=-1.0)
    rng = np.random.default_rng(seed)
    bg = background + 25 * rng.standard_normal((max(2, intr.height // 16), max(2, intr.width // 16)))
    bg_hi = cv2.resize(bg.astype(np.float32), (hi.shape[1], hi.shape[0]), interpolation=cv2.INTER_CUBIC)
    hi = np.where(hi < 0, bg_hi, 20.0 + hi * (brightness * 215.0 / 255.0))
    W, H = int(intr.width), int(intr.height)
    img = cv2.resize(hi, (W, H), interpolation=cv2.INTER_AREA) if ss > 1 else hi
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render_board_depth(intr: Intrinsics, T_cam_board: np.ndarray, extent_m: tuple[float, float, float, float]
                       ) -> np.ndarray:
    """z-depth (float32 metres) of the board plane on the pixel grid of ``intr`` (with its distortion, if any)
    where the plane lies within ``extent_m`` = (x0, y0, x1, y1) in the board frame; 0 elsewhere."""
    X, s = _plane_hits(intr, np.asarray(T_cam_board, dtype=np.float64), 1)
    x0, y0, x1, y1 = extent_m
    ok = (s > 0) & (X[..., 0] >= x0) & (X[..., 0] <= x1) & (X[..., 1] >= y0) & (X[..., 1] <= y1)
    return np.where(ok, s, 0.0).astype(np.float32)


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_at_board(spec: BoardSpec, distance: float, tilt_x_deg: float, tilt_y_deg: float, roll_deg: float = 0.0,
                  offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``T_cam_board``: the board centre at ``distance`` in front of the camera, shifted by ``offset`` (metres in
    the image plane), the board tilted about its x / y axes and rolled about the optical axis."""
    w, h = (v / 1000.0 for v in spec.size_mm)
    R = _rot("z", math.radians(roll_deg)) @ _rot("x", math.radians(tilt_x_deg)) @ _rot("y", math.radians(tilt_y_deg))
    c_board = np.array([w / 2, h / 2, 0.0])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([offset[0], offset[1], distance]) - R @ c_board
    return T


def board_poses(spec: BoardSpec, intr: Intrinsics, n: int, *, seed: int = 0, distance: tuple[float, float] = (0.35, 0.7),
                max_tilt_deg: float = 40.0) -> list[np.ndarray]:
    """``n`` varied board poses that keep the board mostly inside the image (seeded)."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    w_m, h_m = (v / 1000.0 for v in spec.size_mm)
    while len(out) < n:
        d = rng.uniform(*distance)
        tx, ty = rng.uniform(-max_tilt_deg, max_tilt_deg, 2)
        roll = rng.uniform(-25, 25)
        # keep the centre so that the board fits: half the free field of view
        fov_x, fov_y = intr.width / intr.fx * d, intr.height / intr.fy * d
        ox = rng.uniform(-1, 1) * max(0.0, (fov_x - w_m * 0.8) / 2)
        oy = rng.uniform(-1, 1) * max(0.0, (fov_y - h_m * 0.8) / 2)
        T = look_at_board(spec, d, tx, ty, roll, (ox, oy))
        corners = np.array([[0, 0, 0], [w_m, 0, 0], [0, h_m, 0], [w_m, h_m, 0]])
        pc = corners @ T[:3, :3].T + T[:3, 3]
        if np.any(pc[:, 2] < 0.1):
            continue
        u = intr.fx * pc[:, 0] / pc[:, 2] + intr.cx
        v = intr.fy * pc[:, 1] / pc[:, 2] + intr.cy
        inside = (u > -0.1 * intr.width) & (u < 1.1 * intr.width) & (v > -0.1 * intr.height) & (v < 1.1 * intr.height)
        if inside.sum() >= 3:
            out.append(T)
    return out
