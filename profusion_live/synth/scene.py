"""Procedural indoor scenes: a room with walls, floor, ceiling, furniture and clutter.

World frame of every synthetic scene: metres, **z up** (gravity along -z), the room spans
``[0, w] x [0, d] x [0, h]`` with the floor at ``z = 0``. Everything is built from the seed
alone (``numpy.random.default_rng(seed)``), so the same seed always gives the same mesh,
the same surface ids and the same texture.

Textures are *solid* (procedural) textures: ``Scene.color_at(points, surface_ids)`` computes
an albedo from the 3D hit point only (tiles, bricks, wood grain, checkers, coloured noise, plus
1-3 cm hashed speckle on every surface), so there is no image to sample and no UV mapping, and a
renderer at any resolution gets sharp, ORB-friendly detail.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from profusion_live.util import import_open3d

o3d = import_open3d()

if TYPE_CHECKING:
    from profusion_live.synth.rooms import RoomsLayout

# Pattern kinds (Surface.kind)
NOISE, CHECKER, TILES, BRICKS, WOOD, WALLPAPER = range(6)
KIND_NAMES = ("noise", "checker", "tiles", "bricks", "wood", "wallpaper")

_FLOOR, _CEILING = 0, 1  # surface ids of the room shell; walls are 2..5


@dataclass(frozen=True)
class Surface:
    """Texture parameters of one surface id (one room face or one object)."""

    name: str
    kind: int
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float                       # cell / tile / ring size in metres
    u_axis: tuple[float, float, float]  # in-plane axes for 2D patterns (tiles, bricks, wallpaper)
    v_axis: tuple[float, float, float]
    seed: int


@dataclass
class Scene:
    """A triangle mesh with a surface id per triangle and a procedural texture.

    ``vertices`` (Vx3 float64) and ``triangles`` (Tx3 int32) hold the geometry,
    ``triangle_surface`` (T int32) the surface id of each triangle, ``surfaces`` the texture
    of each id. ``free_box`` is ``(lo, hi)``: an axis-aligned region whose points are at least
    ``clearance`` metres from every surface (where trajectories may put the camera).
    ``lights``: point light positions (world) used for shading. ``layout``: the floor plan of a
    multi-room scene (:func:`profusion_live.synth.rooms.make_rooms`; one light per room, lighting only
    its own room), None for a single room (every light lights everything).
    """

    seed: int
    size: tuple[float, float, float]
    vertices: np.ndarray
    triangles: np.ndarray
    triangle_surface: np.ndarray
    surfaces: list[Surface]
    free_box: tuple[np.ndarray, np.ndarray]
    clearance: float
    lights: np.ndarray
    objects: list[dict] = field(default_factory=list)
    layout: RoomsLayout | None = None
    _raycaster: Any = field(default=None, repr=False, compare=False)
    _tables: dict | None = field(default=None, repr=False, compare=False)

    # ------------------------------------------------------------------ geometry
    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def mesh(self) -> Any:
        """Open3D tensor mesh (float32 positions, int32 triangles, ``surface_id`` triangle attribute)."""
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        m.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
        m.triangle.surface_id = o3d.core.Tensor(self.triangle_surface.astype(np.int32).reshape(-1, 1))
        return m

    def legacy_mesh(self, with_colors: bool = True) -> Any:
        """Legacy Open3D mesh (for PLY export), vertex colours from the texture when asked.

        Vertices are shared only within one surface, so each vertex has one surface id.
        """
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.triangles.astype(np.int32)),
        )
        if with_colors:
            vsid = np.zeros(len(self.vertices), dtype=np.int32)
            vsid[self.triangles.reshape(-1)] = np.repeat(self.triangle_surface, 3)
            col = self.color_at(self.vertices, vsid).astype(np.float64) / 255.0
            m.vertex_colors = o3d.utility.Vector3dVector(col)
        m.compute_triangle_normals()
        return m

    def raycaster(self) -> Any:
        """Cached ``RaycastingScene`` over the mesh (CPU)."""
        if self._raycaster is None:
            rc = o3d.t.geometry.RaycastingScene()
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
            m.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
            rc.add_triangles(m)
            self._raycaster = rc
        return self._raycaster

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (metres) of world points (Nx3) to the scene surface."""
        pts = o3d.core.Tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        return self.raycaster().compute_distance(pts).numpy().astype(np.float64)

    def light_index(self, points: np.ndarray) -> np.ndarray | None:
        """Index into ``lights`` of the one light that lights each world point (its room's), or None
        when every light lights every point (single-room scenes)."""
        if self.layout is None:
            return None
        return self.layout.room_of(np.asarray(points)[:, :2])

    def inside_room(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask: points inside the room box shrunk by ``margin``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(self.size)
        return np.all((p >= margin) & (p <= s - margin), axis=1)

    # ------------------------------------------------------------------ texture
    def _surface_tables(self) -> dict:
        if self._tables is None:
            S = self.surfaces
            self._tables = {
                "kind": np.array([s.kind for s in S], dtype=np.int32),
                "a": np.array([s.color_a for s in S], dtype=np.float32),
                "b": np.array([s.color_b for s in S], dtype=np.float32),
                "scale": np.array([s.scale for s in S], dtype=np.float32),
                "u": np.array([s.u_axis for s in S], dtype=np.float32),
                "v": np.array([s.v_axis for s in S], dtype=np.float32),
                "seed": np.array([s.seed for s in S], dtype=np.uint32),
            }
        return self._tables

    def albedo_at(self, points: np.ndarray, surface_ids: np.ndarray) -> np.ndarray:
        """Albedo in [0, 1] (Nx3 float32) of world points lying on the given surfaces."""
        p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        sid = np.asarray(surface_ids, dtype=np.int32).reshape(-1)
        out = np.empty((len(p), 3), dtype=np.float32)
        if len(p) == 0:
            return out
        T = self._surface_tables()
        kinds = T["kind"][sid]
        present = np.nonzero(np.bincount(kinds, minlength=len(_PATTERNS)))[0]
        if len(present) == 1:
            out[:] = _PATTERNS[int(present[0])](p, sid, T)
        else:
            for kind in present:
                idx = np.nonzero(kinds == kind)[0]
                out[idx] = _PATTERNS[int(kind)](p[idx], sid[idx], T)
        # fine hashed speckle on every surface: 1.5 cm cells, +-10 % brightness
        f = _cell_noise(p, 0.015, T["seed"][sid])
        f *= np.float32(0.2)
        f += np.float32(0.9)
        out *= f[:, None]
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def color_at(self, points: np.ndarray, surface_ids: np.ndarray) -> np.ndarray:
        """Unshaded texture colour (Nx3 uint8 RGB) of world points on the given surfaces."""
        return (self.albedo_at(points, surface_ids) * 255.0 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------------- hashing / patterns
def _u32(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == np.int32:
        return a.view(np.uint32)
    return a.astype(np.int64).astype(np.uint32)


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Integer lattice hash -> float32 in [0, 1)."""
    with np.errstate(over="ignore"):
        h = _u32(ix) * np.uint32(73856093)
        h ^= _u32(iy) * np.uint32(19349663)
        h ^= _u32(iz) * np.uint32(83492791)
        h ^= np.asarray(seed, dtype=np.uint32) * np.uint32(2654435761)
        h ^= h >> np.uint32(16)
        h *= np.uint32(0x7FEB352D)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x846CA68B)
        h ^= h >> np.uint32(16)
    h >>= np.uint32(8)
    out = h.astype(np.float32)
    out *= np.float32(1.0 / (1 << 24))
    return out


def _cell_noise(p: np.ndarray, cell: float, seed: np.ndarray) -> np.ndarray:
    """Blocky value noise in [0, 1): one random value per cubic cell of side ``cell``."""
    q = np.floor(p * np.float32(1.0 / cell)).astype(np.int32)
    return _hash3(q[:, 0], q[:, 1], q[:, 2], seed)


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + (b - a) * t[:, None]


def _uv(p: np.ndarray, sid: np.ndarray, T: dict) -> tuple[np.ndarray, np.ndarray]:
    u, v = T["u"][sid], T["v"][sid]
    u *= p
    v *= p
    return u.sum(axis=1), v.sum(axis=1)


def _pat_noise(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]
    q1 = np.floor(p / s[:, None]).astype(np.int32)
    t = _hash3(q1[:, 0], q1[:, 1], q1[:, 2], seed)
    t *= np.float32(0.7)
    w = np.sin(p @ np.array([23.0, 31.0, 17.0], np.float32) + seed.astype(np.float32))
    t += np.float32(0.15) * w + np.float32(0.15)
    return _lerp(T["a"][sid], T["b"][sid], t)


def _pat_checker(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]
    # tiny offset so axis-aligned faces never sit exactly on a cell boundary
    q = np.floor((p + np.float32(1e-3)) / s[:, None]).astype(np.int32)
    c = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float32)
    jitter = _hash3(q[:, 0], q[:, 1], q[:, 2], seed)
    col = _lerp(T["a"][sid], T["b"][sid], c)
    return col * (0.8 + 0.35 * jitter)[:, None]


def _pat_tiles(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]
    u, v = _uv(p, sid, T)
    fu, fv = u / s, v / s
    iu, iv = np.floor(fu), np.floor(fv)
    du = np.minimum(fu - iu, 1 - (fu - iu)) * s
    dv = np.minimum(fv - iv, 1 - (fv - iv)) * s
    grout = (np.minimum(du, dv) < 0.006)
    h = _hash3(iu.astype(np.int32), iv.astype(np.int32), np.zeros_like(iu, np.int32), seed)
    col = _lerp(T["a"][sid], T["b"][sid], h)
    # marbling inside each tile
    m = 0.5 + 0.5 * np.sin(9.0 * fu + 5.0 * np.sin(7.0 * fv + 6.28 * h))
    col = col * (0.85 + 0.2 * m)[:, None]
    col[grout] = np.float32(0.25)
    return col


def _pat_bricks(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]     # s = brick height
    u, v = _uv(p, sid, T)
    fv = v / s
    row = np.floor(fv)
    fu = u / (2.2 * s) + 0.5 * (row.astype(np.int32) & 1)
    col_i = np.floor(fu)
    mortar = (np.minimum(fv - row, 1 - (fv - row)) * s < 0.006) | \
             (np.minimum(fu - col_i, 1 - (fu - col_i)) * 2.2 * s < 0.006)
    h = _hash3(col_i.astype(np.int32), row.astype(np.int32), np.ones_like(row, np.int32), seed)
    col = _lerp(T["a"][sid], T["b"][sid], h)
    col[mortar] = np.float32(0.8)
    return col


def _pat_wood(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]
    u, v = _uv(p, sid, T)                        # grain runs along u_axis
    w = np.einsum("ij,ij->i", p, np.cross(T["u"][sid], T["v"][sid]))
    off = seed.astype(np.float32) * np.float32(0.37)
    r = np.sqrt((v + off) ** 2 + (w + 0.5 * off) ** 2)
    r = r + 0.08 * s * np.sin(3.0 * u + off)
    ring = (r / s) % 1.0
    t = np.minimum(ring * np.float32(1.6), np.float32(1.0))
    t *= t
    # fine grain streaks across the rings
    t += np.float32(0.12) * np.sin(np.float32(900.0) * v + np.float32(700.0) * w)
    return _lerp(T["a"][sid], T["b"][sid], np.clip(t, 0.0, 1.0))


def _pat_wallpaper(p: np.ndarray, sid: np.ndarray, T: dict) -> np.ndarray:
    s, seed = T["scale"][sid], T["seed"][sid]
    u, v = _uv(p, sid, T)
    fu, fv = u / s, v / s
    stripe = ((np.floor(fu * 2.0).astype(np.int32) & 1) == 0)
    # diamond motifs on a grid, one random shade per motif
    cu, cv = np.floor(fu), np.floor(fv)
    du, dv = np.abs(fu - cu - 0.5), np.abs(fv - cv - 0.5)
    diamond = (du + dv) < 0.28
    h = _hash3(cu.astype(np.int32), cv.astype(np.int32), np.full_like(cu, 3, np.int32), seed)
    a, b = T["a"][sid], T["b"][sid]
    col = np.where(stripe[:, None], a, a * 0.85 + b * 0.15)
    col = np.where(diamond[:, None], _lerp(a, b, 0.5 + 0.5 * h), col)
    return col.astype(np.float32)


_PATTERNS = {NOISE: _pat_noise, CHECKER: _pat_checker, TILES: _pat_tiles, BRICKS: _pat_bricks,
             WOOD: _pat_wood, WALLPAPER: _pat_wallpaper}


# ---------------------------------------------------------------------- mesh building
class _Builder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.S: list[np.ndarray] = []
        self.surfaces: list[Surface] = []
        self.nv = 0
        self.objects: list[dict] = []

    def add_surface(self, name: str, kind: int | None = None, scale: float | None = None,
                    u=(1.0, 0.0, 0.0), v=(0.0, 1.0, 0.0), colors=None) -> int:
        rng = self.rng
        if kind is None:
            kind = int(rng.choice([NOISE, CHECKER, WOOD, NOISE, CHECKER]))
        if colors is None:
            colors = _random_colors(rng, kind)
        if scale is None:
            scale = {NOISE: rng.uniform(0.06, 0.14), CHECKER: rng.uniform(0.04, 0.12),
                     TILES: rng.uniform(0.25, 0.5), BRICKS: rng.uniform(0.06, 0.09),
                     WOOD: rng.uniform(0.012, 0.03), WALLPAPER: rng.uniform(0.12, 0.25)}[kind]
        if kind == WOOD:  # random grain direction for objects (axis aligned)
            ax = [np.eye(3)[i] for i in rng.permutation(3)]
            u, v = tuple(ax[0]), tuple(ax[1])
        self.surfaces.append(Surface(name, int(kind), _vec3(colors[0]), _vec3(colors[1]), float(scale), _vec3(u),
                                     _vec3(v), int(rng.integers(0, 2**31 - 1))))
        return len(self.surfaces) - 1

    def add_mesh(self, V: np.ndarray, F: np.ndarray, sid: int) -> None:
        self.V.append(np.asarray(V, np.float64))
        self.F.append(np.asarray(F, np.int64) + self.nv)
        self.S.append(np.full(len(F), sid, np.int32))
        self.nv += len(V)

    def box(self, center, size, sid: int, yaw: float = 0.0, inward: bool = False) -> None:
        """Oriented box (rotation about z by ``yaw``) with outward (or inward) facing triangles."""
        c = np.asarray(center, np.float64)
        hs = np.asarray(size, np.float64) / 2
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * hs
        cz, sz = np.cos(yaw), np.sin(yaw)
        R = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        V = corners @ R.T + c
        # index = 4*ix + 2*iy + iz ; faces CCW seen from outside
        F = np.array([[0, 1, 3], [0, 3, 2],      # x = -1
                      [4, 6, 7], [4, 7, 5],      # x = +1
                      [0, 4, 5], [0, 5, 1],      # y = -1
                      [2, 3, 7], [2, 7, 6],      # y = +1
                      [0, 2, 6], [0, 6, 4],      # z = -1
                      [1, 5, 7], [1, 7, 3]])     # z = +1
        if inward:
            F = F[:, ::-1]
        self.add_mesh(V, F, sid)

    def legacy(self, m: Any, sid: int) -> None:
        self.add_mesh(np.asarray(m.vertices), np.asarray(m.triangles), sid)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.concatenate(self.V), np.concatenate(self.F).astype(np.int32),
                np.concatenate(self.S).astype(np.int32))


def _vec3(a: Any) -> tuple[float, float, float]:
    x, y, z = (float(t) for t in a)
    return (x, y, z)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    import colorsys
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _random_colors(rng: np.random.Generator, kind: int) -> tuple[np.ndarray, np.ndarray]:
    if kind == WOOD:
        h = rng.uniform(0.05, 0.11)
        return _hsv(h, rng.uniform(0.5, 0.7), rng.uniform(0.55, 0.75)), _hsv(h, 0.75, rng.uniform(0.25, 0.4))
    h = rng.uniform(0, 1)
    a = _hsv(h, rng.uniform(0.35, 0.9), rng.uniform(0.55, 0.95))
    b = _hsv(h + rng.uniform(0.08, 0.5), rng.uniform(0.3, 0.9), rng.uniform(0.15, 0.5))
    return a, b


def furniture_piece(rng: np.random.Generator, max_depth: float, room_left: float) -> tuple[str, float, float]:
    """A random piece of furniture along a wall: its kind, width (at most ``room_left``) and depth (less than
    ``max_depth``), in metres. The random draws are the same for every caller (one room or a storey)."""
    piece = str(rng.choice(["table", "shelf", "cabinet", "sofa", "chair", "shelf", "cabinet"]))
    w_ = {"table": rng.uniform(0.8, 1.6), "shelf": rng.uniform(0.6, 1.2), "cabinet": rng.uniform(0.6, 1.4),
          "sofa": rng.uniform(1.4, 2.2), "chair": 0.45}[piece]
    dp = {"table": rng.uniform(0.5, 0.8), "shelf": rng.uniform(0.28, 0.4), "cabinet": rng.uniform(0.4, 0.6),
          "sofa": rng.uniform(0.7, 0.9), "chair": 0.45}[piece]
    return piece, min(w_, room_left), min(dp, max_depth - 0.05)


def _furniture(B: _Builder, rng: np.random.Generator, kind: str, x: float, y: float, yaw: float,
               w: float, dpt: float, floor_z: float = 0.0) -> float:
    """Add one piece of furniture whose footprint (w along its local x, dpt along local y) is
    centred at (x, y), rotated by ``yaw``. Returns its top height."""
    c, s = np.cos(yaw), np.sin(yaw)

    def at(lx: float, ly: float, lz: float) -> tuple[float, float, float]:
        return (x + c * lx - s * ly, y + s * lx + c * ly, floor_z + lz)

    name = f"{kind}{len(B.objects)}"
    sid = B.add_surface(name)
    top = 0.0
    if kind == "table":
        ht = rng.uniform(0.7, 0.78)
        top_sid = B.add_surface(name + "_top", kind=WOOD)
        B.box(at(0, 0, ht - 0.02), (w, dpt, 0.04), top_sid, yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                B.box(at(sx * (w / 2 - 0.05), sy * (dpt / 2 - 0.05), (ht - 0.04) / 2), (0.05, 0.05, ht - 0.04), sid, yaw)
        top = ht
    elif kind == "shelf":
        hh = rng.uniform(1.4, 2.0)
        th = 0.025
        B.box(at(-w / 2 + th / 2, 0, hh / 2), (th, dpt, hh), sid, yaw)
        B.box(at(w / 2 - th / 2, 0, hh / 2), (th, dpt, hh), sid, yaw)
        B.box(at(0, dpt / 2 - th / 2, hh / 2), (w - 2 * th, th, hh), sid, yaw)  # back panel
        n_sh = int(rng.integers(3, 6))
        book_sids = [B.add_surface(name + f"_books{i}") for i in range(3)]
        for i in range(n_sh + 1):
            z = i * (hh - th) / n_sh + th / 2
            B.box(at(0, 0, z), (w - 2 * th, dpt, th), sid, yaw)
            if i < n_sh:  # books / boxes on this shelf
                gap = (hh - th) / n_sh - th
                lx = -w / 2 + th
                while True:
                    bw = rng.uniform(0.025, 0.12)
                    if lx + bw > w / 2 - th - 0.01:
                        break
                    if rng.uniform() < 0.75:
                        bh = rng.uniform(0.5, 0.92) * gap
                        bd = rng.uniform(0.6, 0.95) * (dpt - th)
                        B.box(at(lx + bw / 2, dpt / 2 - th - bd / 2, z + th / 2 + bh / 2), (bw, bd, bh),
                              book_sids[int(rng.integers(0, 3))], yaw)
                    lx += bw + rng.uniform(0.0, 0.03)
        top = hh
    elif kind == "cabinet":
        hh = rng.uniform(0.75, 1.1)
        B.box(at(0, 0, hh / 2), (w, dpt, hh), sid, yaw)
        front_sid = B.add_surface(name + "_fronts")
        n_dr = int(rng.integers(2, 5))
        for i in range(n_dr):
            zc = (i + 0.5) * hh / n_dr
            B.box(at(0, -dpt / 2 - 0.01, zc), (w - 0.06, 0.02, hh / n_dr - 0.03), front_sid, yaw)
            B.box(at(0, -dpt / 2 - 0.035, zc), (0.12, 0.03, 0.025), sid, yaw)  # handle
        top = hh
    elif kind == "sofa":
        hs_ = rng.uniform(0.4, 0.48)
        B.box(at(0, 0.05, hs_ / 2), (w, dpt - 0.1, hs_), sid, yaw)
        B.box(at(0, dpt / 2 - 0.1, hs_ + 0.22), (w, 0.2, 0.44), sid, yaw)
        for sx in (-1, 1):
            B.box(at(sx * (w / 2 - 0.09), 0.0, hs_ + 0.1), (0.18, dpt, 0.2), sid, yaw)
        cush = B.add_surface(name + "_cushion", kind=CHECKER)
        for i in range(int(rng.integers(1, 4))):
            B.box(at(rng.uniform(-w / 3, w / 3), dpt / 2 - 0.3, hs_ + 0.2), (0.4, 0.14, 0.36), cush, yaw + rng.uniform(-0.3, 0.3))
        top = hs_ + 0.44
    elif kind == "chair":
        hs_ = 0.45
        B.box(at(0, 0, hs_), (w, dpt, 0.04), sid, yaw)
        B.box(at(0, dpt / 2 - 0.02, hs_ + 0.25), (w, 0.04, 0.46), sid, yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                B.box(at(sx * (w / 2 - 0.03), sy * (dpt / 2 - 0.03), hs_ / 2), (0.04, 0.04, hs_), sid, yaw)
        top = hs_
    B.objects.append({"kind": kind, "center": [x, y], "yaw": yaw, "size": [w, dpt], "top": top})
    return top


def place_piece(B: _Builder, rng: np.random.Generator, piece: str, o: np.ndarray, a: np.ndarray, nrm: np.ndarray,
                s: float, w: float, dp: float, yaw: float) -> None:
    """With probability 0.85, a furniture ``piece`` (:func:`furniture_piece`) of width ``w`` and depth ``dp`` against
    the wall from ``o`` along ``a`` (``nrm`` into the room) at ``s``..``s + w``, clutter on tables and cabinets."""
    if rng.uniform() < 0.85:
        c2 = o + a * (s + w / 2) + nrm * (dp / 2 + 0.04)
        top = _furniture(B, rng, piece, float(c2[0]), float(c2[1]), yaw, w, dp)
        if piece in ("table", "cabinet"):
            _clutter(B, rng, float(c2[0]), float(c2[1]), top, yaw, (w, dp), int(rng.integers(1, 5)))


def _clutter(B: _Builder, rng: np.random.Generator, x: float, y: float, z: float, yaw: float,
             extent: tuple[float, float], n: int) -> None:
    """``n`` small objects (boxes, cylinders, spheres) on a support at height ``z``."""
    c, s = np.cos(yaw), np.sin(yaw)
    for _ in range(n):
        sid = B.add_surface(f"clutter{len(B.surfaces)}")
        kind = rng.choice(["box", "box", "cylinder", "sphere"])
        if kind == "box":
            sz = rng.uniform(0.06, 0.3, size=3)
            sz[:2] = np.minimum(sz[:2], 0.7 * min(extent))
            sz[2] = min(sz[2], 0.35)
            r = 0.5 * float(np.hypot(sz[0], sz[1]))
        elif kind == "cylinder":
            r, hgt = rng.uniform(0.03, 0.1), rng.uniform(0.08, 0.35)
        else:
            r = rng.uniform(0.04, 0.12)
        # keep the object's footprint on its support
        mx, my = max(0.0, extent[0] / 2 - r), max(0.0, extent[1] / 2 - r)
        lx, ly = rng.uniform(-mx, mx), rng.uniform(-my, my)
        px, py = x + c * lx - s * ly, y + s * lx + c * ly
        if kind == "box":
            B.box((px, py, z + sz[2] / 2), sz, sid, yaw=rng.uniform(0, np.pi))
        elif kind == "cylinder":
            m = o3d.geometry.TriangleMesh.create_cylinder(r, hgt, resolution=24, split=1)
            m.translate((px, py, z + hgt / 2))
            B.legacy(m, sid)
        else:
            m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=12)
            m.translate((px, py, z + r))
            B.legacy(m, sid)


def make_scene(seed: int = 0, size: tuple[float, float, float] | None = None, *,
               clearance: float = 0.5) -> Scene:
    """Build a furnished room, deterministic from ``seed``.

    ``size`` = (w, d, h) in metres: width along x (3..10), depth along y (3..15), height along z
    (2.4..3.2); None draws a size from the seed. Furniture stands along the walls (and, in rooms
    deep enough, as islands in the back part); ``Scene.free_box`` is the part of the room kept
    at least ``clearance`` from every surface, where trajectories place the camera.
    """
    rng = np.random.default_rng(seed)
    if size is None:
        size = (float(rng.uniform(3.5, 7.0)), float(rng.uniform(4.0, 9.0)), float(rng.uniform(2.5, 3.0)))
    W, D, H = (float(v) for v in size)
    if not (2.5 <= W <= 12 and 2.5 <= D <= 16 and 2.2 <= H <= 3.5):
        raise ValueError(f"room size must be within ~3x3x2.4 .. 10x15x3 m, got {size}")
    B = _Builder(rng)

    # ---- room shell: floor, ceiling, 4 walls, one surface id each (ids 0..5)
    floor_kind = int(rng.choice([TILES, WOOD, CHECKER]))
    fl = B.add_surface("floor", kind=floor_kind, u=(1, 0, 0), v=(0, 1, 0),
                       scale=(rng.uniform(0.3, 0.6) if floor_kind == TILES else None))
    if floor_kind == WOOD:
        B.surfaces[fl] = Surface("floor", WOOD, B.surfaces[fl].color_a, B.surfaces[fl].color_b,
                                 B.surfaces[fl].scale, (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), B.surfaces[fl].seed)
    ce = B.add_surface("ceiling", kind=TILES, u=(1, 0, 0), v=(0, 1, 0), scale=rng.uniform(0.5, 0.7),
                       colors=(np.array([0.92, 0.92, 0.9]), np.array([0.7, 0.72, 0.75])))
    wall_sids = []
    for i, (u, v) in enumerate([((1, 0, 0), (0, 0, 1)), ((1, 0, 0), (0, 0, 1)),
                                ((0, 1, 0), (0, 0, 1)), ((0, 1, 0), (0, 0, 1))]):
        kind = int(rng.choice([BRICKS, WALLPAPER, NOISE, TILES]))
        wall_sids.append(B.add_surface(f"wall{i}", kind=kind, u=u, v=v))
    # floor/ceiling slabs and walls as inward-facing quads (two triangles each)
    def quad(p0, p1, p2, p3, sid):  # CCW seen from inside the room
        B.add_mesh(np.array([p0, p1, p2, p3], np.float64), np.array([[0, 1, 2], [0, 2, 3]]), sid)
    quad((0, 0, 0), (W, 0, 0), (W, D, 0), (0, D, 0), fl)              # floor, normal +z
    quad((0, 0, H), (0, D, H), (W, D, H), (W, 0, H), ce)              # ceiling, normal -z
    quad((0, 0, 0), (0, 0, H), (W, 0, H), (W, 0, 0), wall_sids[0])    # y = 0, normal +y
    quad((0, D, 0), (W, D, 0), (W, D, H), (0, D, H), wall_sids[1])    # y = D, normal -y
    quad((0, 0, 0), (0, D, 0), (0, D, H), (0, 0, H), wall_sids[2])    # x = 0, normal +x
    quad((W, 0, 0), (W, 0, H), (W, D, H), (W, D, 0), wall_sids[3])    # x = W, normal -x

    # ---- wall details: skirting, pictures, door, window frames (give walls 3D structure)
    skirt = B.add_surface("skirting", kind=NOISE, colors=(np.array([0.9, 0.9, 0.88]), np.array([0.6, 0.6, 0.6])))
    B.box((W / 2, 0.01, 0.05), (W, 0.02, 0.1), skirt)
    B.box((W / 2, D - 0.01, 0.05), (W, 0.02, 0.1), skirt)
    B.box((0.01, D / 2, 0.05), (0.02, D - 0.04, 0.1), skirt)
    B.box((W - 0.01, D / 2, 0.05), (0.02, D - 0.04, 0.1), skirt)

    # wall descriptors: (origin, along-wall unit, inward normal, length, yaw of furniture facing in)
    walls = [
        (np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), W, np.pi),        # y=0 wall
        (np.array([W, D]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), W, 0.0),           # y=D wall
        (np.array([0.0, D]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), D, np.pi / 2),    # x=0 wall
        (np.array([W, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), D, -np.pi / 2),   # x=W wall
    ]
    for o, a, nrm, L, _ in walls:
        for _k in range(int(rng.integers(1, 3 + int(L // 3)))):
            pw, ph = rng.uniform(0.3, 1.0), rng.uniform(0.25, 0.8)
            s_ = rng.uniform(pw / 2 + 0.1, L - pw / 2 - 0.1)
            z = rng.uniform(1.2, H - 0.3 - ph / 2)
            c2 = o + a * s_ + nrm * 0.015
            size3 = (pw, 0.03, ph) if abs(a[0]) > 0.5 else (0.03, pw, ph)
            B.box((c2[0], c2[1], z), size3, B.add_surface("picture", kind=int(rng.choice([NOISE, CHECKER, WALLPAPER]))))

    # ---- furniture along the walls, depth bounded so the centre stays free
    max_depth = float(np.clip(0.2 * min(W, D), 0.35, 0.65))
    for o, a, nrm, L, yaw in walls:
        s_ = rng.uniform(0.05, 0.5)
        while s_ < L - 0.4:
            piece, w_, dp = furniture_piece(rng, max_depth, L - s_ - 0.1)
            if w_ < 0.4:
                break
            place_piece(B, rng, piece, o, a, nrm, s_, w_, dp, yaw)
            s_ += w_ + rng.uniform(0.05, 0.6)

    # ---- free region for the camera
    lo = np.array([max_depth + 0.04 + clearance, max_depth + 0.04 + clearance, 0.9])
    hi = np.array([W - max_depth - 0.04 - clearance, D - max_depth - 0.04 - clearance, min(1.8, H - 0.2 - clearance - 0.15)])
    # islands in the back part of deep rooms; the free box keeps the front part
    free_depth = hi[1] - lo[1]
    if free_depth > 3.2 and hi[0] - lo[0] > 1.0:
        y0 = lo[1] + max(1.6, 0.45 * free_depth)           # islands start here (+ clearance)
        y_island_lo = y0 + clearance + 0.45  # room for chairs in front of tables
        y_island_hi = hi[1] + clearance - 0.2
        x_lo, x_hi = lo[0] - clearance + 0.2, hi[0] + clearance - 0.2
        yy = y_island_lo
        while yy < y_island_hi - 0.6:
            xx = x_lo
            while xx < x_hi - 0.6:
                piece = str(rng.choice(["table", "sofa", "cabinet", "table"]))
                w_ = min(rng.uniform(0.8, 1.6), x_hi - xx)
                dp = min(rng.uniform(0.6, 0.9), y_island_hi - yy)
                if w_ > 0.5 and dp > 0.4 and rng.uniform() < 0.7:
                    cx_, cy_ = xx + w_ / 2, yy + dp / 2
                    yaw = float(rng.choice([0.0, np.pi]))
                    top = _furniture(B, rng, piece, cx_, cy_, yaw, w_, dp)
                    if piece in ("table", "cabinet"):
                        _clutter(B, rng, cx_, cy_, top, yaw, (w_, dp), int(rng.integers(2, 6)))
                    if piece == "table":
                        for sy in (-1, 1):
                            if rng.uniform() < 0.6:
                                _furniture(B, rng, "chair", cx_ + rng.uniform(-0.2, 0.2), cy_ + sy * (dp / 2 + 0.2),
                                           0.0 if sy > 0 else np.pi, 0.45, 0.45)
                xx += w_ + rng.uniform(0.4, 1.2)
            yy += 0.9 + rng.uniform(0.6, 1.5)
        hi[1] = y0
    # floor clutter near the walls
    for o, a, nrm, L, yaw in walls:
        for _k in range(int(rng.integers(0, 2 + int(L // 4)))):
            c2 = o + a * rng.uniform(0.3, L - 0.3) + nrm * (max_depth / 2 + 0.04)
            _clutter(B, rng, float(c2[0]), float(c2[1]), 0.0, yaw, (0.4, max_depth), 1)

    V, F, S = B.build()
    nx, ny = (1 if W < 6 else 2), (1 if D < 6 else 2)   # at most 4 ceiling lights (render cost)
    lights = np.array([[W * (i + 0.5) / nx, D * (j + 0.5) / ny, H - 0.05] for i in range(nx) for j in range(ny)])
    return Scene(seed=int(seed), size=(W, D, H), vertices=V, triangles=F, triangle_surface=S,
                 surfaces=B.surfaces, free_box=(lo, hi), clearance=float(clearance), lights=lights,
                 objects=B.objects)
