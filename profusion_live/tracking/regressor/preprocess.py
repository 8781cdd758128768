"""Network input of one RGB-D frame (METHOD §4), with the method's arithmetic step by step.

1. Round the principal point to integers (half to even, as numpy does); crop ``[c - m, c + m)`` per axis
   with ``m = min(c, size - c)`` (:func:`crop_box`).
2. Resize the crop to ``floor(size * (max(224 / W, 224 / H) + 1e-8))`` per axis — floor, not round —
   (:func:`resize_size`): Lanczos for colour, OpenCV-style nearest for depth.
3. Intrinsics: ``fx``, ``fy`` and ``c + 0.5`` scaled by that one (isotropic) factor, minus half the floor
   margin (``size * s - floor(size * s)``), minus 0.5 (:func:`resized_intrinsics`).
4. Centre-crop 224 x 224 at ``round(margin / 2)`` (half to even), ``margin = size' - 224``
   (:func:`centre_offset`); the principal point moves by that offset.
5. Depth resampled with OpenCV's nearest rule ``src = floor(dst * W / W')`` (:func:`resize_depth_nearest`),
   not PIL's pixel-centre rule.

Colour goes to [-1, 1]; the XYZ map of the cropped depth is in the camera frame, metres, 0 where invalid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics, RGBDFrame

__all__ = ["Preprocessed", "centre_offset", "crop_box", "preprocess", "preprocess_full", "resize_depth_nearest",
           "resize_size", "resized_intrinsics", "xyz_map"]


@dataclass(frozen=True)
class Preprocessed:
    """Network input of one frame plus what produced it."""

    img: torch.Tensor
    """[3, S, S] float32 in [-1, 1]."""
    xyz: torch.Tensor
    """[3, S, S] float32 camera-frame points in metres, 0 where depth is invalid."""
    depth: np.ndarray
    """[S, S] float32 metres after crop/resize (nearest)."""
    intrinsics: Intrinsics
    """Intrinsics of the S x S crop."""


def crop_box(intr: Intrinsics) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` (exclusive end) of the crop centred on the rounded principal point (step 1)."""
    w, h = int(intr.width), int(intr.height)
    cx, cy = int(np.round(intr.cx)), int(np.round(intr.cy))
    mx, my = min(cx, w - cx), min(cy, h - cy)
    if mx < 1 or my < 1:
        return 0, 0, w, h  # principal point on (or outside) the border: use the whole image
    return cx - mx, cy - my, cx + mx, cy + my


def resize_size(w: int, h: int, size: int = 224) -> tuple[float, int, int]:
    """``(scale, w', h')``: the one scale factor and the floored output size (step 2)."""
    s = max(size / w, size / h) + 1e-8
    return s, math.floor(w * s), math.floor(h * s)


def resized_intrinsics(fx: float, fy: float, cx: float, cy: float, w: int, h: int, s: float) -> tuple[float, ...]:
    """``(fx, fy, cx, cy)`` after resizing a ``w`` x ``h`` image by ``s`` to the floored size (step 3)."""
    mx, my = w * s - math.floor(w * s), h * s - math.floor(h * s)
    return fx * s, fy * s, (cx + 0.5) * s - 0.5 * mx - 0.5, (cy + 0.5) * s - 0.5 * my - 0.5


def centre_offset(n: int, size: int = 224) -> int:
    """Start of the centred ``size`` crop of an ``n``-pixel side: ``round((n - size) / 2)``, half to even (step 4)."""
    return int(np.round((n - size) / 2))


def resize_depth_nearest(depth: np.ndarray, w: int, h: int) -> np.ndarray:
    """Nearest resampling with OpenCV's rule ``src = floor(dst * W / W')`` per axis (step 5)."""
    H, W = depth.shape
    xs = np.minimum((np.arange(w) * (W / w)).astype(np.int64), W - 1)
    ys = np.minimum((np.arange(h) * (H / h)).astype(np.int64), H - 1)
    return np.ascontiguousarray(depth[ys[:, None], xs[None, :]], dtype=np.float32)


def xyz_map(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """[3, H, W] float32 camera-frame points of a depth map (0 where depth is invalid)."""
    h, w = depth.shape
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(intr.cx)) / np.float32(intr.fx) * z
    y = (v - np.float32(intr.cy)) / np.float32(intr.fy) * z
    return np.stack([x, y, z], axis=0)


def preprocess_full(frame: RGBDFrame, size: int = 224) -> Preprocessed:
    """Crop / resize / normalise one frame; see the module docstring."""
    intr = frame.intrinsics
    depth = np.asarray(frame.depth, dtype=np.float32)
    h, w = depth.shape
    if (w, h) != (int(intr.width), int(intr.height)):
        raise CalibrationError(f"depth is {w}x{h} but intrinsics are for {intr.width}x{intr.height}")
    x0, y0, x1, y1 = crop_box(intr)
    cw, ch = x1 - x0, y1 - y0
    sc, nw, nh = resize_size(cw, ch, size)
    ox, oy = centre_offset(nw, size), centre_offset(nh, size)
    box = (ox, oy, ox + size, oy + size)

    d_res = resize_depth_nearest(depth[y0:y1, x0:x1], nw, nh)
    d_out = d_res[oy:oy + size, ox:ox + size].copy()
    if frame.color is not None:
        c = Image.fromarray(np.ascontiguousarray(frame.color[y0:y1, x0:x1]))
        col = np.asarray(c.resize((nw, nh), Image.Resampling.LANCZOS).crop(box), dtype=np.float32)
        img = torch.from_numpy(col / 127.5 - 1.0).permute(2, 0, 1).contiguous()
    else:  # no colour: a flat grey image (the geometry tokens still carry the depth)
        img = torch.zeros(3, size, size)
    fx, fy, pcx, pcy = resized_intrinsics(intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, cw, ch, sc)
    new = Intrinsics(fx, fy, pcx - ox, pcy - oy, size, size)
    xyz = torch.from_numpy(xyz_map(d_out, new))
    return Preprocessed(img=img.float(), xyz=xyz, depth=d_out, intrinsics=new)


def preprocess(frame: RGBDFrame, size: int = 224) -> tuple[torch.Tensor, torch.Tensor]:
    """``(img [3,S,S] in [-1,1], xyz [3,S,S] metres)`` of one frame."""
    p = preprocess_full(frame, size)
    return p.img, p.xyz
