"""Synthetic generator: determinism, geometric exactness, sensor statistics, motion, TUM output."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from profusion_live.util import import_open3d

o3d = import_open3d()
import pytest

from profusion_live.errors import DatasetError
from profusion_live.frame import Intrinsics
from profusion_live.geometry.se3 import make_se3, quat_to_rot
from profusion_live.synth import (SyntheticSequence, default_intrinsics, depth_sigma, drop_frames,
                                  generate_sequence, make_scene, make_trajectory, motion_stats, render_full)
from profusion_live.synth.render import render
from profusion_live.synth.scene import NOISE, Scene, Surface
from profusion_live.synth.sensor import apply_sensor, noisy_depth, NoisyParams

SMALL = default_intrinsics(160, 120)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(0, (4.0, 5.0, 2.7))


@pytest.fixture(scope="module")
def fast_poses(scene: Scene) -> np.ndarray:
    return make_trajectory("fast", scene, 90, 30.0, seed=1)


def _plane_scene(z0: float, tilt_deg: float) -> Scene:
    """A 40x40 m textured plane through (0, 0, z0), its normal tilted about the y axis."""
    a = np.radians(tilt_deg)
    u = np.array([np.cos(a), 0.0, -np.sin(a)])     # in-plane, tilted
    v = np.array([0.0, 1.0, 0.0])
    c = np.array([0.0, 0.0, z0])
    V = np.array([c - 20 * u - 20 * v, c + 20 * u - 20 * v, c + 20 * u + 20 * v, c - 20 * u + 20 * v])
    F = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    surf = Surface("plane", NOISE, (0.8, 0.6, 0.4), (0.2, 0.3, 0.5), 0.05, (1, 0, 0), (0, 1, 0), 3)
    return Scene(seed=0, size=(40.0, 40.0, 40.0), vertices=V, triangles=F, triangle_surface=np.zeros(2, np.int32),
                 surfaces=[surf], free_box=(np.zeros(3), np.zeros(3)), clearance=0.5,
                 lights=np.array([[0.0, -1.0, 0.0]]))


# ---------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_different_seed_different_scene(scene: Scene) -> None:
    kw = dict(motion="fast", n_frames=6, width=160, height=120, sensor="noisy", seed=3)
    a = SyntheticSequence(**kw).frame(4)
    b = SyntheticSequence(**kw).frame(4)
    assert a.depth.tobytes() == b.depth.tobytes()
    assert a.color.tobytes() == b.color.tobytes()
    np.testing.assert_array_equal(a.T_world_cam_gt, b.T_world_cam_gt)
    s0, s0b, s1 = make_scene(0, (4.0, 5.0, 2.7)), make_scene(0, (4.0, 5.0, 2.7)), make_scene(1, (4.0, 5.0, 2.7))
    np.testing.assert_array_equal(s0.vertices, s0b.vertices)
    assert s0.vertices.shape != s1.vertices.shape or not np.allclose(s0.vertices, s1.vertices)
    T = a.T_world_cam_gt
    c0, c1 = render(s0, T, SMALL)[1], render(s1, T, SMALL)[1]
    assert np.mean(c0 != c1) > 0.3
    # another trajectory seed gives other poses
    other = SyntheticSequence(**(kw | {"seed": 4}))
    assert not np.allclose(other.poses, SyntheticSequence(**kw).poses)


# ---------------------------------------------------------------------- rendering geometry
def test_rendered_depth_lies_on_the_mesh(scene: Scene, fast_poses: np.ndarray) -> None:
    K = default_intrinsics(320, 240)
    dists = []
    for T in fast_poses[::30]:
        depth, color, normals = render(scene, T, K)
        assert depth.dtype == np.float32 and color.dtype == np.uint8 and color.shape == (240, 320, 3)
        v, u = np.nonzero(depth > 0)
        assert len(u) > 0.99 * depth.size                      # closed room: every ray hits
        z = depth[v, u]
        p = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
        pw = p @ T[:3, :3].T + T[:3, 3]
        dists.append(scene.distance(pw))
        # normals: unit, camera frame, facing the camera
        n = normals[v, u]
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
        assert np.all(np.einsum("ij,ij->i", n, p) <= 1e-6)
    d = np.concatenate(dists)
    assert np.median(d) < 1e-3
    assert np.percentile(d, 99) < 5e-3


def test_depth_is_z_depth_not_ray_length(scene: Scene, fast_poses: np.ndarray) -> None:
    K = default_intrinsics(320, 240)
    T = fast_poses[0]
    depth = render(scene, T, K)[0]
    d_cam = np.array([(0 - K.cx) / K.fx, (0 - K.cy) / K.fy, 1.0])
    d_unit = d_cam / np.linalg.norm(d_cam)
    ray = np.concatenate([T[:3, 3], T[:3, :3] @ d_unit]).astype(np.float32)[None]
    ray_len = float(scene.raycaster().cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    z_expected = ray_len / np.linalg.norm(d_cam)
    assert np.linalg.norm(d_cam) > 1.2                      # the corner ray is long: the test can fail
    assert depth[0, 0] == pytest.approx(z_expected, abs=1e-4)
    assert abs(depth[0, 0] - ray_len) > 0.1 * ray_len


def test_texture_has_orb_features(scene: Scene, fast_poses: np.ndarray) -> None:
    K = default_intrinsics(320, 240)
    orb = cv2.ORB_create(nfeatures=1000)
    imgs = [cv2.cvtColor(render(scene, T, K)[1], cv2.COLOR_RGB2GRAY) for T in fast_poses[10:12]]
    kp0, des0 = orb.detectAndCompute(imgs[0], None)
    kp1, des1 = orb.detectAndCompute(imgs[1], None)
    assert len(kp0) > 300 and len(kp1) > 300
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des0, des1)
    p0 = np.float32([kp0[m.queryIdx].pt for m in matches])
    p1 = np.float32([kp1[m.trainIdx].pt for m in matches])
    _, inl = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.999)
    assert inl is not None and int(inl.sum()) > 100


# ---------------------------------------------------------------------- sensor model
@pytest.mark.parametrize("z0", [1.5, 3.0])
def test_noisy_depth_std_matches_formula(z0: float) -> None:
    K = Intrinsics(525.0, 525.0, 159.5, 119.5, 320, 240)
    sc = _plane_scene(z0, 0.0)
    r = render_full(sc, np.eye(4), K)
    assert np.allclose(r.depth, z0, atol=1e-5)
    d, c = apply_sensor("noisy", r.depth, r.color, r.cos_incidence, intrinsics=K, T_world_cam=np.eye(4),
                        seed=5, frame_index=0)
    ok = d > 0
    assert ok.mean() > 0.95
    std = float(np.std(d[ok] - z0))
    expected = float(np.sqrt(depth_sigma(z0) ** 2 + 0.001 ** 2 / 12))    # + 1 mm quantisation
    assert std == pytest.approx(expected, rel=0.2)
    assert abs(float(np.mean(d[ok])) - z0) < 0.002
    # 1 mm quantisation, exact in the 1/5000 m storage
    mm = d[ok].astype(np.float64) * 1000.0
    assert np.allclose(mm, np.round(mm), atol=1e-3)
    assert np.all(np.round(d[ok].astype(np.float64) * 5000).astype(np.int64) % 5 == 0)
    # raw is untouched
    d_raw, _ = apply_sensor("raw", r.depth, r.color, r.cos_incidence, intrinsics=K, T_world_cam=np.eye(4))
    assert d_raw is r.depth


def test_noisy_holes_grow_at_grazing_angles() -> None:
    K = Intrinsics(525.0, 525.0, 159.5, 119.5, 320, 240)
    holes, theta_all, drop_all = [], [], []
    for tilt in (0.0, 45.0, 75.0):
        sc = _plane_scene(2.5, tilt)
        r = render_full(sc, np.eye(4), K)
        seen = r.depth > 0
        assert seen.mean() > 0.5
        d, _ = apply_sensor("noisy", r.depth, r.color, r.cos_incidence, intrinsics=K, T_world_cam=np.eye(4),
                            seed=1, frame_index=0)
        holes.append(float(np.mean(d[seen] == 0)))
        theta_all.append(np.degrees(np.arccos(r.cos_incidence[seen])))
        drop_all.append(d[seen] == 0)
    assert holes[0] < 0.02 and holes[1] < 0.02
    assert holes[2] > holes[1] + 0.2
    th, dr = np.concatenate(theta_all), np.concatenate(drop_all)
    assert dr[th < 65].mean() < 0.02
    assert dr[th > 82].mean() > 0.7


def test_noisy_depth_edges_and_blur(scene: Scene, fast_poses: np.ndarray) -> None:
    # a depth step: holes along the edge
    z = np.full((60, 80), 2.0, np.float32)
    z[:, 40:] = 3.0
    d = noisy_depth(z, np.ones_like(z), np.random.default_rng(0), NoisyParams(random_dropout=0.0))
    assert np.mean(d[:, 39:41] == 0) > 0.6
    assert np.mean(d[:, :35] == 0) < 0.01
    # motion blur: a fast frame loses high-frequency energy, a static one keeps it
    K = default_intrinsics(160, 120)
    i = int(np.argmax(np.linalg.norm(np.diff(fast_poses[:, :3, 3], axis=0), axis=1))) + 1
    r = render_full(scene, fast_poses[i], K)
    kw = dict(intrinsics=K, T_world_cam=fast_poses[i], seed=0, frame_index=i,
              params=NoisyParams(read_noise=0.0, gain_sigma=0.0))
    _, c_fast = apply_sensor("noisy", r.depth, r.color, r.cos_incidence, T_world_neighbor=fast_poses[i - 1],
                             neighbor_dt=-1 / 30, **kw)
    _, c_static = apply_sensor("noisy", r.depth, r.color, r.cos_incidence, T_world_neighbor=fast_poses[i],
                               neighbor_dt=-1 / 30, **kw)

    def sharp(img: np.ndarray) -> float:
        return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())
    assert sharp(c_static) == pytest.approx(sharp(r.color), rel=0.02)
    assert sharp(c_fast) < 0.8 * sharp(r.color)


# ---------------------------------------------------------------------- trajectories
def test_fast_motion_speeds_and_room(scene: Scene, fast_poses: np.ndarray) -> None:
    m = motion_stats(fast_poses, 30.0)
    assert 54 * 0.75 <= m["mean_angular_speed_deg_s"] <= 54 * 1.25
    assert m["mean_linear_speed_m_s"] > 0.8
    rot = make_trajectory("fast_rotation", scene, 90, 30.0, seed=1)
    mr = motion_stats(rot, 30.0)
    assert mr["mean_yaw_rate_deg_s"] >= 90
    assert mr["mean_linear_speed_m_s"] < 0.3
    sm = motion_stats(make_trajectory("smooth", scene, 90, 30.0, seed=1), 30.0)
    assert 10 <= sm["mean_angular_speed_deg_s"] <= 25 and 0.15 <= sm["mean_linear_speed_m_s"] <= 0.45
    sh = make_trajectory("shake", scene, 90, 30.0, seed=1)
    assert motion_stats(sh, 30.0)["max_angular_speed_deg_s"] > 2 * sm["max_angular_speed_deg_s"]


@pytest.mark.parametrize("size", [(3.0, 3.0, 2.5), (4.0, 5.0, 2.7), (10.0, 15.0, 3.0)])
def test_every_motion_stays_inside_the_room(size: tuple[float, float, float]) -> None:
    sc = make_scene(2, size)
    for kind in ("smooth", "fast", "shake", "fast_rotation"):
        P = make_trajectory(kind, sc, 60, 30.0, seed=0)
        assert P.shape == (60, 4, 4)
        R = P[:, :3, :3]
        assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1.0)
        pos = P[:, :3, 3]
        assert np.all(sc.inside_room(pos, margin=0.4)), kind
        assert sc.distance(pos).min() >= 0.4, kind
        # the view looks at content: the optical-axis ray hits geometry at >= 0.5 m
        rays = np.concatenate([pos, R[:, :, 2]], 1).astype(np.float32)
        hit = sc.raycaster().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        assert np.all(np.isfinite(hit)) and hit.min() >= 0.5, kind
        # never pointed at the ceiling
        assert np.all(R[:, 2, 2] < np.sin(np.radians(25))), kind


def test_drop_frames() -> None:
    k = drop_frames(1000, 0.2, seed=3)
    assert k[0] == 0 and np.all(np.diff(k) > 0)
    assert 0.75 < len(k) / 1000 < 0.85
    np.testing.assert_array_equal(k, drop_frames(1000, 0.2, seed=3))
    np.testing.assert_array_equal(drop_frames(np.arange(5, 10), 0.0), np.arange(5, 10))


# ---------------------------------------------------------------------- writer
def _read_list(p: Path) -> list[list[str]]:
    return [ln.split() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def test_generate_sequence_writes_a_tum_folder(tmp_path: Path) -> None:
    out = tmp_path / "seq"
    calls: list[tuple[int, int]] = []
    s = generate_sequence(out, n_frames=12, width=160, height=120, sensor="raw", motion="fast",
                          drop_rate=0.25, seed=2, progress=lambda i, n: calls.append((i, n)))
    assert out.is_dir() and [p.name for p in tmp_path.iterdir()] == ["seq"]      # no tmp folder left
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "calibration.txt", "reference_mesh.ply", "synth.json"):
        assert (out / name).is_file(), name
    n = s["n_written"]
    assert 0 < n < 12 and calls[-1] == (n, n) and len(calls) == n
    assert (out / "rgb.txt").read_text().count("\n#") == 2 and (out / "rgb.txt").read_text().startswith("#")
    rgb, dep = _read_list(out / "rgb.txt"), _read_list(out / "depth.txt")
    assert len(rgb) == len(dep) == n == len(list((out / "rgb").iterdir())) == len(list((out / "depth").iterdir()))
    for (t, f), (t2, f2) in zip(rgb, dep):
        assert t == t2 and f == f"rgb/{t}.png" and f2 == f"depth/{t}.png" and len(t.split(".")[1]) == 6
    gt = np.array([[float(x) for x in r] for r in _read_list(out / "groundtruth.txt")])
    assert gt.shape == (12, 8)
    np.testing.assert_allclose(gt[:, 0], np.round(np.arange(12) / 30.0, 6))
    seq = SyntheticSequence(n_frames=12, width=160, height=120, motion="fast", drop_rate=0.25, seed=2)
    for row, T in zip(gt, seq.poses):
        np.testing.assert_allclose(row[1:4], T[:3, 3], atol=1e-8)
        np.testing.assert_allclose(quat_to_rot(row[4:8]), T[:3, :3], atol=1e-7)
    K = default_intrinsics(160, 120)
    np.testing.assert_allclose([float(x) for x in (out / "calibration.txt").read_text().split()],
                               [K.fx, K.fy, K.cx, K.cy])
    # depth PNG: uint16, depth * 5000, equal to the render
    t0, f0 = rgb[0][0], dep[0][1]
    dpng = cv2.imread(str(out / f0), cv2.IMREAD_UNCHANGED)
    assert dpng.dtype == np.uint16 and dpng.shape == (120, 160)
    i0 = int(round(float(t0) * 30))
    depth, color = seq.render_frame(i0)
    np.testing.assert_allclose(dpng / 5000.0, depth, atol=1.01e-4)
    img = cv2.cvtColor(cv2.imread(str(out / rgb[0][1])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(img, color)
    meta = json.loads((out / "synth.json").read_text())
    assert meta["params"]["motion"] == "fast" and meta["n_written"] == n
    assert meta["motion_stats"]["mean_angular_speed_deg_s"] == pytest.approx(s["motion_stats"]["mean_angular_speed_deg_s"])
    mesh = o3d.io.read_triangle_mesh(str(out / "reference_mesh.ply"))
    assert len(mesh.triangles) == seq.scene.n_triangles
    # an existing folder is refused unless overwrite
    with pytest.raises(DatasetError):
        generate_sequence(out, n_frames=2, width=160, height=120)
    generate_sequence(out, n_frames=2, width=160, height=120, overwrite=True, write_reference_mesh=False)
    assert len(_read_list(out / "rgb.txt")) == 2 and not (out / "reference_mesh.ply").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["seq"]


def test_generate_sequence_crash_leaves_nothing(tmp_path: Path) -> None:
    def boom(i: int, n: int) -> None:
        if i == 2:
            raise RuntimeError("crash")
    with pytest.raises(RuntimeError):
        generate_sequence(tmp_path / "seq", n_frames=4, width=80, height=60, progress=boom)
    assert list(tmp_path.iterdir()) == []


def test_sequence_frames_and_bad_arguments() -> None:
    seq = SyntheticSequence(n_frames=3, width=80, height=60, motion="smooth")
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2] and frames[1].timestamp == pytest.approx(1 / 30, abs=1e-6)
    assert frames[0].valid_ratio > 0.99 and frames[0].intrinsics.width == 80
    with pytest.raises(ValueError):
        SyntheticSequence(motion="teleport")
    with pytest.raises(ValueError):
        SyntheticSequence(sensor="lidar")
    with pytest.raises(ValueError):
        make_scene(0, (1.0, 1.0, 1.0))
    assert make_se3(np.eye(3), np.zeros(3)).shape == (4, 4)


# ---------------------------------------------------------------------- multi-room scenes (issue #19)
@pytest.fixture(scope="module")
def rooms():
    from profusion_live.synth.rooms import make_rooms

    return make_rooms(0, (5.0, 5.0))


@pytest.fixture(scope="module")
def walk_poses(rooms: Scene) -> np.ndarray:
    from profusion_live.synth.trajectory import walk_frames

    return make_trajectory("walk", rooms, walk_frames(rooms, seed=0, speed=1.0), 30.0, seed=0)


def _first_hit(sc: Scene, a: np.ndarray, b: np.ndarray) -> float:
    """Distance along the segment a -> b to the first surface (inf: none before b)."""
    d = b - a
    L = float(np.linalg.norm(d))
    ray = np.concatenate([a, d / L]).astype(np.float32)[None]
    t = float(sc.raycaster().cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    return t if t < L else float("inf")


def test_rooms_are_connected_through_open_doors(rooms: Scene) -> None:
    L = rooms.layout
    assert L is not None and L.n_rooms == 4 and rooms.size[:2] == (5.0, 5.0)
    nb = L.neighbours()
    seen, todo = {L.order[0]}, [L.order[0]]
    while todo:                                             # every room reachable through doors
        for q in nb[todo.pop()] - seen:
            seen.add(q)
            todo.append(q)
    assert seen == set(range(L.n_rooms))
    assert all(L.order[k + 1] in nb[L.order[k]] for k in range(L.n_rooms - 1))   # the snake is walkable
    for d in L.doors:                                       # the mesh is open at each door, closed beside it
        n = np.zeros(3)
        n[d.axis] = 1.0
        c = np.array([*d.centre, 1.0])
        assert _first_hit(rooms, c - 0.5 * n, c + 0.5 * n) == float("inf")
        side = np.zeros(3)
        side[1 - d.axis] = d.width / 2 + 0.05
        for sgn in (-1, 1):
            assert _first_hit(rooms, c + sgn * side - 0.5 * n, c + sgn * side + 0.5 * n) < 0.5
        above = c + np.array([0.0, 0.0, d.height - c[2] + 0.1])
        assert _first_hit(rooms, above - 0.5 * n, above + 0.5 * n) < 0.5             # lintel
    # rooms without a door between them are walled off
    for r in range(L.n_rooms):
        for q in range(L.n_rooms):
            if q > r and q not in nb[r]:
                a = np.array([*(0.5 * sum(L.room_rect(r))), 1.0])
                b = np.array([*(0.5 * sum(L.room_rect(q))), 1.0])
                assert _first_hit(rooms, a, b) < np.linalg.norm(b - a)


def test_walk_visits_every_room_in_free_space(rooms: Scene, walk_poses: np.ndarray) -> None:
    L = rooms.layout
    P = walk_poses
    pos, R = P[:, :3, 3], P[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
    visited = L.room_of(pos[:, :2])
    assert list(dict.fromkeys(visited.tolist())) == list(L.order)    # every room, in the snake order
    assert rooms.distance(pos).min() >= rooms.clearance            # never in or near a wall or furniture
    assert np.all(rooms.inside_room(pos, margin=rooms.clearance))
    assert np.all((pos[:, 2] > 1.2) & (pos[:, 2] < 1.7))
    m = motion_stats(P, 30.0)
    assert 0.8 <= m["mean_linear_speed_m_s"] <= 1.05 and m["max_linear_speed_m_s"] <= 1.1
    assert 10 <= m["mean_angular_speed_deg_s"] <= 40 and m["max_rotation_per_frame_deg"] < 4
    # the view holds content: the optical axis meets geometry >= 0.8 m away, never the ceiling
    rays = np.concatenate([pos, R[:, :, 2]], 1).astype(np.float32)
    ans = rooms.raycaster().cast_rays(o3d.core.Tensor(rays))
    hit = ans["t_hit"].numpy()
    assert np.all(np.isfinite(hit)) and hit.min() >= 0.8
    assert np.all(R[:, 2, 2] < np.sin(np.radians(25)))


def test_rooms_frames_render_valid_textured_depth(rooms: Scene, walk_poses: np.ndarray) -> None:
    K = default_intrinsics(320, 240)
    for T in walk_poses[::60]:
        r = render_full(rooms, T, K)
        assert np.mean(r.depth > 0) > 0.99                   # a closed storey: every ray hits
        v, u = np.nonzero(r.depth > 0)
        z = r.depth[v, u]
        p = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1) @ T[:3, :3].T + T[:3, 3]
        assert np.percentile(rooms.distance(p), 99) < 2e-3      # depth lies on the mesh
        assert z.max() < 8.0 and float(r.color.std()) > 15      # within range; textured and lit
        gray = cv2.cvtColor(r.color, cv2.COLOR_RGB2GRAY)
        assert len(cv2.ORB_create(1000).detect(gray, None)) > 200
    # each room is lit by its own light: a point sees only its room's light
    own = rooms.light_index(rooms.lights)
    np.testing.assert_array_equal(own, np.arange(len(rooms.lights)))


def test_rooms_and_walk_are_deterministic_by_seed() -> None:
    from profusion_live.synth.rooms import make_rooms

    a, b, c = make_rooms(3, (5.0, 5.0)), make_rooms(3, (5.0, 5.0)), make_rooms(4, (5.0, 5.0))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.triangle_surface, b.triangle_surface)
    assert a.layout == b.layout and a.layout != c.layout
    pa, pb = make_trajectory("walk", a, 50, seed=1), make_trajectory("walk", b, 50, seed=1)
    np.testing.assert_array_equal(pa, pb)
    assert not np.allclose(pa, make_trajectory("walk", a, 50, seed=2))
    ra, rb = render_full(a, pa[10], SMALL), render_full(b, pb[10], SMALL)
    assert ra.depth.tobytes() == rb.depth.tobytes() and ra.color.tobytes() == rb.color.tobytes()
    big = make_rooms(0, (20.0, 20.0))                          # the benchmark storey: 3 x 3 rooms
    assert big.layout.n_rooms == 9 and big.size[:2] == (20.0, 20.0)


def test_rooms_bad_arguments_and_cli(tmp_path: Path) -> None:
    from profusion_live.cli.main import main
    from profusion_live.synth.rooms import make_rooms

    with pytest.raises(ValueError, match="too small"):
        make_rooms(0, (4.0, 4.0), (3, 3))
    with pytest.raises(ValueError, match="multi-room"):
        make_trajectory("walk", make_scene(0, (4.0, 5.0, 2.7)), 10)
    assert main(["synth", str(tmp_path / "w"), "--scene", "rooms", "--extent", "5", "5", "--frames", "6",
                 "--width", "80", "--height", "60"]) == 0
    meta = json.loads((tmp_path / "w" / "synth.json").read_text())
    assert meta["params"]["motion"] == "walk" and meta["n_written"] == 6
    assert meta["scene"]["layout"]["rooms"] == [2, 2] and len(meta["scene"]["layout"]["doors"]) >= 3
    assert main(["synth", str(tmp_path / "x"), "--motion", "walk"]) == 1
    assert not (tmp_path / "x").exists()
