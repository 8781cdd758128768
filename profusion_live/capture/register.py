"""Software depth-to-colour registration: depth re-projected onto the colour camera's pixel grid.

Used when a device delivers depth and colour unregistered but knows its calibration (both pinholes
and ``T_color_depth``): then colour stays in the frame and depth moves to the colour grid. Nearest
pixel, nearest surface wins; no hole filling (a pixel no depth sample lands on stays 0 = invalid).
"""
from __future__ import annotations

import numpy as np

from profusion_live.frame import Intrinsics


def register_depth_to_color(depth_m: np.ndarray, K_depth: Intrinsics, K_color: Intrinsics,
                            T_color_depth: np.ndarray) -> np.ndarray:
    """``depth_m`` (HxW float32 metres, 0 invalid) as seen by the colour camera (Hc x Wc, metres)."""
    h, w = depth_m.shape
    if (K_depth.width, K_depth.height) != (w, h):
        K_depth = K_depth.scaled(w / K_depth.width)
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    pts = np.stack([(u - K_depth.cx) / K_depth.fx * z, (v - K_depth.cy) / K_depth.fy * z, z])
    T = np.asarray(T_color_depth, dtype=np.float64)
    pc = T[:3, :3] @ pts + T[:3, 3:4]
    zc = pc[2]
    ok = zc > 1e-6
    uc = np.rint(K_color.fx * pc[0, ok] / zc[ok] + K_color.cx).astype(np.int64)
    vc = np.rint(K_color.fy * pc[1, ok] / zc[ok] + K_color.cy).astype(np.int64)
    zc = zc[ok]
    inside = (uc >= 0) & (uc < K_color.width) & (vc >= 0) & (vc < K_color.height)
    uc, vc, zc = uc[inside], vc[inside], zc[inside]
    order = np.argsort(-zc, kind="stable")  # far first: the nearest sample is written last and wins
    out = np.zeros((K_color.height, K_color.width), np.float32)
    out[vc[order], uc[order]] = zc[order].astype(np.float32)
    return out
