"""The reconstruction as a live triangle mesh: incremental marching cubes over map snapshots.

The map is cut into *blocks* of ``block`` x ``block`` x ``block`` bricks (8^3 voxels each). On every
snapshot a cheap signature of each block's bricks (sums of the raw TSDF and weight bits) tells which
blocks changed; only those are re-meshed (marching cubes over the block plus one voxel layer of its
upper neighbours, so adjacent blocks meet without gaps or duplicate faces), at most ``max_blocks`` per
update (the rest stay dirty for the next one). The viewer sends each block as one Foxglove
``SceneEntity`` (``mesh-i-j-k``) with a ``TriangleListPrimitive``; a block that lost its surface is sent
empty. Nothing here runs on the tracking thread.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from profusion_live.fusion.mesh import Mesh, mesh_brick_block

Block = tuple[int, int, int]


class MeshStreamer:
    """Incremental per-block meshing of :class:`~profusion_live.pipeline.live.MapSnapshot` s."""

    def __init__(self, block: int = 4, max_blocks: int = 32, min_weight: int = 1) -> None:
        if block < 1 or max_blocks < 1:
            raise ValueError(f"block and max_blocks must be >= 1, got {block}, {max_blocks}")
        self.block = int(block)
        self.max_blocks = int(max_blocks)
        self.min_weight = int(min_weight)
        self._sig: dict[Block, int] = {}
        self._dirty: set[Block] = set()
        self.vertices: dict[Block, int] = {}  # vertices currently shown per block

    @property
    def total_vertices(self) -> int:
        return sum(self.vertices.values())

    def _brick_coords(self, snap: Any) -> np.ndarray:
        return np.asarray(snap.brick_coords, dtype=np.int64).reshape(-1, 3)

    def _signatures(self, snap: Any, coords: np.ndarray) -> dict[Block, int]:
        if len(coords) == 0:
            return {}
        per_brick = (snap.tsdf.view(np.uint16).astype(np.int64).sum(axis=1) * 1_000_003
                     + snap.weight.astype(np.int64).sum(axis=1)
                     + snap.rgb.reshape(len(coords), -1).astype(np.int64).sum(axis=1) * 7)
        keys = coords // self.block
        uniq, inv = np.unique(keys, axis=0, return_inverse=True)
        sums = np.zeros(len(uniq), dtype=np.int64)
        np.add.at(sums, inv.reshape(-1), per_brick)
        return {(int(k[0]), int(k[1]), int(k[2])): int(s) for k, s in zip(uniq, sums)}

    def update(self, snap: Any) -> list[tuple[Block, Mesh]]:
        """Blocks to (re)send for this snapshot: ``[(block, mesh)]``, an empty mesh where the surface went."""
        coords = self._brick_coords(snap)
        sig = self._signatures(snap, coords)
        for k, s in sig.items():
            if self._sig.get(k) != s:
                self._dirty.add(k)
                # the block below along each axis meshes one voxel layer of this one: it changes too
                for d in ((-1, 0, 0), (0, -1, 0), (0, 0, -1)):
                    n = (k[0] + d[0], k[1] + d[1], k[2] + d[2])
                    if n in sig:
                        self._dirty.add(n)
        for k in set(self._sig) - set(sig):
            self._dirty.add(k)
        self._sig = sig
        todo = sorted(self._dirty)[: self.max_blocks]
        if not todo:
            return []
        row = {tuple(int(v) for v in c): i for i, c in enumerate(coords)}
        out = []
        for k in todo:
            self._dirty.discard(k)
            m = self._mesh_block(snap, k, row)
            self.vertices[k] = len(m.vertices)
            out.append((k, m))
        return out

    def _mesh_block(self, snap: Any, k: Block, row: dict[tuple[int, int, int], int]) -> Mesh:
        return mesh_brick_block(k, self.block, row, snap.tsdf, snap.weight, snap.rgb, snap.origin,
                                float(snap.voxel_size), min_weight=self.min_weight)
