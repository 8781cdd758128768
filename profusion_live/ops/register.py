"""Software depth -> colour registration: ``torch.ops.profusion.register_depth`` (``kernels/register/``) with the
numpy oracle :func:`profusion_live.ops._reference.register_depth` as fallback.

Inputs are pinhole images: undistort a depth image whose sensor has lens distortion first
(:func:`profusion_live.calib.undistort.Undistorter.depth`); the output lies on the colour camera's pinhole grid.
"""
from __future__ import annotations

import numpy as np
import torch

from profusion_live.frame import Intrinsics
from profusion_live.ops import _reference, has_kernel

__all__ = ["register_depth"]


def register_depth(depth: np.ndarray, depth_intr: Intrinsics, T_color_depth: np.ndarray, color_intr: Intrinsics,
                   *, max_rel_jump: float = 0.05, max_extent: int = 64, use_kernel: bool | None = None
                   ) -> np.ndarray:
    """``depth`` (HdxWd float32 metres, 0 = invalid) seen by the colour camera: [Hc, Wc] float32 metres.

    z-buffered forward projection of the depth samples as a triangle mesh (surfaces between samples are
    filled, exact for planes; triangles spanning a relative depth jump above ``max_rel_jump`` are not drawn,
    so disocclusions stay 0); isolated samples are splatted to the nearest pixel. ``T_color_depth``: 4x4,
    colour-from-depth, metres. ``use_kernel``: None = the C++ kernel where built, False = the numpy oracle.
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    if d.ndim != 2 or d.shape != (depth_intr.height, depth_intr.width):
        raise ValueError(f"depth must be {depth_intr.height}x{depth_intr.width} (the depth intrinsics), got "
                         f"{d.shape}")
    T = np.asarray(T_color_depth, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_color_depth must be a finite 4x4 matrix, got {T.shape}")
    di = (depth_intr.fx, depth_intr.fy, depth_intr.cx, depth_intr.cy)
    ci = (color_intr.fx, color_intr.fy, color_intr.cx, color_intr.cy)
    size = (int(color_intr.width), int(color_intr.height))
    if use_kernel is None:
        use_kernel = has_kernel("register_depth")
    if not use_kernel:
        return _reference.register_depth(d, di, T, ci, size, max_rel_jump, max_extent)
    out = torch.ops.profusion.register_depth(torch.from_numpy(d), torch.tensor(di, dtype=torch.float32),
                                             torch.from_numpy(T.astype(np.float32)),
                                             torch.tensor(ci, dtype=torch.float32), size[0], size[1],
                                             float(max_rel_jump), int(max_extent))
    return out.numpy()
