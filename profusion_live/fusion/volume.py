"""Dense 8^3-bricked TSDF volume (KinectFusion / Curless-Levoy), METHOD.md §2.

Storage (see ``kernels/``): float16 tsdf in [-1, 1] (1 = unobserved or free), uint8 weight capped
at ``max_weight``, uint8 RGB; brick ``b = (bx*nby + by)*nbz + bz``, voxel ``b*512 + (lx*8+ly)*8+lz``.
Only bricks touched by a frame's depth band are integrated (block-sparse, same result near the
surface as the all-voxel reference).
"""
from __future__ import annotations

import io
import logging
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from profusion_live import ops
from profusion_live.errors import ConfigError, ProfusionError
from profusion_live.frame import Intrinsics
from profusion_live.geometry import inv_se3
from profusion_live.ops.device import Uploader

log = logging.getLogger(__name__)

BYTES_PER_VOXEL = 2 + 1 + 3  # f16 tsdf + u8 weight + u8 rgb


def volume_memory_bytes(dims: tuple[int, int, int]) -> int:
    return int(np.prod(dims)) * BYTES_PER_VOXEL


WEIGHTINGS = ("none", "depth", "depth_angle")
WEIGHT_REF_DEPTH = 1.0
"""Depth (metres) up to which a pixel has full weight under the depth weighting (beyond: (z_ref / z)^2)."""
MIN_PIXEL_WEIGHT = 0.05


def fusion_weights(depth: np.ndarray, intr: Intrinsics, mode: str) -> np.ndarray | None:
    """Per-pixel fusion weights in (0, 1] (float32 HxW), or None for ``mode='none'`` (every pixel 1).

    ``depth``: min(1, (z_ref / z)^2), as the depth noise of structured-light / ToF sensors grows ~ z^2 (its
    variance ~ z^4; weights ~ 1/sigma would be 1/z^2). ``depth_angle``: times the cosine between the viewing ray
    and the surface normal (from central depth differences), which falls at grazing angles where depth is least
    reliable. Weights are floored at ``MIN_PIXEL_WEIGHT`` so that no observation is dropped outright.
    """
    if mode == "none":
        return None
    if mode not in WEIGHTINGS:
        raise ConfigError(f"volume.weighting must be one of {WEIGHTINGS}, got {mode!r}")
    z = np.asarray(depth, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.minimum(1.0, (np.float32(WEIGHT_REF_DEPTH) / z) ** 2)
    w = np.where(z > 0, w, 0).astype(np.float32)
    if mode == "depth_angle":
        H, W = z.shape
        u = (np.arange(W, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
        v = (np.arange(H, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
        X, Y = u[None, :] * z, v[:, None] * z
        P = np.stack([X, Y, z], -1)
        du = np.zeros_like(P)
        dv = np.zeros_like(P)
        du[:, 1:-1] = P[:, 2:] - P[:, :-2]
        dv[1:-1] = P[2:] - P[:-2]
        n = np.cross(du, dv)
        nn = np.linalg.norm(n, axis=-1)
        rn = np.linalg.norm(P, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = np.abs((n * P).sum(-1)) / (nn * rn)
        ok = (nn > 0) & np.isfinite(cos)
        ok[:, [0, -1]] = False
        ok[[0, -1], :] = False
        nb = np.zeros_like(ok)
        nb[1:-1, 1:-1] = (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0) & (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0)
        w = np.where(ok & nb, w * np.clip(cos, 0.0, 1.0), w).astype(np.float32)
    return np.where(z > 0, np.maximum(w, np.float32(MIN_PIXEL_WEIGHT)), 0).astype(np.float32)


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux), else physical memory, else a large number."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 62


def _gpu_free_bytes(device: torch.device) -> int:
    free, _total = torch.cuda.mem_get_info(device)
    return int(free)


class TSDFVolume:
    """A dense bricked TSDF grid placed in the world by ``origin`` (corner of voxel 0,0,0)."""

    def __init__(self, dims: tuple[int, int, int], voxel_size: float, origin: np.ndarray, trunc: float,
                 max_weight: int = 40, depth_max: float = 8.0, mark_stride: int = 2,
                 device: str | torch.device = "cpu",
                 weighting: str = "none") -> None:
        dims = tuple(int(d) for d in dims)
        if len(dims) != 3 or any(d <= 0 or d % 8 for d in dims):
            raise ConfigError(f"volume dims must be positive multiples of 8, got {dims}")
        self.device = torch.device(device)
        """Where the volume lives; RO and fusion run there (``ops`` dispatch on the tensors' device)."""
        need = volume_memory_bytes(dims)
        avail = available_memory_bytes() if self.device.type == "cpu" else _gpu_free_bytes(self.device)
        if need > 0.8 * avail:
            raise ConfigError(
                f"the configured volume {dims[0]}x{dims[1]}x{dims[2]} voxels needs {need / 2**30:.2f} GiB "
                f"but only {avail / 2**30:.2f} GiB are available; use a larger --voxel-size or smaller --dims")
        if not (0 < max_weight <= 255):
            raise ConfigError(f"max_weight must be in 1..255, got {max_weight}")
        if weighting not in WEIGHTINGS:
            raise ConfigError(f"volume.weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        self.weighting = weighting
        # Per-pixel weights are stored in units of 1/weight_units (the cap max_weight * units must fit uint8).
        self.weight_units = 1 if weighting == "none" else max(1, min(8, 255 // int(max_weight)))
        self.dims = dims
        self.voxel_size = float(voxel_size)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.trunc = float(trunc)
        self.max_weight = int(max_weight)
        self.depth_max = float(depth_max)
        self.mark_stride = int(mark_stride)
        self.brick_dims = (dims[0] // 8, dims[1] // 8, dims[2] // 8)
        self.n_bricks = int(np.prod(self.brick_dims))
        nvox = self.n_bricks * 512
        dev = self.device
        self.tsdf = torch.empty(nvox + 16, dtype=torch.float16, device=dev)
        ops.advise_hugepage(self.tsdf)  # RO lookups are random within bricks: huge pages cut TLB misses
        self.tsdf.fill_(1.0)
        self.weight = torch.zeros(nvox, dtype=torch.uint8, device=dev)
        self.rgb = torch.zeros(nvox, 3, dtype=torch.uint8, device=dev)
        self.geom = ops.volume_geom(self.origin, self.voxel_size, dev)
        self.upload = Uploader(dev)
        """Pinned host-to-device copies of the frames (plain ``torch.from_numpy`` on the CPU)."""
        self.touched = np.zeros(self.n_bricks, dtype=bool)
        self.frames_integrated = 0
        self.carve_free_space = False
        """Free-space carving on every :meth:`integrate` (``volume.carve_free_space``)."""

    # ------------------------------------------------------------------ placement
    @classmethod
    def around_camera(cls, dims: tuple[int, int, int], voxel_size: float, first_cam: tuple[float, float, float],
                      T_world_cam0: np.ndarray, **kw) -> "TSDFVolume":
        """Place the grid so that the first camera sits at ``first_cam`` (fractions of the extent)."""
        extent = np.asarray(dims, dtype=np.float64) * voxel_size
        cam = np.asarray(T_world_cam0)[:3, 3]
        origin = cam - np.asarray(first_cam, dtype=np.float64) * extent
        return cls(dims, voxel_size, origin, **kw)

    @property
    def memory_bytes(self) -> int:
        return volume_memory_bytes(self.dims)

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.dims) * self.voxel_size

    # ------------------------------------------------------------------ fusion
    def integrate(self, depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                  T_world_cam: np.ndarray, *, depth_max: float | None = None, carve: bool | None = None) -> int:
        """Fuse one frame (depth in metres) at pose ``T_world_cam``; returns the number of bricks updated.

        ``depth_max`` (default the volume's) caps the depth fused (``inf``: every depth > 0); ``carve`` (default
        ``carve_free_space``) also updates the voxels between the camera and the surface (free-space carving).
        """
        up = self.upload
        d = up("depth", np.asarray(depth, dtype=np.float32))
        c = up("color", np.asarray(color, dtype=np.uint8)) if color is not None else torch.empty(0, dtype=torch.uint8)
        intr_t = torch.tensor(intr.as_tuple(), dtype=torch.float32, device=self.device)
        cw = up("cam_world", inv_se3(T_world_cam).astype(np.float32))
        dmax = self.depth_max if depth_max is None else float(depth_max)
        carve = self.carve_free_space if carve is None else bool(carve)
        if self.weighting == "none":
            touched = ops.integrate(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                    self.trunc, self.max_weight, dmax, self.mark_stride,
                                    self.mark_stride if carve else 0)
        else:  # weighted fusion: CPU volumes (integrate_ex has no CUDA body yet)
            if carve:
                raise ConfigError("volume.carve_free_space needs volume.weighting: none (weighted fusion does not "
                                  "carve yet)")
            pw = torch.from_numpy(fusion_weights(depth, intr, self.weighting))
            touched = ops.integrate_ex(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                       self.trunc, self.max_weight, dmax, self.mark_stride, pw,
                                       self.weight_units)
        idx = touched.cpu().numpy()
        self.touched[idx] = True
        self.frames_integrated += 1
        return int(idx.size)

    def deintegrate(self, depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                    T_world_cam: np.ndarray) -> int:
        """Subtract a frame fused earlier by :meth:`integrate` with the same depth, colour and pose (BundleFusion's
        de-integration: re-fuse it at a corrected pose with :meth:`integrate`). Voxels whose weight falls to 0 are
        unobserved again. Exact up to float16 rounding while no voxel weight hit ``max_weight`` in between.
        Returns the number of bricks visited."""
        d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
        c = (torch.from_numpy(np.ascontiguousarray(color, dtype=np.uint8)) if color is not None
             else torch.empty(0, dtype=torch.uint8))
        intr_t = torch.tensor(intr.as_tuple(), dtype=torch.float32)
        cw = torch.from_numpy(inv_se3(T_world_cam).astype(np.float32))
        w = fusion_weights(depth, intr, self.weighting)
        pw = None if w is None else torch.from_numpy(w)
        touched = ops.integrate_ex(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                   self.trunc, self.max_weight, self.depth_max, self.mark_stride, pw,
                                   self.weight_units, deintegrate=True)
        self.frames_integrated -= 1
        return int(touched.numel())

    # ------------------------------------------------------------------ dense views
    def _brick_bbox(self) -> tuple[np.ndarray, np.ndarray] | None:
        ids = np.flatnonzero(self.touched)
        if ids.size == 0:
            return None
        nbx, nby, nbz = self.brick_dims
        bx, rem = np.divmod(ids, nby * nbz)
        by, bz = np.divmod(rem, nbz)
        lo = np.array([bx.min(), by.min(), bz.min()])
        hi = np.array([bx.max(), by.max(), bz.max()]) + 1
        return lo, hi

    def dense_crop(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Dense (tsdf float32, weight, rgb, origin) over the bounding box of touched bricks."""
        bb = self._brick_bbox()
        if bb is None:
            return None
        lo, hi = bb
        nbx, nby, nbz = self.brick_dims
        nvox = self.n_bricks * 512
        t = self.tsdf[:nvox].view(nbx, nby, nbz, 8, 8, 8)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        w = self.weight.view(nbx, nby, nbz, 8, 8, 8)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        c = self.rgb.view(nbx, nby, nbz, 8, 8, 8, 3)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        sx, sy, sz = (hi - lo) * 8
        t, w, c = t.cpu(), w.cpu(), c.cpu()  # mesh extraction runs on the CPU: copy the touched bricks' box
        t = t.permute(0, 3, 1, 4, 2, 5).reshape(sx, sy, sz).float().numpy()
        w = w.permute(0, 3, 1, 4, 2, 5).reshape(sx, sy, sz).numpy()
        c = c.permute(0, 3, 1, 4, 2, 5, 6).reshape(sx, sy, sz, 3).numpy()
        origin = self.origin + lo * 8 * self.voxel_size
        return t, w, c, origin

    def extract_mesh(self):
        """Marching cubes over observed voxels (see ``fusion.mesh``)."""
        from profusion_live.fusion.mesh import Mesh, extract_mesh
        crop = self.dense_crop()
        if crop is None:
            return Mesh.empty()
        t, w, c, origin = crop
        return extract_mesh(t, w, c, origin, self.voxel_size)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Save the touched bricks (compressed npz), written atomically."""
        path = Path(path)
        ids = np.flatnonzero(self.touched)
        nvox = self.n_bricks * 512
        sel = torch.from_numpy(ids).to(self.device)
        t = self.tsdf[:nvox].view(self.n_bricks, 512)[sel].cpu().numpy()
        w = self.weight.view(self.n_bricks, 512)[sel].cpu().numpy()
        c = self.rgb.view(self.n_bricks, 512, 3)[sel].cpu().numpy()
        buf = io.BytesIO()
        np.savez_compressed(buf, format="profusion-tsdf-v1", dims=np.array(self.dims), voxel_size=self.voxel_size,
                            origin=self.origin, trunc=self.trunc, max_weight=self.max_weight,
                            depth_max=self.depth_max, bricks=ids, tsdf=t, weight=w, rgb=c)
        from profusion_live.util import atomic_write

        atomic_write(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> "TSDFVolume":
        path = Path(path)
        if not path.is_file():
            raise ProfusionError(f"volume file not found: {path}")
        try:
            z = np.load(path, allow_pickle=False)
            if str(z["format"]) != "profusion-tsdf-v1":
                raise ValueError("not a profusion volume")
            vol = cls(tuple(int(x) for x in z["dims"]), float(z["voxel_size"]), z["origin"], float(z["trunc"]),
                      int(z["max_weight"]), float(z["depth_max"]), device=device)
            ids = z["bricks"]
            sel, dev = torch.from_numpy(ids).to(vol.device), vol.device
            vol.tsdf[: vol.n_bricks * 512].view(vol.n_bricks, 512)[sel] = torch.from_numpy(z["tsdf"]).to(dev)
            vol.weight.view(vol.n_bricks, 512)[sel] = torch.from_numpy(z["weight"]).to(dev)
            vol.rgb.view(vol.n_bricks, 512, 3)[sel] = torch.from_numpy(z["rgb"]).to(dev)
            vol.touched[ids] = True
        except (KeyError, ValueError, OSError, EOFError, IndexError, RuntimeError, zipfile.BadZipFile,
                zlib.error) as e:  # truncated / corrupt archives raise any of these
            raise ProfusionError(f"{path} is not a readable profusion volume (truncated or corrupt? "
                                 f"{type(e).__name__}: {e})") from None
        return vol
