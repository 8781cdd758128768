"""Colored triangle mesh from a TSDF crop (marching cubes) and a binary PLY writer.

Grid convention: voxel ``(i, j, k)`` of a crop has its centre at
``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel_size`` (``origin`` is the crop's (0,0,0) *corner*).
Only cubes whose 8 corner voxels are all observed (``weight >= min_weight``) are triangulated, so no
face is ever built against unobserved space. Faces wind counter-clockwise seen from the positive
(free, camera) side of the TSDF: their right-hand normals point towards the camera.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from profusion_live.util import atomic_write

log = logging.getLogger(__name__)

__all__ = ["Mesh", "extract_mesh", "extract_mesh_bricks", "mesh_brick_block", "merge_meshes", "write_ply"]


@dataclass
class Mesh:
    """Vertex-colored triangle mesh in world coordinates (metres)."""

    vertices: np.ndarray
    """[N,3] float32, world metres."""
    faces: np.ndarray
    """[M,3] int32 vertex indices, counter-clockwise seen from the free side."""
    colors: np.ndarray
    """[N,3] uint8 RGB."""

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0 or len(self.vertices) == 0

    @staticmethod
    def empty() -> Mesh:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))

    def face_normals(self) -> np.ndarray:
        """[M,3] unit face normals (right-hand rule of the face winding)."""
        v = self.vertices.astype(np.float64)
        f = self.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _observed_cube_mask(obs: np.ndarray) -> np.ndarray:
    """Mask in skimage's convention: ``mask[x, y, z]`` enables the cube spanning ``[x-1, x] x [y-1, y] x [z-1, z]``.

    (skimage's Lewiner implementation tests the mask at a cube's *upper* corner; index 0 along any
    axis is never used.) A cube is enabled when all its 8 corner voxels are observed.
    """
    c = obs[:-1, :-1, :-1] & obs[1:, :-1, :-1] & obs[:-1, 1:, :-1] & obs[:-1, :-1, 1:]
    c &= obs[1:, 1:, :-1] & obs[1:, :-1, 1:] & obs[:-1, 1:, 1:] & obs[1:, 1:, 1:]
    mask = np.zeros(obs.shape, dtype=bool)
    mask[1:, 1:, 1:] = c
    return mask


def _interp_colors(verts: np.ndarray, color: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of ``color`` at ``verts`` (voxel-index coordinates), over observed corners only."""
    X, Y, Z = obs.shape
    base = np.floor(verts).astype(np.int64)
    base[:, 0] = np.clip(base[:, 0], 0, X - 1)
    base[:, 1] = np.clip(base[:, 1], 0, Y - 1)
    base[:, 2] = np.clip(base[:, 2], 0, Z - 1)
    frac = np.clip(verts - base, 0.0, 1.0)
    acc = np.zeros((len(verts), 3), np.float64)
    wsum = np.zeros(len(verts), np.float64)
    for dx in (0, 1):
        wx = frac[:, 0] if dx else 1.0 - frac[:, 0]
        ix = np.minimum(base[:, 0] + dx, X - 1)
        for dy in (0, 1):
            wy = frac[:, 1] if dy else 1.0 - frac[:, 1]
            iy = np.minimum(base[:, 1] + dy, Y - 1)
            for dz in (0, 1):
                wz = frac[:, 2] if dz else 1.0 - frac[:, 2]
                iz = np.minimum(base[:, 2] + dz, Z - 1)
                w = wx * wy * wz * obs[ix, iy, iz]
                acc += w[:, None] * color[ix, iy, iz].astype(np.float64)
                wsum += w
    # a vertex sits on an edge between two observed voxels, so wsum > 0; guard anyway
    out = acc / np.maximum(wsum, 1e-12)[:, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def extract_mesh(tsdf: np.ndarray, weight: np.ndarray, color: np.ndarray | None, origin: np.ndarray,
                 voxel_size: float, min_weight: int = 1) -> Mesh:
    """Marching-cubes mesh (level 0) of a dense TSDF crop.

    ``tsdf`` float32/float16 [X,Y,Z] in [-1, 1] (1 = unobserved/free), ``weight`` [X,Y,Z] (uint8),
    ``color`` uint8 [X,Y,Z,3] RGB or None (grey), ``origin`` world position of voxel (0,0,0)'s corner.
    Returns an empty :class:`Mesh` when the crop holds no observed zero crossing.
    """
    tsdf = np.asarray(tsdf)
    weight = np.asarray(weight)
    if tsdf.ndim != 3 or weight.shape != tsdf.shape:
        raise ValueError(f"tsdf and weight must be equal-shape 3-D arrays, got {tsdf.shape} and {weight.shape}")
    if color is not None and color.shape != tsdf.shape + (3,):
        raise ValueError(f"color must be {tsdf.shape + (3,)}, got {color.shape}")
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    if min(tsdf.shape) < 2:
        return Mesh.empty()

    obs = weight >= max(min_weight, 1)
    if not obs.any():
        return Mesh.empty()
    # crop to the observed bounding box: less memory for the float32 copy and the mask
    nz = [np.flatnonzero(obs.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    lo = np.array([n[0] for n in nz])
    hi = np.array([n[-1] + 1 for n in nz])
    if np.any(hi - lo < 2):
        return Mesh.empty()
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    obs = obs[sl]
    vol = np.asarray(tsdf[sl], dtype=np.float32)
    vol = np.where(np.isfinite(vol), vol, np.float32(1.0))
    mask = _observed_cube_mask(obs)
    if not mask.any():
        return Mesh.empty()
    vals = vol[obs]
    if not (vals.min() <= 0.0 <= vals.max()) or vals.min() == vals.max():
        return Mesh.empty()

    from skimage.measure import marching_cubes

    try:
        verts, faces, _, _ = marching_cubes(vol, level=0.0, mask=mask, allow_degenerate=True)
    except (RuntimeError, ValueError) as e:  # "No surface found at the given iso value."
        log.debug("marching cubes found no surface: %s", e)
        return Mesh.empty()
    if len(faces) == 0:
        return Mesh.empty()

    # skimage's default (gradient_direction="descent") winds faces so that (v1-v0)x(v2-v0) points
    # towards increasing values, i.e. to the positive (free) side. Verified in tests/test_mesh.py.
    faces = faces.astype(np.int64)
    # drop degenerate faces (repeated index, or zero area)
    f_ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[f_ok]
    v64 = verts.astype(np.float64)
    area2 = np.linalg.norm(np.cross(v64[faces[:, 1]] - v64[faces[:, 0]], v64[faces[:, 2]] - v64[faces[:, 0]]), axis=1)
    faces = faces[area2 > 1e-10]
    if len(faces) == 0:
        return Mesh.empty()
    # drop unreferenced vertices and merge exact duplicates (skimage emits them with degenerate faces)
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    verts = verts[used]
    faces = inverse.reshape(-1, 3)
    _, ufirst, uinv = np.unique(np.round(verts.astype(np.float64), 6), axis=0,
                                return_index=True, return_inverse=True)
    if len(ufirst) < len(verts):
        verts = verts[ufirst]
        faces = uinv.reshape(-1)[faces]
        ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        faces = faces[ok]

    if color is not None:
        cols = _interp_colors(verts.astype(np.float64), np.asarray(color[sl]), obs)
    else:
        cols = np.full((len(verts), 3), 180, np.uint8)
    world = origin + (verts.astype(np.float64) + lo + 0.5) * float(voxel_size)
    return Mesh(world.astype(np.float32), faces.astype(np.int32), cols)


def _brick_block(rows: np.ndarray, key: tuple[int, int, int], block: int, tsdf: np.ndarray, weight: np.ndarray,
                 rgb: np.ndarray, anchor: np.ndarray, voxel_size: float, min_weight: int) -> Mesh:
    """:func:`mesh_brick_block` with the block's ``(block+1)^3`` brick rows given as an array (-1: unobserved),
    in ``(i, j, l)`` order of brick ``key * block + (i, j, l)``."""
    B = block
    n = B * 8 + 1
    rows = np.asarray(rows, dtype=np.int64).reshape(B + 1, B + 1, B + 1)
    have = rows >= 0
    if not have.any():
        return Mesh.empty()
    t = np.ones((B + 1, B + 1, B + 1, 8, 8, 8), dtype=np.float32)
    w = np.zeros((B + 1, B + 1, B + 1, 8, 8, 8), dtype=np.uint8)
    c = np.zeros((B + 1, B + 1, B + 1, 8, 8, 8, 3), dtype=np.uint8)
    r = rows[have]
    t[have] = tsdf[r].reshape(-1, 8, 8, 8)
    w[have] = weight[r].reshape(-1, 8, 8, 8)
    c[have] = rgb[r].reshape(-1, 8, 8, 8, 3)
    s = (B + 1) * 8

    def dense(a: np.ndarray) -> np.ndarray:
        perm = (0, 3, 1, 4, 2, 5) + tuple(range(6, a.ndim))
        return a.transpose(perm).reshape((s, s, s) + a.shape[6:])[:n, :n, :n]

    origin = _block_origin(key, B, anchor, voxel_size)
    return extract_mesh(dense(t), dense(w), dense(c), origin, float(voxel_size), min_weight=min_weight)


def _block_origin(key: tuple[int, int, int], block: int, anchor: np.ndarray, voxel_size: float) -> np.ndarray:
    """World position of the corner of block ``key``'s first voxel."""
    return np.asarray(anchor, dtype=np.float64) + np.array(key, dtype=np.float64) * block * 8 * voxel_size


def mesh_brick_block(key: tuple[int, int, int], block: int, row: dict[tuple[int, int, int], int], tsdf: np.ndarray,
                     weight: np.ndarray, rgb: np.ndarray, anchor: np.ndarray, voxel_size: float,
                     min_weight: int = 1) -> Mesh:
    """Mesh of one block of ``block``^3 bricks (8^3 voxels each) of a brick store: the cubes whose lower corner
    lies in the block, i.e. its voxels plus the first voxel layer of its upper neighbours, so that adjacent
    blocks meet without gaps or duplicate faces. ``row`` maps brick coordinates to rows of ``tsdf`` [n,512],
    ``weight`` [n,512], ``rgb`` [n,512,3]; bricks not in it are unobserved. Brick (0,0,0)'s corner is at
    ``anchor``."""
    B = block
    rows = [row.get((key[0] * B + i, key[1] * B + j, key[2] * B + l), -1)
            for i in range(B + 1) for j in range(B + 1) for l in range(B + 1)]
    return _brick_block(np.array(rows, dtype=np.int64), key, B, tsdf, weight, rgb, anchor, voxel_size, min_weight)


def merge_meshes(meshes: list[Mesh], decimals: int = 5) -> Mesh:
    """One mesh from several, with the vertices they share (equal to ``decimals`` places, metres) merged."""
    meshes = [m for m in meshes if not m.is_empty]
    if not meshes:
        return Mesh.empty()
    v = np.concatenate([m.vertices for m in meshes])
    c = np.concatenate([m.colors for m in meshes])
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    f = np.concatenate([m.faces.astype(np.int64) + o for m, o in zip(meshes, offs)])
    _, first, inv = np.unique(np.round(v.astype(np.float64), decimals), axis=0, return_index=True,
                              return_inverse=True)
    return Mesh(v[first], inv.reshape(-1)[f].astype(np.int32), c[first])


class _Rows:
    """Rows growing in one array, in place: :meth:`numpy.ndarray.resize` reallocates, which for large arrays
    remaps the pages (no second copy), and the final :meth:`take` trims the array to its rows."""

    def __init__(self, width: int, dtype: type) -> None:
        self.a: np.ndarray = np.empty((1 << 14, width), dtype=dtype)
        self.n = 0

    def append(self, x: np.ndarray) -> None:
        need = self.n + len(x)
        if need > len(self.a):
            self.a.resize((max(need, len(self.a) * 5 // 4), self.a.shape[1]), refcheck=False)
        self.a[self.n:need] = x
        self.n = need

    def take(self) -> np.ndarray:
        self.a.resize((self.n, self.a.shape[1]), refcheck=False)
        return self.a


class _BlockWelder:
    """The meshes of the blocks of a brick store welded into one as they come, as :func:`merge_meshes` of all of
    them in that order (the same vertices, colours and faces; vertices in order of first appearance).

    Vertices merge where equal to ``decimals`` places (metres). Within a block that is one :func:`numpy.unique`;
    across blocks only vertices within ``margin`` of the block's border can be equal to another block's (those
    meet where their boxes touch, and two equal vertices are < 10^-decimals apart), and only with the border
    vertices of the 26 neighbours: each block keeps its new border vertices (keys and indices) for the later ones.
    The first appearance in block order keeps its position and colour, as in :func:`merge_meshes`.
    """

    def __init__(self, block: int, anchor: np.ndarray, voxel_size: float, decimals: int = 5) -> None:
        self.block, self.anchor, self.voxel_size, self.decimals = block, anchor, float(voxel_size), decimals
        self.v, self.c, self.f = _Rows(3, np.float32), _Rows(3, np.uint8), _Rows(3, np.int32)
        self.border: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def add(self, key: tuple[int, int, int], m: Mesh) -> None:
        if m.is_empty:
            return
        keys = np.round(m.vertices.astype(np.float64), self.decimals)
        _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)  # the block's distinct vertices in order of first appearance
        first = first[order]
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        local = rank[inv.reshape(-1)]
        keys, verts = keys[first], m.vertices[first]
        # within margin of the block's box [first voxel centre, + block*8 voxels]
        lo = _block_origin(key, self.block, self.anchor, self.voxel_size) + 0.5 * self.voxel_size
        hi = lo + self.block * 8 * self.voxel_size
        v64 = verts.astype(np.float64)
        margin = (0.01 * self.voxel_size + 4 * 10.0 ** -self.decimals
                  + 8 * float(np.spacing(np.float32(np.abs(v64).max()))))
        near = np.flatnonzero(np.any((v64 < lo + margin) | (v64 > hi - margin), axis=1))
        gidx = np.full(len(first), -1, dtype=np.int64)
        prev = [self.border[n] for n in _neighbours(key) if n in self.border]
        if prev and len(near):
            pk = np.concatenate([p[0] for p in prev])
            pi = np.concatenate([p[1] for p in prev])
            _, f2, i2 = np.unique(np.concatenate([pk, keys[near]]), axis=0, return_index=True, return_inverse=True)
            hit = f2[i2.reshape(-1)[len(pk):]]  # first appearance of each near vertex's key among prev + near
            old = hit < len(pk)
            gidx[near[old]] = pi[hit[old]]
        n0 = self.v.n
        new = np.flatnonzero(gidx < 0)
        gidx[new] = n0 + np.arange(len(new))
        self.v.append(verts[new])
        self.c.append(m.colors[first[new]])
        self.f.append(gidx[local][m.faces].astype(np.int32))
        own = near[gidx[near] >= n0]
        self.border[key] = (keys[own], gidx[own])

    def mesh(self) -> Mesh:
        self.border.clear()
        return Mesh(self.v.take(), self.f.take(), self.c.take())


def _neighbours(key: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    return [(key[0] + a, key[1] + b, key[2] + c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
            if a or b or c]


def extract_mesh_bricks(coords: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, rgb: np.ndarray,
                        anchor: np.ndarray, voxel_size: float, block: int = 8, min_weight: int = 1,
                        rows: np.ndarray | None = None) -> Mesh:
    """Marching-cubes mesh of a sparse brick store (brick coordinates ``coords`` [n,3] from ``anchor``; brick
    ``i``'s voxels in row ``rows[i]`` (default ``i``) of ``tsdf`` [*,512], ``weight`` [*,512], ``rgb``
    [*,512,3], which may be the store itself), block by block over the allocated bricks only, each block's mesh
    welded into the output as it comes: memory for a block and the mesh, never the scene's box nor a copy of the
    store. The same surface as :func:`extract_mesh` of the dense crop (shared block-border vertices merged), and
    the same mesh as :func:`merge_meshes` of the blocks' :func:`mesh_brick_block` (vertices in another order)."""
    coords = np.asarray(coords, dtype=np.int64).reshape(-1, 3)
    if len(coords) == 0:
        return Mesh.empty()
    rows = np.arange(len(coords)) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    B = block
    # brick coordinates as one int64 key, over a box with room for the blocks' upper neighbour layer
    lo = coords.min(axis=0) - B
    span = coords.max(axis=0) - lo + B + 1
    lin = ((coords[:, 0] - lo[0]) * span[1] + coords[:, 1] - lo[1]) * span[2] + coords[:, 2] - lo[2]
    order = np.argsort(lin)
    lin, rows = lin[order], rows[order]
    g = np.arange(B + 1)
    offs = ((g[:, None, None] * span[1] + g[None, :, None]) * span[2] + g[None, None, :]).reshape(-1)
    weld = _BlockWelder(B, anchor, voxel_size)
    # a block also meshes the cubes reaching into its upper neighbours: blocks just below allocated ones count
    for k in np.unique(coords // B, axis=0):
        key = (int(k[0]), int(k[1]), int(k[2]))
        base = k * B - lo
        q = (base[0] * span[1] + base[1]) * span[2] + base[2] + offs
        at = np.minimum(np.searchsorted(lin, q), len(lin) - 1)
        r = np.where(lin[at] == q, rows[at], -1)
        weld.add(key, _brick_block(r, key, B, tsdf, weight, rgb, anchor, voxel_size, min_weight))
    return weld.mesh()


def write_ply(path: str | os.PathLike[str], mesh: Mesh, chunk: int = 1 << 20) -> None:
    """Binary little-endian PLY (x y z float, red green blue uchar, uchar/int face lists), written atomically,
    ``chunk`` vertices / faces at a time (memory: the chunk, not a second copy of the mesh)."""
    path = Path(path)
    v = np.ascontiguousarray(mesh.vertices, dtype="<f4").reshape(-1, 3)
    c = np.ascontiguousarray(mesh.colors, dtype=np.uint8).reshape(-1, 3)
    f = np.ascontiguousarray(mesh.faces, dtype="<i4").reshape(-1, 3)
    if len(c) != len(v):
        raise ValueError(f"mesh has {len(v)} vertices but {len(c)} colors")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment profusion_live TSDF mesh (metres)\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])

    def parts() -> Iterator[bytes]:
        yield header
        for s in range(0, len(v), chunk):
            vrec = np.empty(len(v[s:s + chunk]), dtype=vdt)
            vrec["p"] = v[s:s + chunk]
            vrec["c"] = c[s:s + chunk]
            yield vrec.tobytes()
        for s in range(0, len(f), chunk):
            frec = np.empty(len(f[s:s + chunk]), dtype=fdt)
            frec["n"] = 3
            frec["i"] = f[s:s + chunk]
            yield frec.tobytes()

    atomic_write(path, parts())
