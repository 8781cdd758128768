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
from profusion_live.fusion.ro_cache import RoCacheStore, ro_cache_bytes
from profusion_live.geometry import inv_se3
from profusion_live.ops.device import Uploader
from profusion_live.ops.structs import RoCache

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


SLOT_CHUNK = 4096
"""Smallest growth of a sparse volume's brick pool (slots of 8^3 voxels: 12 MiB)."""
WINDOW_BYTES_PER_BRICK = 4 + 1
"""A sparse volume's bytes per brick of its window: the int32 brick table and the ``touched`` flag."""
WINDOW_MARGIN_BRICKS = 16
"""A sparse volume's window grows to keep this many bricks (1.28 m at 1 cm) around everything a frame touches."""


class VolumeFullError(ConfigError):
    """A sparse volume reached its memory cap (``volume.max_memory``)."""


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


class TSDFVolume:
    """A bricked TSDF grid placed in the world by ``origin`` (corner of voxel 0,0,0).

    Dense (``sparse=False``): every brick of ``dims`` is allocated up front; brick ``b`` is stored at ``b*512``.
    Sparse: ``dims`` is a *window* of the world whose bricks map through ``table`` (int32 per brick) to slots
    of a pool that grows in chunks; bricks are allocated when a frame first touches them, slot 0 is the
    permanent empty brick of unallocated space (reads tsdf 1 / weight 0, as unobserved voxels of a dense grid).
    With ``grow`` (default for sparse) the window re-centres/grows, by whole bricks, whenever a frame reaches
    near its border: the pool does not move, only the table is rebuilt and ``origin`` / ``dims`` change.
    ``max_memory`` (bytes; default half the memory available at start) caps the pool and the table.
    ``ro_cache`` (metres, sparse CPU volumes on AVX2 / AVX-512 CPUs; 0: none): side of the RO cache
    (:mod:`profusion_live.fusion.ro_cache`), a dense tsdf copy in front of the last fused camera that RO reads.
    ``tsdf`` / ``weight`` / ``rgb`` are the stores the kernels read (the grid, or the pool); index them with
    :meth:`voxel_index` or :meth:`bricks`, never with a dense formula.
    """

    def __init__(self, dims: tuple[int, int, int], voxel_size: float, origin: np.ndarray, trunc: float,
                 max_weight: int = 40, depth_max: float = 8.0, mark_stride: int = 2,
                 device: str | torch.device = "cpu",
                 weighting: str = "none", sparse: bool = False, grow: bool | None = None,
                 max_memory: float | None = None, spill: str | Path | None = None, ro_cache: float = 0.0) -> None:
        if len(dims) != 3 or any(int(d) <= 0 or int(d) % 8 for d in dims):
            raise ConfigError(f"volume dims must be positive multiples of 8, got {tuple(dims)}")
        dims = (int(dims[0]), int(dims[1]), int(dims[2]))
        ops.volume_geom(np.zeros(3), voxel_size)  # a voxel size that is not finite and > 0: ConfigError, first
        self.device = torch.device(device)
        """Where the volume lives; RO and fusion run there (``ops`` dispatch on the tensors' device)."""
        self.sparse = bool(sparse)
        self.grow = self.sparse if grow is None else bool(grow)
        if self.grow and not self.sparse:
            raise ConfigError("only a sparse volume can grow (volume.storage: sparse)")
        avail = available_memory_bytes() if self.device.type == "cpu" else _gpu_free_bytes(self.device)
        self.max_memory = int(max_memory) if max_memory is not None else int(avail // 2)
        """Cap of a sparse volume's pool + table (bytes); dense grids are checked against the available memory."""
        if not self.sparse:
            need = volume_memory_bytes(dims)
            if need > 0.8 * avail:
                raise ConfigError(
                    f"the configured volume {dims[0]}x{dims[1]}x{dims[2]} voxels needs {need / 2**30:.2f} GiB "
                    f"but only {avail / 2**30:.2f} GiB are available; use a larger --voxel-size or smaller --dims "
                    f"(or volume.storage: sparse)")
        if not (0 < max_weight <= 255):
            raise ConfigError(f"max_weight must be in 1..255, got {max_weight}")
        if weighting not in WEIGHTINGS:
            raise ConfigError(f"volume.weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        self.weighting = weighting
        # Per-pixel weights are stored in units of 1/weight_units (the cap max_weight * units must fit uint8).
        self.weight_units = 1 if weighting == "none" else max(1, min(8, 255 // int(max_weight)))
        self.voxel_size = float(voxel_size)
        self.trunc = float(trunc)
        self.max_weight = int(max_weight)
        self.depth_max = float(depth_max)
        self.mark_stride = int(mark_stride)
        self.anchor = np.asarray(origin, dtype=np.float64).reshape(3).copy()
        """World position of brick (0, 0, 0)'s corner of the first window: brick coordinates (:meth:`brick_coords`)
        are counted from here and never change when the window grows."""
        self.brick_offset = np.zeros(3, dtype=np.int64)
        """Brick coordinates of the window's corner (brick (0,0,0) of ``dims``)."""
        self.upload = Uploader(self.device)
        """Pinned host-to-device copies of the frames (plain ``torch.from_numpy`` on the CPU)."""
        self.frames_integrated = 0
        self.carve_free_space = False
        """Free-space carving on every :meth:`integrate` (``volume.carve_free_space``)."""
        self.spill_dir = None if spill is None else Path(spill)
        """Sparse: where bricks far from the camera go when the memory cap is reached (None: the cap is an error)."""
        if self.spill_dir is not None:
            if not self.sparse:
                raise ConfigError("--spill needs a sparse volume (volume.storage: sparse)")
            try:
                self.spill_dir.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ConfigError(f"cannot create the spill folder {self.spill_dir}: {e}") from None
        self._spill_files: list[Path] = []
        self._spilled: dict[tuple[int, int, int], tuple[int, int]] = {}
        """Brick coordinates -> (spill file, row) of the bricks evicted to disk and not loaded back."""
        self._cam = np.zeros(3)
        self.table: torch.Tensor | None = None
        """Sparse: int32 [n_bricks] pool slot of every brick of the window (0 = not allocated); dense: None."""
        self._set_window(dims, self.brick_offset)
        if self.sparse:
            need = self.n_bricks * WINDOW_BYTES_PER_BRICK + self._pool_bytes(SLOT_CHUNK)
            if need > self.max_memory:
                raise VolumeFullError(
                    f"the volume window {dims[0]}x{dims[1]}x{dims[2]} voxels needs {_gib(need)} for its brick table "
                    f"and first bricks > volume.max_memory {_gib(self.max_memory)} (available: {_gib(avail)}); "
                    f"use a larger --voxel-size or smaller --dims (the window grows as needed)")
        self.touched = np.zeros(self.n_bricks, dtype=bool)
        """Bricks of the window that hold data (integrated; for a sparse volume: allocated)."""
        if self.sparse:
            self.table = torch.zeros(self.n_bricks, dtype=torch.int32, device=self.device)
            self.n_slots = 1  # slot 0: the empty brick
            self.slot_coords = np.zeros((0, 3), dtype=np.int64)
            """Sparse: brick coordinates (:meth:`brick_coords`) of every pool slot (slot 0: unused)."""
            self.capacity = 0
            self._alloc_pool(SLOT_CHUNK)
        else:
            nvox = self.n_bricks * 512
            dev = self.device
            self.tsdf = torch.empty(nvox + 16, dtype=torch.float16, device=dev)
            ops.advise_hugepage(self.tsdf)  # RO lookups are random within bricks: huge pages cut TLB misses
            self.tsdf.fill_(1.0)
            self.weight = torch.zeros(nvox, dtype=torch.uint8, device=dev)
            self.rgb = torch.zeros(nvox, 3, dtype=torch.uint8, device=dev)
        self._ro_cache: RoCacheStore | None = None
        if self.sparse and ro_cache > 0 and self.device.type == "cpu" and 1 in ops.simd_levels():
            if ro_cache_bytes(ro_cache, self.voxel_size) <= self.max_memory // 4:
                self._ro_cache = RoCacheStore(ro_cache, self.voxel_size)
            else:
                log.info("volume: no RO cache (a %.1f m cube needs more than a quarter of volume.max_memory)",
                         ro_cache)

    # ------------------------------------------------------------------ sparse storage
    def _set_window(self, dims: tuple[int, ...], brick_offset: np.ndarray) -> None:
        self.dims: tuple[int, int, int] = (int(dims[0]), int(dims[1]), int(dims[2]))
        self.brick_dims = (self.dims[0] // 8, self.dims[1] // 8, self.dims[2] // 8)
        self.n_bricks = int(np.prod(self.brick_dims))
        self.brick_offset = np.asarray(brick_offset, dtype=np.int64).copy()
        self.origin = self.anchor + self.brick_offset * 8 * self.voxel_size
        self.geom = ops.volume_geom(self.origin, self.voxel_size, self.device)

    def _pool_bytes(self, slots: int) -> int:
        return slots * 512 * BYTES_PER_VOXEL

    def _alloc_pool(self, capacity: int) -> None:
        """(Re)allocate the brick pool with ``capacity`` slots, keeping the used ones (slot 0 = the empty brick)."""
        dev, old = self.device, self.capacity
        tsdf = torch.empty(capacity * 512 + 16, dtype=torch.float16, device=dev)
        ops.advise_hugepage(tsdf)
        weight = torch.empty(capacity * 512, dtype=torch.uint8, device=dev)
        rgb = torch.empty(capacity * 512, 3, dtype=torch.uint8, device=dev)
        n = self.n_slots * 512 if old else 0
        if n:
            tsdf[:n].copy_(self.tsdf[:n])
            weight[:n].copy_(self.weight[:n])
            rgb[:n].copy_(self.rgb[:n])
        tsdf[n:].fill_(1.0)
        weight[n:].zero_()
        rgb[n:].zero_()
        self.tsdf, self.weight, self.rgb = tsdf, weight, rgb
        sc = np.zeros((capacity, 3), dtype=np.int64)
        sc[: len(self.slot_coords)] = self.slot_coords[:capacity]
        self.slot_coords = sc
        self.capacity = capacity

    def _ensure_slots(self, n_new: int, keep: np.ndarray | None = None) -> None:
        need = self.n_slots + n_new
        if need <= self.capacity:
            return
        cap = max(need, self.capacity + max(SLOT_CHUNK, self.capacity // 2))  # amortised: grow by half
        table_b = self.n_bricks * WINDOW_BYTES_PER_BRICK
        limit = max(0, self.max_memory - table_b) // self._pool_bytes(1)  # slots under the cap
        if cap > limit:
            cap = limit
            if cap < need:
                if self.spill_dir is not None:
                    if limit > self.capacity:
                        self._alloc_pool(limit)
                    if self._spill(need - self.capacity, need - self.capacity + self.capacity // 4, keep):
                        return
                raise VolumeFullError(
                    f"the volume reached its memory cap: {need - 1} bricks need "
                    f"{_gib(self._pool_bytes(need) + table_b)} > volume.max_memory {_gib(self.max_memory)}; "
                    f"raise volume.max_memory, use a larger --voxel-size or --spill DIR")
        self._alloc_pool(cap)

    def allocate(self, ids: torch.Tensor) -> int:
        """Give the bricks ``ids`` (int64 window ids, any device) a pool slot where they have none; returns how
        many were new. Dense volumes: marks them touched."""
        ids_np = ids.cpu().numpy() if isinstance(ids, torch.Tensor) else np.asarray(ids, dtype=np.int64)
        if not self.sparse:
            self.touched[ids_np] = True
            return 0
        new = ids_np[~self.touched[ids_np]]
        n = int(new.size)
        if n == 0:
            return 0
        self._ensure_slots(n, keep=ids_np[self.touched[ids_np]])
        s0 = self.n_slots
        slots = torch.arange(s0, s0 + n, dtype=torch.int32)
        assert self.table is not None
        self.table[torch.from_numpy(new).to(self.device)] = slots.to(self.device)
        coords = self._ids_to_coords(new)
        self.slot_coords[s0:s0 + n] = coords
        self.n_slots += n
        self.touched[new] = True
        if self._spilled:
            self._unspill(coords, np.arange(s0, s0 + n))
        return n

    # ------------------------------------------------------------------ spilling (sparse, --spill DIR)
    def _pool_views(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = self.tsdf.numel() // 512
        return self.tsdf[: n * 512].view(n, 512), self.weight.view(n, 512), self.rgb.view(n, 512, 3)

    def _spill(self, n_min: int, n_free: int, keep: np.ndarray | None) -> bool:
        """Evict up to ``n_free`` (at least ``n_min``) allocated bricks, the farthest from the camera, never those
        in ``keep`` (window ids), to a file in ``spill_dir`` and compact the pool; False if fewer than ``n_min``
        can go."""
        used = np.arange(1, self.n_slots)
        if keep is not None and keep.size:
            protect = self.slots(keep).cpu().numpy()
            used = np.setdiff1d(used, protect, assume_unique=False)
        n_free = min(n_free, used.size)
        if n_free < n_min or n_free <= 0:
            return False
        centre = self.anchor + (self.slot_coords[used] * 8 + 4) * self.voxel_size
        far = used[np.argsort(-np.linalg.norm(centre - self._cam, axis=1), kind="stable")[:n_free]]
        far.sort()
        t, w, c = self._pool_views()
        sel = torch.from_numpy(far).to(self.device)
        coords = self.slot_coords[far].copy()
        assert self.spill_dir is not None and self.table is not None
        f = self.spill_dir / f"spill_{len(self._spill_files):05d}.npz"
        try:
            np.savez(f, coords=coords, tsdf=t[sel].cpu().numpy(), weight=w[sel].cpu().numpy(),
                     rgb=c[sel].cpu().numpy())
        except OSError as e:
            raise ConfigError(f"cannot write spilled bricks to {f}: {e}") from None
        fi = len(self._spill_files)
        self._spill_files.append(f)
        for r, cc in enumerate(coords):
            self._spilled[(int(cc[0]), int(cc[1]), int(cc[2]))] = (fi, r)
        ids = self._coords_to_ids(coords)
        self.table[torch.from_numpy(ids).to(self.device)] = 0
        self.touched[ids] = False
        if self._ro_cache is not None:
            self._ro_cache.invalidate()
        # compact: the surviving slots above the new end move into the holes
        n_keep = self.n_slots - far.size
        holes = far[far < n_keep]
        movers = np.setdiff1d(np.arange(n_keep, self.n_slots), far)
        if holes.size:
            h, m = torch.from_numpy(holes).to(self.device), torch.from_numpy(movers).to(self.device)
            t[h], w[h], c[h] = t[m], w[m], c[m]
            self.slot_coords[holes] = self.slot_coords[movers]
            self.table[torch.from_numpy(self._coords_to_ids(self.slot_coords[holes])).to(self.device)] = \
                h.to(torch.int32)
        t[n_keep:self.n_slots] = 1.0
        w[n_keep:self.n_slots] = 0
        c[n_keep:self.n_slots] = 0
        self.n_slots = n_keep
        log.info("volume: %d bricks far from the camera spilled to %s (%d in memory)", far.size, f, n_keep - 1)
        return True

    def _unspill(self, coords: np.ndarray, slots: np.ndarray) -> None:
        """Load the spilled bricks among ``coords`` (just allocated at ``slots``) back from disk."""
        hits = [(i, self._spilled.pop((int(a), int(b), int(c)))) for i, (a, b, c) in enumerate(coords)
                if (int(a), int(b), int(c)) in self._spilled]
        if not hits:
            return
        if self._ro_cache is not None:
            self._ro_cache.invalidate()
        t, w, c = self._pool_views()
        by_file: dict[int, list[tuple[int, int]]] = {}
        for i, (fi, r) in hits:
            by_file.setdefault(fi, []).append((i, r))
        for fi, rows in by_file.items():
            z = np.load(self._spill_files[fi])
            ii = np.array([i for i, _ in rows])
            rr = np.array([r for _, r in rows])
            sel = torch.from_numpy(slots[ii]).to(self.device)
            t[sel] = torch.from_numpy(z["tsdf"][rr]).to(self.device)
            w[sel] = torch.from_numpy(z["weight"][rr]).to(self.device)
            c[sel] = torch.from_numpy(z["rgb"][rr]).to(self.device)

    def _coords_to_ids(self, coords: np.ndarray) -> np.ndarray:
        rel = np.asarray(coords, dtype=np.int64) - self.brick_offset
        nb = self.brick_dims
        return (rel[:, 0] * nb[1] + rel[:, 1]) * nb[2] + rel[:, 2]

    def all_bricks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(brick coordinates [n,3], tsdf, weight, rgb) of every brick holding data: in memory and spilled."""
        ids = np.flatnonzero(self.touched)
        coords, (t, w, c) = self.brick_coords(ids), self.bricks(ids)
        if not self._spilled:
            return coords, t, w, c
        parts = [(coords, t, w, c)]
        by_file: dict[int, list[int]] = {}
        for fi, r in self._spilled.values():
            by_file.setdefault(fi, []).append(r)
        for fi, rows in by_file.items():
            z = np.load(self._spill_files[fi])
            rr = np.array(sorted(rows))
            parts.append((z["coords"][rr], z["tsdf"][rr], z["weight"][rr], z["rgb"][rr]))
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))  # type: ignore[return-value]

    def _ids_to_coords(self, ids: np.ndarray) -> np.ndarray:
        _nbx, nby, nbz = self.brick_dims
        bx, rem = np.divmod(np.asarray(ids, dtype=np.int64), nby * nbz)
        by, bz = np.divmod(rem, nbz)
        return np.stack([bx, by, bz], axis=1) + self.brick_offset

    def brick_coords(self, ids: np.ndarray) -> np.ndarray:
        """[n,3] brick coordinates (counted from :attr:`anchor`, stable under window growth) of window bricks."""
        return self._ids_to_coords(ids)

    def slots(self, ids: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Storage slots (int64, on the volume's device) of window bricks ``ids``: ``ids`` for a dense grid."""
        t = ids if isinstance(ids, torch.Tensor) else torch.from_numpy(np.asarray(ids, dtype=np.int64))
        t = t.to(self.device)
        return t if self.table is None else self.table[t].long()

    def voxel_index(self, i, j, k):
        """Storage index of window voxels (i, j, k) (int64 numpy arrays or tensors on the volume's device) in
        ``tsdf`` / ``weight`` / ``rgb``: through the brick table for a sparse volume."""
        nby, nbz = self.brick_dims[1], self.brick_dims[2]
        b = ((i >> 3) * nby + (j >> 3)) * nbz + (k >> 3)
        if self.table is not None:
            b = self.table[b].long() if isinstance(b, torch.Tensor) else self.table.cpu().numpy()[b].astype(np.int64)
        return b * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7))

    def bricks(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies (numpy, on the host) of bricks ``ids`` of the window: tsdf [n,512] float16, weight [n,512]
        uint8, rgb [n,512,3] uint8 (unallocated bricks of a sparse volume read as the empty brick)."""
        sel = self.slots(ids)
        n = self.tsdf.numel() // 512  # whole bricks stored (the 16 padding values excluded)
        t = self.tsdf[: n * 512].view(n, 512)
        w = self.weight.view(n, 512)
        c = self.rgb.view(n, 512, 3)
        if self.device.type == "cpu":
            s = sel.numpy()
            return t.numpy()[s], w.numpy()[s], c.numpy()[s]  # fancy indexing copies
        return t[sel].cpu().numpy(), w[sel].cpu().numpy(), c[sel].cpu().numpy()

    def ro_args(self) -> dict:
        """``table=`` and ``cache=`` (its RO cache, :mod:`profusion_live.fusion.ro_cache`) for the RO ops."""
        return {"table": self.table, "cache": self._cache_arg()}

    def _cache_arg(self) -> RoCache | None:
        """``cache=`` of the ops that read (RO) or write (integration) the RO cache; None without one."""
        return None if self._ro_cache is None else self._ro_cache.args(self)

    def clear(self) -> None:
        """Every voxel unobserved again, in place (a sparse volume frees its bricks: the pool and the window
        keep their size; spilled bricks are forgotten)."""
        self.tsdf.fill_(1.0)
        self.weight.zero_()
        self.rgb.zero_()
        self.touched[:] = False
        self.frames_integrated = 0
        if self.sparse:
            assert self.table is not None
            self.table.zero_()
            self.n_slots = 1
            self._spilled.clear()
            if self._ro_cache is not None:
                self._ro_cache.invalidate()

    # ------------------------------------------------------------------ window growth
    def fit_window(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Grow the window (sparse, ``grow``) so that it holds the bricks [lo, hi) (window brick coordinates,
        may be negative) plus :data:`WINDOW_MARGIN_BRICKS`; returns whether it changed. The table is rebuilt,
        the pool stays."""
        nb = np.asarray(self.brick_dims, dtype=np.int64)
        lo, hi = np.asarray(lo, dtype=np.int64), np.asarray(hi, dtype=np.int64)
        if np.all(lo >= 0) and np.all(hi <= nb):
            return False
        if not self.grow:
            return False
        m = WINDOW_MARGIN_BRICKS
        # grow by at least a quarter of the extent on the side that is short (amortised table rebuilds)
        step = np.maximum(m, nb // 4)
        new_lo = np.where(lo < 0, np.minimum(lo - m, -step), 0)
        new_hi = np.where(hi > nb, np.maximum(hi + m, nb + step), nb)
        new_nb = new_hi - new_lo
        table_b = int(np.prod(new_nb)) * WINDOW_BYTES_PER_BRICK
        if self._pool_bytes(self.capacity) + table_b > self.max_memory:
            raise VolumeFullError(
                f"the volume reached its memory cap: a window of {new_nb[0]}x{new_nb[1]}x{new_nb[2]} bricks needs a "
                f"{_gib(table_b)} table beside the {_gib(self._pool_bytes(self.capacity))} pool > volume.max_memory "
                f"{_gib(self.max_memory)}; raise volume.max_memory or use a larger --voxel-size")
        off = -new_lo
        assert self.table is not None
        table = torch.zeros(int(np.prod(new_nb)), dtype=torch.int32, device=self.device)
        table.view(*new_nb.tolist())[off[0]:off[0] + nb[0], off[1]:off[1] + nb[1], off[2]:off[2] + nb[2]] = \
            self.table.view(*nb.tolist())
        touched = np.zeros(tuple(new_nb.tolist()), dtype=bool)
        touched[off[0]:off[0] + nb[0], off[1]:off[1] + nb[1], off[2]:off[2] + nb[2]] = self.touched.reshape(nb)
        self.table = table
        self.touched = touched.reshape(-1)
        self._set_window(tuple(int(x) * 8 for x in new_nb), self.brick_offset + new_lo)
        log.debug("volume window grown to %s bricks (offset %s)", new_nb.tolist(), self.brick_offset.tolist())
        return True

    def _fit_frame(self, depth: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray, dmax: float,
                   carve: bool) -> None:
        """:meth:`fit_window` around what a frame can touch: its depth points (every 4th pixel; the extreme
        0.05 % per axis ignored) within the truncation band, and the camera itself when carving. The window's
        margin covers the rest; a brick still outside is not fused by this frame."""
        d = np.asarray(depth, dtype=np.float32)[::4, ::4]
        ok = (d > 0) & (d <= dmax)
        if not ok.any():
            return
        T = np.asarray(T_world_cam, dtype=np.float64)
        pad = self.trunc + 4 * self.voxel_size * 8  # the band, and the pixels between the subsampled ones
        b = 8 * self.voxel_size
        # First the cheap, conservative test: every point lies in the pyramid of the image out to the farthest
        # depth (the camera and four far corners); when that fits, the window does (the common case, ~20 us).
        zf = float(d[ok].max())
        W, H = depth.shape[1], depth.shape[0]
        cu = (np.array([0.0, W, 0.0, W]) - intr.cx) / intr.fx * zf
        cv = (np.array([0.0, 0.0, H, H]) - intr.cy) / intr.fy * zf
        pyr = np.concatenate([np.stack([cu, cv, np.full(4, zf)], 1) @ T[:3, :3].T + T[:3, 3], T[None, :3, 3]])
        lo_b = np.floor((pyr.min(0) - pad - self.origin) / b)
        hi_b = np.floor((pyr.max(0) + pad - self.origin) / b) + 1
        if np.all(lo_b >= 0) and np.all(hi_b <= np.asarray(self.brick_dims)):
            return
        v, u = np.nonzero(ok)
        z = d[v, u]
        x = (u * np.float32(4) - np.float32(intr.cx)) * (z / np.float32(intr.fx))
        y = (v * np.float32(4) - np.float32(intr.cy)) * (z / np.float32(intr.fy))
        p = (T[:3, :3].astype(np.float32) @ np.stack([x, y, z]) + T[:3, 3:].astype(np.float32)).astype(np.float64)
        n = p.shape[1]
        if n > 4000:  # a few stray depths (tens of metres off) must not blow the window (and its table) up
            k = int(0.0005 * (n - 1))
            part = np.partition(p, (k, n - 1 - k), axis=1)
            lo, hi = part[:, k], part[:, n - 1 - k]
        else:
            lo, hi = p.min(1), p.max(1)
        if carve:
            lo, hi = np.minimum(lo, T[:3, 3]), np.maximum(hi, T[:3, 3])
        self.fit_window(np.floor((lo - pad - self.origin) / b).astype(np.int64),
                        np.floor((hi + pad - self.origin) / b).astype(np.int64) + 1)

    # ------------------------------------------------------------------ placement
    @classmethod
    def around_camera(cls, dims: tuple[int, int, int], voxel_size: float, first_cam: tuple[float, float, float],
                      T_world_cam0: np.ndarray, **kw) -> TSDFVolume:
        """Place the grid so that the first camera sits at ``first_cam`` (fractions of the extent)."""
        extent = np.asarray(dims, dtype=np.float64) * voxel_size
        cam = np.asarray(T_world_cam0)[:3, 3]
        origin = cam - np.asarray(first_cam, dtype=np.float64) * extent
        return cls(dims, voxel_size, origin, **kw)

    @property
    def memory_bytes(self) -> int:
        """Bytes of the voxel storage: the grid (dense), or the pool and the brick table (sparse)."""
        if not self.sparse:
            return volume_memory_bytes(self.dims)
        cache = 0 if self._ro_cache is None else self._ro_cache.nbytes
        return self._pool_bytes(self.capacity) + self.n_bricks * WINDOW_BYTES_PER_BRICK + cache

    @property
    def n_allocated(self) -> int:
        """Bricks holding data: allocated (sparse) or touched (dense)."""
        return self.n_slots - 1 if self.sparse else int(self.touched.sum())

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.dims) * self.voxel_size

    # ------------------------------------------------------------------ fusion
    def integrate(self, depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                  T_world_cam: np.ndarray, *, depth_max: float | None = None, carve: bool | None = None,
                  follow: bool = True) -> int:
        """Fuse one frame (depth in metres) at pose ``T_world_cam``; returns the number of bricks updated.

        ``depth_max`` (default the volume's) caps the depth fused (``inf``: every depth > 0); ``carve`` (default
        ``carve_free_space``) also updates the voxels between the camera and the surface (free-space carving).
        ``follow`` False: a frame fused out of turn (re-integration of an earlier frame), not the view RO tracks
        against next: the RO cache stays where it is.
        A sparse volume first grows its window around the frame (``grow``), marks the bricks the frame touches,
        allocates the new ones, then integrates them.
        """
        up = self.upload
        dmax = self.depth_max if depth_max is None else float(depth_max)
        carve = self.carve_free_space if carve is None else bool(carve)
        if follow:
            self._cam = np.asarray(T_world_cam, dtype=np.float64)[:3, 3].copy()
        if self.grow:
            self._fit_frame(depth, intr, T_world_cam, dmax, carve)
        d = up("depth", np.asarray(depth, dtype=np.float32))
        c = up("color", np.asarray(color, dtype=np.uint8)) if color is not None else torch.empty(0, dtype=torch.uint8)
        intr_t = torch.tensor(intr.as_tuple(), dtype=torch.float32, device=self.device)
        cw = up("cam_world", inv_se3(T_world_cam).astype(np.float32))
        if self.weighting != "none" and carve:
            raise ConfigError("volume.carve_free_space needs volume.weighting: none (weighted fusion does not "
                              "carve yet)")
        cs = self.mark_stride if carve else 0
        bricks = None
        if self.sparse:
            bricks = ops.integrate_mark(d, intr_t, cw, self.dims, self.geom, self.trunc, dmax, self.mark_stride, cs)
            self.allocate(bricks)
        cache = self._cache_arg()  # after allocate: it may spill
        if self.weighting == "none":
            touched = ops.integrate(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                    self.trunc, self.max_weight, dmax, self.mark_stride, cs, table=self.table,
                                    bricks=bricks, cache=cache)
        else:  # weighted fusion: CPU volumes (integrate_ex has no CUDA body yet)
            pw = torch.from_numpy(fusion_weights(depth, intr, self.weighting))
            touched = ops.integrate_ex(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                       self.trunc, self.max_weight, dmax, self.mark_stride, pw,
                                       self.weight_units, table=self.table, bricks=bricks, cache=cache)
        if not self.sparse:  # a sparse volume marked its bricks touched when it allocated them
            self.touched[touched.cpu().numpy()] = True
        self.frames_integrated += 1
        if self._ro_cache is not None and follow:
            self._ro_cache.follow(self, view_centre(depth, T_world_cam, dmax))
        return int(touched.numel())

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
        cache = self._cache_arg()
        touched = ops.integrate_ex(d, c, intr_t, cw, self.tsdf, self.weight, self.rgb, self.dims, self.geom,
                                   self.trunc, self.max_weight, self.depth_max, self.mark_stride, pw,
                                   self.weight_units, deintegrate=True, table=self.table, cache=cache)
        self.frames_integrated -= 1
        return int(touched.numel())

    # ------------------------------------------------------------------ dense views
    def _brick_bbox(self) -> tuple[np.ndarray, np.ndarray] | None:
        ids = np.flatnonzero(self.touched)
        if ids.size == 0:
            return None
        _nbx, nby, nbz = self.brick_dims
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
        return dense_from_bricks(np.flatnonzero(self.touched), *self.bricks(np.flatnonzero(self.touched)),
                                 self.brick_dims, self.origin, self.voxel_size, lo, hi)

    def extract_mesh(self, max_crop_voxels: int = 1 << 27):
        """Marching cubes over observed voxels (see ``fusion.mesh``): one dense crop of the touched bricks' box
        while it holds at most ``max_crop_voxels`` voxels, else block by block over the allocated bricks only
        (:func:`profusion_live.fusion.mesh.extract_mesh_bricks`, the same mesh)."""
        from profusion_live.fusion.mesh import Mesh, extract_mesh, extract_mesh_bricks
        if self._spilled:  # part of the map is on disk: block by block over all of it
            coords, t, w, c = self.all_bricks()
            return extract_mesh_bricks(coords, t, w, c, self.anchor, self.voxel_size)
        bb = self._brick_bbox()
        if bb is None:
            return Mesh.empty()
        lo, hi = bb
        if int(np.prod(hi - lo)) * 512 <= max_crop_voxels:
            crop = self.dense_crop()
            assert crop is not None
            t, w, c, origin = crop
            return extract_mesh(t, w, c, origin, self.voxel_size)
        ids = np.flatnonzero(self.touched)
        if self.device.type != "cpu":
            t, w, c = self.bricks(ids)
            return extract_mesh_bricks(self.brick_coords(ids), t, w, c, self.anchor, self.voxel_size)
        t, w, c = (a.numpy() for a in self._pool_views())  # read in place: no copy of the map
        return extract_mesh_bricks(self.brick_coords(ids), t, w, c, self.anchor, self.voxel_size,
                                   rows=self.slots(ids).numpy())

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Save the touched bricks (compressed npz: brick coordinates + their voxels), written atomically.

        Format ``profusion-tsdf-v2``: ``coords`` [n,3] brick coordinates from ``anchor`` (the world position of
        brick (0,0,0)'s corner), ``tsdf`` [n,512] float16, ``weight`` [n,512], ``rgb`` [n,512,3]; ``dims`` /
        ``origin`` give the window at save time. ``load`` also reads v1 files (dense brick ids)."""
        path = Path(path)
        coords, t, w, c = self.all_bricks()
        buf = io.BytesIO()
        np.savez_compressed(buf, format="profusion-tsdf-v2", dims=np.array(self.dims), voxel_size=self.voxel_size,
                            origin=self.origin, anchor=self.anchor, trunc=self.trunc, max_weight=self.max_weight,
                            depth_max=self.depth_max, sparse=self.sparse, coords=coords,
                            tsdf=t, weight=w, rgb=c)
        from profusion_live.util import atomic_write

        atomic_write(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu",
             sparse: bool | None = None) -> TSDFVolume:
        """Read :meth:`save`'s file (v2, or v1 with dense brick ids). ``sparse``: the storage of the loaded
        volume (None: as saved; v1 files were dense)."""
        path = Path(path)
        if not path.is_file():
            raise ProfusionError(f"volume file not found: {path}")
        try:
            z = np.load(path, allow_pickle=False)
            fmt = str(z["format"])
            if fmt not in ("profusion-tsdf-v1", "profusion-tsdf-v2"):
                raise ValueError("not a profusion volume")
            dims = tuple(int(x) for x in z["dims"])
            origin = np.asarray(z["origin"], dtype=np.float64)
            vs = float(z["voxel_size"])
            if fmt == "profusion-tsdf-v1":
                _nbx, nby, nbz = (d // 8 for d in dims)
                ids = np.asarray(z["bricks"], dtype=np.int64)
                bx, rem = np.divmod(ids, nby * nbz)
                by, bz = np.divmod(rem, nbz)
                coords, anchor, saved_sparse = np.stack([bx, by, bz], 1), origin, False
            else:
                coords, anchor = np.asarray(z["coords"], dtype=np.int64).reshape(-1, 3), np.asarray(z["anchor"])
                saved_sparse = bool(z["sparse"])
            sp = saved_sparse if sparse is None else bool(sparse)
            offset = np.rint((origin - anchor) / (8 * vs)).astype(np.int64)
            vol = cls((dims[0], dims[1], dims[2]), vs, anchor, float(z["trunc"]), int(z["max_weight"]),
                      float(z["depth_max"]), device=device, sparse=sp)
            if np.any(offset != 0):  # the saved window started away from the anchor
                vol._set_window(dims, offset)
            rel = coords - vol.brick_offset
            nb = np.asarray(vol.brick_dims)
            if np.any(rel < 0) or np.any(rel >= nb):
                raise ValueError("brick coordinates outside the saved window")
            ids = (rel[:, 0] * nb[1] + rel[:, 1]) * nb[2] + rel[:, 2]
            vol.allocate(ids)
            sel, dev = vol.slots(ids), vol.device
            n = vol.tsdf.numel() // 512
            vol.tsdf[: n * 512].view(n, 512)[sel] = torch.from_numpy(z["tsdf"]).to(dev)
            vol.weight.view(n, 512)[sel] = torch.from_numpy(z["weight"]).to(dev)
            vol.rgb.view(n, 512, 3)[sel] = torch.from_numpy(z["rgb"]).to(dev)
            vol.touched[ids] = True
        except (KeyError, ValueError, OSError, EOFError, IndexError, RuntimeError, zipfile.BadZipFile,
                zlib.error) as e:  # truncated / corrupt archives raise any of these
            raise ProfusionError(f"{path} is not a readable profusion volume (truncated or corrupt? "
                                 f"{type(e).__name__}: {e})") from None
        return vol


def view_centre(depth: np.ndarray, T_world_cam: np.ndarray, dmax: float) -> np.ndarray | None:
    """World point on a camera's optical axis halfway through its depth range (the 2nd to 98th percentile of its
    valid depths, every 8th pixel; None if none): the RO cache's cube centred there holds more of the frame than
    one centred at the median depth (tum_fr1_rpy_first40: 97.8 vs 94.8 % of the points inside a 4 m cube)."""
    d = np.asarray(depth, dtype=np.float32)[::8, ::8]
    d = d[(d > 0) & (d <= dmax)]
    if d.size == 0:
        return None
    k = (int(0.02 * (d.size - 1)), int(0.98 * (d.size - 1)))
    lo, hi = np.partition(d, k)[list(k)]  # (np.percentile costs 10x more: 0.5 ms a frame)
    T = np.asarray(T_world_cam, dtype=np.float64)
    return T[:3, 3] + T[:3, 2] * (float(lo) + float(hi)) / 2


def dense_from_bricks(ids: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, rgb: np.ndarray,
                      brick_dims: tuple[int, int, int], origin: np.ndarray, voxel_size: float,
                      lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense (tsdf float32, weight, rgb, origin of the crop) over bricks [lo, hi) of a grid of ``brick_dims``
    from the bricks ``ids`` and their voxels ([n,512], [n,512], [n,512,3]); other bricks read unobserved."""
    _nbx, nby, nbz = brick_dims
    ids = np.asarray(ids, dtype=np.int64)
    bc = np.stack([ids // (nby * nbz), (ids // nbz) % nby, ids % nbz], axis=1)
    lo, hi = np.asarray(lo), np.asarray(hi)
    n = hi - lo
    t = np.ones((*n, 8, 8, 8), np.float32)
    w = np.zeros((*n, 8, 8, 8), np.uint8)
    c = np.zeros((*n, 8, 8, 8, 3), np.uint8)
    rel = bc - lo
    t[rel[:, 0], rel[:, 1], rel[:, 2]] = tsdf.reshape(-1, 8, 8, 8)
    w[rel[:, 0], rel[:, 1], rel[:, 2]] = weight.reshape(-1, 8, 8, 8)
    c[rel[:, 0], rel[:, 1], rel[:, 2]] = rgb.reshape(-1, 8, 8, 8, 3)
    sx, sy, sz = n * 8
    t = t.transpose(0, 3, 1, 4, 2, 5).reshape(sx, sy, sz)
    w = w.transpose(0, 3, 1, 4, 2, 5).reshape(sx, sy, sz)
    c = c.transpose(0, 3, 1, 4, 2, 5, 6).reshape(sx, sy, sz, 3)
    return t, w, c, np.asarray(origin, dtype=np.float64) + lo * 8 * voxel_size
