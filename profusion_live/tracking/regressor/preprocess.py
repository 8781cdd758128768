"""Network input of one RGB-D frame (METHOD §4): principal-point-centred crop, resize, 224 crop.

1. Crop centred on the principal point with half-sizes ``min(cx, W - cx)`` and ``min(cy, H - cy)``.
2. Resize so that both sides are >= 224 (the short side becomes 224): Lanczos for colour, nearest
   for depth; intrinsics scaled with the pixel-centre convention.
3. Centre-crop 224 x 224.
4. Colour to [-1, 1]; XYZ map of the cropped depth in the camera frame, metres, 0 where invalid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics, RGBDFrame

__all__ = ["Preprocessed", "crop_box", "preprocess", "preprocess_full", "xyz_map"]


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
    """``(x0, y0, x1, y1)`` (exclusive end) of the crop centred on the principal point."""
    w, h = int(intr.width), int(intr.height)
    hw = min(intr.cx, w - intr.cx)
    hh = min(intr.cy, h - intr.cy)
    x0, x1 = max(0, round(intr.cx - hw)), min(w, round(intr.cx + hw))
    y0, y1 = max(0, round(intr.cy - hh)), min(h, round(intr.cy + hh))
    if x1 - x0 < 2 or y1 - y0 < 2:
        x0, y0, x1, y1 = 0, 0, w, h  # principal point on the border: use the whole image
    return x0, y0, x1, y1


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
    s = size / min(cw, ch)
    nw, nh = max(size, round(cw * s)), max(size, round(ch * s))
    sx, sy = nw / cw, nh / ch
    ox, oy = (nw - size) // 2, (nh - size) // 2
    box = (ox, oy, ox + size, oy + size)

    d = Image.fromarray(np.ascontiguousarray(depth[y0:y1, x0:x1]), mode="F")
    d_out = np.asarray(d.resize((nw, nh), Image.Resampling.NEAREST).crop(box), dtype=np.float32).copy()
    if frame.color is not None:
        c = Image.fromarray(np.ascontiguousarray(frame.color[y0:y1, x0:x1]))
        col = np.asarray(c.resize((nw, nh), Image.Resampling.LANCZOS).crop(box), dtype=np.float32)
        img = torch.from_numpy(col / 127.5 - 1.0).permute(2, 0, 1).contiguous()
    else:  # no colour: a flat grey image (the geometry tokens still carry the depth)
        img = torch.zeros(3, size, size)
    new = Intrinsics(intr.fx * sx, intr.fy * sy,
                     (intr.cx - x0 + 0.5) * sx - 0.5 - ox, (intr.cy - y0 + 0.5) * sy - 0.5 - oy, size, size)
    xyz = torch.from_numpy(xyz_map(d_out, new))
    return Preprocessed(img=img.float(), xyz=xyz, depth=d_out, intrinsics=new)


def preprocess(frame: RGBDFrame, size: int = 224) -> tuple[torch.Tensor, torch.Tensor]:
    """``(img [3,S,S] in [-1,1], xyz [3,S,S] metres)`` of one frame."""
    p = preprocess_full(frame, size)
    return p.img, p.xyz
