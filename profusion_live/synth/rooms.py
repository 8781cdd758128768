"""Multi-room scenes: a storey of connected, furnished rooms for walks at building scale (issue #19).

The storey spans ``[0, X] x [0, Y] x [0, H]`` (metres, z up, as :mod:`profusion_live.synth.scene`) and is
cut by interior walls (``wall`` m thick) into a grid of ``nx x ny`` rooms whose wall positions are
jittered from the regular grid. Doors (``door_width`` x ``door_height``) join the rooms in a
snake order (row by row, alternating direction), so that every room is reachable and one walk passes
through all of them; a share ``extra_doors`` of the other neighbouring pairs gets a door as well (loops).
Each room has its own floor, ceiling and wall textures, one ceiling light (that lights only its own room),
furniture along its walls (kept clear of the doors) and clutter on tables, cabinets and the floor.

Everything is drawn from ``numpy.random.default_rng(seed)``: the same arguments give the same mesh.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from profusion_live.synth.scene import (
    BRICKS,
    CHECKER,
    NOISE,
    TILES,
    WALLPAPER,
    WOOD,
    Scene,
    Surface,
    _Builder,
    _clutter,
    furniture_piece,
    place_piece,
)

MIN_ROOM = 2.4
"""Smallest room edge (metres, wall centre to wall centre)."""


@dataclass(frozen=True)
class Door:
    """A door in the wall plane ``coordinate[axis] = pos`` (axis 0: a wall along y, 1: along x), centred at
    ``centre`` (x, y) on the floor, joining rooms ``rooms = (a, b)`` (a on the low side of the wall)."""

    axis: int
    pos: float
    centre: tuple[float, float]
    width: float
    height: float
    rooms: tuple[int, int]


@dataclass(frozen=True)
class RoomsLayout:
    """Floor plan of a multi-room scene: wall centre lines ``x_walls`` (nx+1, from 0 to X) and ``y_walls``
    (ny+1), interior wall thickness, doors, the snake ``order`` of the rooms (index ``j * nx + i``) and the
    surface ids of the room shells (floors, ceilings, walls, door frames: what a camera must never face
    head-on from close by)."""

    x_walls: tuple[float, ...]
    y_walls: tuple[float, ...]
    wall: float
    doors: tuple[Door, ...]
    order: tuple[int, ...]
    shell_surfaces: frozenset[int] = field(default_factory=frozenset)

    @property
    def nx(self) -> int:
        return len(self.x_walls) - 1

    @property
    def ny(self) -> int:
        return len(self.y_walls) - 1

    @property
    def n_rooms(self) -> int:
        return self.nx * self.ny

    def room_rect(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` (x, y) of room ``r`` between its walls' inner faces."""
        i, j = r % self.nx, r // self.nx
        h = self.wall / 2
        lo = np.array([self.x_walls[i] + (h if i > 0 else 0.0), self.y_walls[j] + (h if j > 0 else 0.0)])
        hi = np.array([self.x_walls[i + 1] - (h if i < self.nx - 1 else 0.0),
                       self.y_walls[j + 1] - (h if j < self.ny - 1 else 0.0)])
        return lo, hi

    def room_of(self, xy: np.ndarray) -> np.ndarray:
        """Room index of each (x, y) (Nx2; points outside are clamped to the nearest room)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i = np.clip(np.searchsorted(np.asarray(self.x_walls[1:-1]), p[:, 0]), 0, self.nx - 1)
        j = np.clip(np.searchsorted(np.asarray(self.y_walls[1:-1]), p[:, 1]), 0, self.ny - 1)
        return (j * self.nx + i).astype(np.int64)

    def neighbours(self) -> dict[int, set[int]]:
        """Rooms joined by a door, per room."""
        out: dict[int, set[int]] = {r: set() for r in range(self.n_rooms)}
        for d in self.doors:
            a, b = d.rooms
            out[a].add(b)
            out[b].add(a)
        return out

    def free_rect(self, r: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Part of room ``r`` at least ``margin`` from its walls, plus the depth of its wall furniture."""
        lo, hi = self.room_rect(r)
        fd = furniture_depth(hi - lo)
        return lo + fd + margin, hi - fd - margin


def furniture_depth(room_wh: np.ndarray) -> float:
    """Largest depth (metres, from the wall) of furniture along the walls of a room of size ``room_wh``."""
    return float(np.clip(0.2 * float(np.min(room_wh)), 0.35, 0.65)) + 0.04


def snake_order(nx: int, ny: int) -> list[int]:
    """Rooms row by row, every other row reversed: consecutive rooms are neighbours."""
    return [j * nx + (i if j % 2 == 0 else nx - 1 - i) for j in range(ny) for i in range(nx)]


def default_rooms(extent: tuple[float, float]) -> tuple[int, int]:
    """Rooms per axis for a storey of ``extent`` (x, y): about 6.5 m rooms, at least 2 per axis."""
    return max(2, round(extent[0] / 6.5)), max(2, round(extent[1] / 6.5))


# ---------------------------------------------------------------------- mesh pieces
def _rect(B: _Builder, axis: int, pos: float, r1: tuple[float, float], r2: tuple[float, float], sign: float,
          sid: int) -> None:
    """Axis-aligned rectangle in the plane ``coordinate[axis] = pos``; ``r1`` / ``r2`` are the ranges of the
    two other axes in increasing order; the normal points along ``sign`` * axis."""
    a1, a2 = [k for k in range(3) if k != axis]
    P = np.zeros((4, 3))
    P[:, axis] = pos
    P[:, a1] = [r1[0], r1[1], r1[1], r1[0]]
    P[:, a2] = [r2[0], r2[0], r2[1], r2[1]]
    F = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(P[1] - P[0], P[2] - P[0])
    if n[axis] * sign < 0:
        F = F[:, ::-1]
    B.add_mesh(P, F, sid)


def _interior_wall(B: _Builder, axis: int, pos: float, span: tuple[float, float], doors: list[Door], H: float,
                   t: float, sid_lo: int, sid_hi: int, frame_sid: int) -> None:
    """A wall ``t`` thick centred on ``coordinate[axis] = pos`` over ``span`` of the other floor axis, with
    door openings; its low face (towards smaller ``coordinate[axis]``) gets ``sid_lo``, its high face ``sid_hi``."""
    s_ax = 1 - axis
    cuts = sorted((d.centre[s_ax] - d.width / 2, d.centre[s_ax] + d.width / 2, d.height) for d in doors)
    pieces: list[tuple[float, float, float, float]] = []  # (s0, s1, z0, z1)
    s = span[0]
    for d0, d1, dh in cuts:
        if d0 > s:
            pieces.append((s, d0, 0.0, H))
        pieces.append((d0, d1, dh, H))                      # lintel
        s = d1
    if span[1] > s:
        pieces.append((s, span[1], 0.0, H))
    lo_face, hi_face = pos - t / 2, pos + t / 2

    for s0, s1, z0, z1 in pieces:                           # the other axes in order: the floor axis, z
        _rect(B, axis, lo_face, (s0, s1), (z0, z1), -1.0, sid_lo)
        _rect(B, axis, hi_face, (s0, s1), (z0, z1), +1.0, sid_hi)
    for d0, d1, dh in cuts:                                 # jambs and lintel underside
        thick = (lo_face, hi_face)
        r1j, r2j = thick, (0.0, dh)                         # jamb planes: the wall's axis, then z
        _rect(B, s_ax, d0, r1j, r2j, +1.0, frame_sid)
        _rect(B, s_ax, d1, r1j, r2j, -1.0, frame_sid)
        r1l, r2l = (thick, (d0, d1)) if axis == 0 else ((d0, d1), thick)
        _rect(B, 2, dh, r1l, r2l, -1.0, frame_sid)


def _wall_surfaces(B: _Builder, name: str) -> tuple[int, int]:
    """Surface ids of a room's walls along x (plane y = const) and along y (plane x = const)."""
    kind = int(B.rng.choice([BRICKS, WALLPAPER, NOISE, WALLPAPER]))  # no big plain tiles on walls
    sx = B.add_surface(name + "_x", kind=kind, u=(1, 0, 0), v=(0, 0, 1))
    s = B.surfaces[sx]
    colors = (np.array(s.color_a), np.array(s.color_b))
    sy = B.add_surface(name + "_y", kind=kind, u=(0, 1, 0), v=(0, 0, 1), scale=s.scale, colors=colors)
    return sx, sy


def _floor_surface(B: _Builder, name: str) -> int:
    rng = B.rng
    kind = int(rng.choice([TILES, WOOD, CHECKER]))
    fl = B.add_surface(name, kind=kind, u=(1, 0, 0), v=(0, 1, 0),
                       scale=(rng.uniform(0.3, 0.6) if kind == TILES else None))
    if kind == WOOD:  # planks along x, rings across
        s = B.surfaces[fl]
        B.surfaces[fl] = Surface(name, WOOD, s.color_a, s.color_b, s.scale, (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), s.seed)
    return fl


def _furnish(B: _Builder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, H: float,
             doors: list[Door]) -> None:
    """Pictures, furniture and clutter along the four walls of the room ``[lo, hi]``, clear of ``doors``."""
    W, D = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    walls = [  # (origin, along-wall unit, inward normal, length, yaw of furniture facing in)
        (np.array([lo[0], lo[1]]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), W, np.pi),
        (np.array([hi[0], hi[1]]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), W, 0.0),
        (np.array([lo[0], hi[1]]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), D, np.pi / 2),
        (np.array([hi[0], lo[1]]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), D, -np.pi / 2),
    ]
    max_depth = furniture_depth(np.array([W, D])) - 0.04

    def blocked(o: np.ndarray, a: np.ndarray, nrm: np.ndarray) -> list[tuple[float, float]]:
        out = []
        for d in doors:
            c = np.asarray(d.centre)
            if abs(float(np.dot(c - o, nrm))) < 0.2:        # the door is in this wall
                s = float(np.dot(c - o, a))
                out.append((s - d.width / 2 - 0.35, s + d.width / 2 + 0.35))
        return out

    def free(s0: float, s1: float, bl: list[tuple[float, float]]) -> float | None:
        """None if [s0, s1] misses every blocked interval, else where the first hit one ends."""
        for b0, b1 in bl:
            if s0 < b1 and s1 > b0:
                return b1
        return None

    for o, a, nrm, L, yaw in walls:
        bl = blocked(o, a, nrm)
        for _k in range(int(rng.integers(1, 3 + int(L // 3)))):
            pw, ph = rng.uniform(0.3, 1.0), rng.uniform(0.25, 0.8)
            s_ = rng.uniform(pw / 2 + 0.1, L - pw / 2 - 0.1)
            z = rng.uniform(1.2, H - 0.3 - ph / 2)
            sid = B.add_surface("picture", kind=int(rng.choice([NOISE, CHECKER, WALLPAPER])))
            if free(s_ - pw / 2, s_ + pw / 2, bl) is not None:
                continue
            c2 = o + a * s_ + nrm * 0.015
            size3 = (pw, 0.03, ph) if abs(a[0]) > 0.5 else (0.03, pw, ph)
            B.box((c2[0], c2[1], z), size3, sid)
        s_ = rng.uniform(0.05, 0.5)
        while s_ < L - 0.4:
            kind, w_, dp = furniture_piece(rng, max_depth, L - s_ - 0.1)
            if w_ < 0.4:
                break
            end = free(s_, s_ + w_, bl)
            if end is not None:
                s_ = end + rng.uniform(0.0, 0.2)
                continue
            place_piece(B, rng, kind, o, a, nrm, s_, w_, dp, yaw)
            s_ += w_ + rng.uniform(0.05, 0.6)
        for _k in range(int(rng.integers(0, 2 + int(L // 4)))):   # floor clutter near the wall
            s_ = rng.uniform(0.3, L - 0.3)
            if free(s_ - 0.25, s_ + 0.25, bl) is not None:
                continue
            c2 = o + a * s_ + nrm * (max_depth / 2 + 0.04)
            _clutter(B, rng, float(c2[0]), float(c2[1]), 0.0, yaw, (0.4, max_depth), 1)


# ---------------------------------------------------------------------- the scene
def make_rooms(seed: int = 0, extent: tuple[float, float] = (20.0, 20.0), rooms: tuple[int, int] | None = None,
               height: float = 2.7, *, wall: float = 0.1, door_width: float = 1.2, door_height: float = 2.1,
               extra_doors: float = 0.3, clearance: float = 0.4) -> Scene:
    """A storey of ``rooms = (nx, ny)`` connected furnished rooms over ``extent = (X, Y)`` metres
    (``None``: about 6.5 m rooms, :func:`default_rooms`), ``height`` m high; deterministic from ``seed``.

    ``Scene.layout`` holds the floor plan (:class:`RoomsLayout`); ``Scene.free_box`` is the free part of the
    first room (where the single-room trajectories run); the ``walk`` trajectory goes through every room.
    """
    X, Y = (float(v) for v in extent)
    nx, ny = rooms if rooms is not None else default_rooms((X, Y))
    nx, ny, H = int(nx), int(ny), float(height)
    if nx < 1 or ny < 1 or nx * ny < 2:
        raise ValueError(f"a multi-room scene needs at least 2 rooms, got {nx} x {ny}")
    if X / nx < MIN_ROOM or Y / ny < MIN_ROOM:
        raise ValueError(f"rooms of {X / nx:.2f} x {Y / ny:.2f} m are too small (each edge >= {MIN_ROOM} m): "
                         f"use fewer rooms or a larger extent")
    if not 2.3 <= H <= 4.0:
        raise ValueError(f"room height must be within 2.3..4 m, got {H}")
    if not (0.8 <= door_width <= 2.0 and 1.9 <= door_height < H):
        raise ValueError(f"doors must be 0.8..2 m wide and 1.9 m .. the room height high, got "
                         f"{door_width} x {door_height}")
    rng = np.random.default_rng(seed)
    B = _Builder(rng)

    def walls_at(n: int, length: float) -> list[float]:
        cell = length / n
        inner = [k * cell + rng.uniform(-0.12, 0.12) * cell for k in range(1, n)]
        return [0.0, *inner, length]

    xw, yw = walls_at(nx, X), walls_at(ny, Y)
    order = snake_order(nx, ny)
    # ---- doors: along the snake, plus a share of the other neighbouring pairs
    pairs = {tuple(sorted((order[k], order[k + 1]))) for k in range(len(order) - 1)}
    for j in range(ny):
        for i in range(nx):
            r = j * nx + i
            for q in ([r + 1] if i < nx - 1 else []) + ([r + nx] if j < ny - 1 else []):
                if (r, q) not in pairs and rng.uniform() < extra_doors:
                    pairs.add((r, q))
    doors: list[Door] = []
    for a, b in sorted(pairs):
        ia, ja = a % nx, a // nx
        if b == a + 1:       # wall x = xw[ia + 1], running along y over room row ja
            s0, s1 = yw[ja], yw[ja + 1]
            axis, pos = 0, xw[ia + 1]
        else:                # wall y = yw[ja + 1], running along x over room column ia
            s0, s1 = xw[ia], xw[ia + 1]
            axis, pos = 1, yw[ja + 1]
        lo_c, hi_c = s0 + door_width / 2 + wall + 0.15, s1 - door_width / 2 - wall - 0.15
        slack = 0.25 * max(0.0, hi_c - lo_c)               # within the middle half of the wall
        at = float(rng.uniform(lo_c + slack, hi_c - slack)) if hi_c > lo_c else 0.5 * (s0 + s1)
        centre = (pos, at) if axis == 0 else (at, pos)
        doors.append(Door(axis, float(pos), (float(centre[0]), float(centre[1])), float(door_width),
                          float(door_height), (a, b)))
    layout0 = RoomsLayout(tuple(xw), tuple(yw), float(wall), tuple(doors), tuple(order))

    # ---- per-room surfaces, floor / ceiling per room
    shell: set[int] = set()
    room_walls = []
    frame_sid = B.add_surface("door_frames", kind=NOISE, colors=(np.array([0.9, 0.88, 0.85]),
                                                                  np.array([0.55, 0.5, 0.45])))
    shell.add(frame_sid)
    for r in range(nx * ny):
        i, j = r % nx, r // nx
        fl = _floor_surface(B, f"floor{r}")
        ce = B.add_surface(f"ceiling{r}", kind=TILES, u=(1, 0, 0), v=(0, 1, 0), scale=rng.uniform(0.5, 0.7),
                           colors=(np.array([0.92, 0.92, 0.9]), np.array([0.7, 0.72, 0.75])))
        sx, sy = _wall_surfaces(B, f"wall{r}")
        shell.update((fl, ce, sx, sy))
        room_walls.append((sx, sy))
        _rect(B, 2, 0.0, (xw[i], xw[i + 1]), (yw[j], yw[j + 1]), +1.0, fl)
        _rect(B, 2, H, (xw[i], xw[i + 1]), (yw[j], yw[j + 1]), -1.0, ce)
    # ---- outer walls (one face, towards the inside), interior walls (two faces, door openings)
    for i in range(nx):
        _rect(B, 1, 0.0, (xw[i], xw[i + 1]), (0.0, H), +1.0, room_walls[i][0])
        _rect(B, 1, Y, (xw[i], xw[i + 1]), (0.0, H), -1.0, room_walls[(ny - 1) * nx + i][0])
    for j in range(ny):
        _rect(B, 0, 0.0, (yw[j], yw[j + 1]), (0.0, H), +1.0, room_walls[j * nx][1])
        _rect(B, 0, X, (yw[j], yw[j + 1]), (0.0, H), -1.0, room_walls[j * nx + nx - 1][1])
    for j in range(ny):
        for i in range(nx - 1):
            a = j * nx + i
            ds = [d for d in doors if d.rooms == (a, a + 1)]
            _interior_wall(B, 0, xw[i + 1], (yw[j], yw[j + 1]), ds, H, wall, room_walls[a][1],
                           room_walls[a + 1][1], frame_sid)
    for j in range(ny - 1):
        for i in range(nx):
            a = j * nx + i
            ds = [d for d in doors if d.rooms == (a, a + nx)]
            _interior_wall(B, 1, yw[j + 1], (xw[i], xw[i + 1]), ds, H, wall, room_walls[a][0],
                           room_walls[a + nx][0], frame_sid)
    # ---- furniture, room by room
    for r in range(nx * ny):
        lo, hi = layout0.room_rect(r)
        _furnish(B, rng, lo, hi, H, [d for d in doors if r in d.rooms])

    V, F, S = B.build()
    layout = RoomsLayout(tuple(xw), tuple(yw), float(wall), tuple(doors), tuple(order), frozenset(shell))
    mids = [0.5 * (lo_r + hi_r) for lo_r, hi_r in map(layout.room_rect, range(nx * ny))]
    lights = np.array([[float(m[0]), float(m[1]), H - 0.05] for m in mids])
    flo, fhi = layout.free_rect(order[0], clearance)
    z_lo, z_hi = 0.9, min(1.8, H - 0.2 - clearance - 0.15)
    free_box = (np.array([flo[0], flo[1], z_lo]), np.array([fhi[0], fhi[1], z_hi]))
    return Scene(seed=int(seed), size=(X, Y, H), vertices=V, triangles=F, triangle_surface=S,
                 surfaces=B.surfaces, free_box=free_box, clearance=float(clearance), lights=lights,
                 objects=B.objects, layout=layout)


def walk_waypoints(layout: RoomsLayout, seed: int = 0, clearance: float = 0.4,
                   door_run: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Floor waypoints (Kx2) of a walk through every room in snake order: each room's free centre
    (jittered), and ``door_run`` metres before and after each door, on the door's perpendicular (so the
    smoothed path crosses doorways straight). Also returns the door centres passed (Dx2)."""
    rng = np.random.default_rng(seed)
    by_pair = {d.rooms: d for d in layout.doors}
    pts: list[np.ndarray] = []
    passed: list[np.ndarray] = []

    def centre(r: int) -> np.ndarray:
        lo, hi = layout.free_rect(r, clearance)
        c = (lo + hi) / 2
        half = np.maximum((hi - lo) / 2, 0.0)
        return c + rng.uniform(-0.5, 0.5, 2) * half

    order = layout.order
    pts.append(centre(order[0]))
    for k in range(len(order) - 1):
        a, b = order[k], order[k + 1]
        d = by_pair[(min(a, b), max(a, b))]
        n = np.zeros(2)
        n[d.axis] = 1.0 if b == max(a, b) else -1.0          # from room a towards room b
        c = np.asarray(d.centre)
        pts += [c - door_run * n, c + door_run * n, centre(b)]
        passed.append(c)
    return np.array(pts), np.array(passed).reshape(-1, 2)


__all__ = ["Door", "RoomsLayout", "default_rooms", "furniture_depth", "make_rooms", "snake_order",
           "walk_waypoints"]
