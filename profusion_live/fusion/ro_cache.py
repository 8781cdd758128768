"""The RO cache of a sparse volume: a dense float16 copy of the TSDF over a cube in front of the last fused camera.

RO fitness on a sparse volume goes through the brick table: one more 16-lane gather per 16 lookups, which on
AVX-512 and AVX2 CPUs costs about as much as the TSDF gather itself (``benchmarks/RESULTS.md``, issue #19). RO only looks
around the reference camera's view, so the volume keeps a dense copy of the TSDF (2 bytes a voxel, tsdf only)
over a cube of ``volume.ro_cache`` metres centred on the middle of the last fused frame's view; the AVX-512 / AVX2
fitness path reads it with the dense grid's index wherever a group of 16 points cannot leave the cube
(``kernels/ro/ro_fitness_cpu.cpp``). It is kept in step with the pool: the integration kernel copies every brick
it writes inside the cube there, in its parallel loop (:meth:`TSDFVolume.integrate` /
:meth:`~TSDFVolume.deintegrate` pass ``cache=``); anything else that changes the pool (spilling, loading,
clearing) invalidates it, and it is rebuilt from the pool when the view's centre moves an eighth of the cube away
(a move resets and copies only the allocated bricks: milliseconds). The cache holds exactly the pool's values, so RO's results are bit-identical with or
without it; its memory is bounded (a 4 m cube: 122 MiB at 1 cm, 15 MiB at 2 cm), not growing with the scene.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
import torch

from profusion_live import ops
from profusion_live.ops.structs import RoCache

if TYPE_CHECKING:
    from profusion_live.fusion.volume import TSDFVolume

log = logging.getLogger(__name__)

__all__ = ["RoCacheStore", "ro_cache_bytes"]


def ro_cache_bytes(side_m: float, voxel_size: float) -> int:
    """Bytes of a cache of ``side_m`` metres (whole bricks, float16 tsdf + the 16 padding values)."""
    nb = max(1, int(np.ceil(side_m / (8 * voxel_size))))
    return (nb ** 3 * 512 + 16) * 2


class RoCacheStore:
    """A volume's RO cache (see the module docstring). Brick coordinates are counted from the volume's ``anchor``
    (stable when the window grows)."""

    def __init__(self, side_m: float, voxel_size: float) -> None:
        self.nb = max(1, int(np.ceil(side_m / (8 * voxel_size))))
        """Bricks per side of the cube."""
        self.tsdf = torch.empty(self.nb ** 3 * 512 + 16, dtype=torch.float16)
        ops.advise_hugepage(self.tsdf)  # random lookups, as in the dense grid: huge pages cut TLB misses
        self.tsdf.fill_(1.0)
        self.lo: np.ndarray | None = None
        """Brick coordinates of the cube's corner; None: not placed (or invalidated)."""
        self.rebuilds = 0

    @property
    def nbytes(self) -> int:
        return self.tsdf.numel() * 2

    def invalidate(self) -> None:
        """The pool changed outside a frame's write (spill, load, clear): rebuild before the next use."""
        self.lo = None
        self.tsdf.fill_(1.0)

    def args(self, vol: TSDFVolume) -> RoCache | None:
        """The ``cache=`` argument of the RO ops for ``vol``'s current window (None while not placed)."""
        if self.lo is None:
            return None
        corner = (self.lo - vol.brick_offset) * 8
        d = self.nb * 8
        return RoCache(self.tsdf, (int(corner[0]), int(corner[1]), int(corner[2]), d, d, d))

    def follow(self, vol: TSDFVolume, centre: np.ndarray | None) -> None:
        """After a frame was fused with ``cache=`` :meth:`args` (its bricks inside the cube are already copied):
        place the cube (copying the pool) when ``centre``, the frame's view centre in world metres (None: keep the
        cube as it is), is more than an eighth of the cube from where the cube's middle is, or when it is not placed."""
        if centre is None:
            return
        b = 8 * vol.voxel_size
        want = np.floor((np.asarray(centre, dtype=np.float64) - vol.anchor) / b - self.nb / 2).astype(np.int64)
        if self.lo is None or np.any(np.abs(want - self.lo) > max(1, self.nb // 8)):
            self._rebuild(vol, want)

    def _rows(self) -> np.ndarray:
        n = self.nb ** 3
        return self.tsdf.numpy()[: n * 512].reshape(n, 512)

    def _allocated(self, vol: TSDFVolume, lo: np.ndarray) -> tuple[np.ndarray, torch.Tensor] | None:
        """The allocated bricks of ``vol`` inside a cube with corner ``lo``: (cube brick indices, pool slots)."""
        assert vol.table is not None
        wnb = np.asarray(vol.brick_dims, dtype=np.int64)
        rel = lo - vol.brick_offset  # the cube's corner in window bricks
        a, b = np.maximum(rel, 0), np.minimum(rel + self.nb, wnb)
        if np.any(b <= a):
            return None
        tab = vol.table.view(*wnb.tolist())[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
        pos = torch.nonzero(tab).numpy()
        if pos.size == 0:
            return None
        slots = tab[tuple(torch.from_numpy(pos).T)].long()
        c = pos + (a - rel)
        return (c[:, 0] * self.nb + c[:, 1]) * self.nb + c[:, 2], slots

    def _rebuild(self, vol: TSDFVolume, lo: np.ndarray) -> None:
        """Place the cube's corner at brick ``lo`` and copy every allocated brick inside it from the pool. The cube
        holds exactly the allocated bricks of its place (the others read 1), so resetting those of the old place
        first clears it: the cost follows the surface, not the cube."""
        rows = self._rows()
        if self.lo is not None:
            old = self._allocated(vol, self.lo)
            if old is not None:
                rows[old[0]] = 1.0
        self.lo = np.asarray(lo, dtype=np.int64).copy()
        self.rebuilds += 1
        new = self._allocated(vol, self.lo)
        if new is None:
            return
        # numpy row copies (1 KiB each): ~20x faster than torch's index_put on float16
        pool = vol.tsdf.numpy()[: (vol.tsdf.numel() // 512) * 512].reshape(-1, 512)
        rows[new[0]] = pool[new[1].numpy()]
        log.debug("RO cache rebuilt at brick %s (%d bricks)", self.lo.tolist(), len(new[0]))
