"""Mesh extraction from an analytic sphere TSDF, observed only on the camera's side, and PLY output."""
from __future__ import annotations

import numpy as np
import pytest

from profusion_live.fusion.mesh import Mesh, extract_mesh, write_ply

VOX = 0.01
N = 64
R = 0.30
ORIGIN = np.array([-0.1, 0.2, 1.0])  # world position of voxel (0,0,0)'s corner
CENTRE = ORIGIN + N * VOX / 2
TRUNC = 0.04


def _color_field(p: np.ndarray) -> np.ndarray:
    """A linear RGB field over the crop (trilinear interpolation reproduces it exactly)."""
    q = (p - ORIGIN) / (N * VOX)
    return np.stack([255 * q[..., 0], 255 * q[..., 1], 60 + 120 * q[..., 2]], -1)


def _sphere_volume(dtype=np.float32):
    idx = np.stack(np.meshgrid(*(np.arange(N),) * 3, indexing="ij"), -1)
    centres = ORIGIN + (idx + 0.5) * VOX
    sdf = np.linalg.norm(centres - CENTRE, axis=-1) - R  # > 0 outside = free space
    # camera looks along +z from z < CENTRE_z: it sees the half with z below the centre, and voxels
    # more than one truncation behind the surface are never updated
    observed = (centres[..., 2] < CENTRE[2]) & (sdf >= -TRUNC)
    tsdf = np.ones((N, N, N), dtype=dtype)  # unobserved: +1
    tsdf[observed] = np.clip(sdf[observed] / TRUNC, -1, 1)
    weight = np.where(observed, 7, 0).astype(np.uint8)
    color = np.zeros((N, N, N, 3), np.uint8)
    color[observed] = np.clip(np.rint(_color_field(centres[observed])), 0, 255).astype(np.uint8)
    return tsdf, weight, color


@pytest.fixture(scope="module")
def sphere():
    tsdf, weight, color = _sphere_volume()
    return tsdf, weight, color, extract_mesh(tsdf, weight, color, ORIGIN, VOX)


def test_sphere_vertices_on_surface_and_observed_side(sphere):
    tsdf, weight, color, mesh = sphere
    assert not mesh.is_empty
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32 and mesh.colors.dtype == np.uint8
    assert len(mesh.faces) > 3000
    r = np.linalg.norm(mesh.vertices.astype(np.float64) - CENTRE, axis=1)
    assert np.max(np.abs(r - R)) < 0.5 * VOX
    # nothing in the unobserved half (the last observed voxel centre row is half a voxel below the centre)
    assert mesh.vertices[:, 2].max() <= CENTRE[2] - 0.5 * VOX + 1e-5
    # a good share of the hemisphere is covered
    assert mesh.vertices[:, 2].min() < CENTRE[2] - 0.95 * R


def test_no_face_touches_unobserved_voxel(sphere):
    tsdf, weight, color, mesh = sphere
    cen = mesh.vertices[mesh.faces].astype(np.float64).mean(1)
    cube = np.floor((cen - ORIGIN) / VOX - 0.5).astype(int)  # lower corner voxel of the cube holding the face
    assert cube.min() >= 0 and cube.max() <= N - 2
    for d in np.ndindex(2, 2, 2):
        c = cube + np.array(d)
        assert np.all(weight[c[:, 0], c[:, 1], c[:, 2]] > 0)
    # and every vertex lies between observed voxel centres
    vi = (mesh.vertices.astype(np.float64) - ORIGIN) / VOX - 0.5
    for lo_hi in (np.floor(vi + 1e-4), np.ceil(vi - 1e-4)):
        ii = np.clip(lo_hi.astype(int), 0, N - 1)
        assert np.all(weight[ii[:, 0], ii[:, 1], ii[:, 2]] > 0)


def test_unmasked_marching_cubes_would_build_a_wall():
    """Guards the premise of the mask: without it the +1 of unobserved space makes a fake cap."""
    from skimage.measure import marching_cubes

    tsdf, weight, _ = _sphere_volume()
    verts, _, _, _ = marching_cubes(tsdf, 0.0)
    r = np.linalg.norm(ORIGIN + (verts + 0.5) * VOX - CENTRE, axis=1)
    assert np.max(np.abs(r - R)) > 2 * VOX  # a rim wall across the truncation band


def test_faces_point_to_free_side(sphere):
    *_, mesh = sphere
    n = mesh.face_normals()
    cen = mesh.vertices[mesh.faces].astype(np.float64).mean(1)
    radial = (cen - CENTRE) / np.linalg.norm(cen - CENTRE, axis=1, keepdims=True)
    assert np.mean(np.sum(n * radial, axis=1)) > 0.9


def test_no_degenerate_faces(sphere):
    *_, mesh = sphere
    f = mesh.faces
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    area2 = np.linalg.norm(np.cross(*(mesh.vertices[f[:, k]] - mesh.vertices[f[:, 0]] for k in (1, 2))), axis=1)
    assert area2.min() > 0
    assert f.min() >= 0 and f.max() < len(mesh.vertices)
    assert len(np.unique(f)) == len(mesh.vertices)  # no unreferenced vertex


def test_colors_interpolated(sphere):
    *_, mesh = sphere
    expect = _color_field(mesh.vertices.astype(np.float64))
    err = np.abs(mesh.colors.astype(np.float64) - expect)
    assert err.max() <= 1.5  # two rounding steps
    assert mesh.colors[:, 0].std() > 20  # not a constant


def test_float16_and_min_weight():
    tsdf, weight, color = _sphere_volume(np.float16)
    m16 = extract_mesh(tsdf, weight, color, ORIGIN, VOX)
    assert not m16.is_empty
    r = np.linalg.norm(m16.vertices - CENTRE, axis=1)
    assert np.max(np.abs(r - R)) < 0.5 * VOX
    # raise min_weight above the weights of the x < centre half: only the other quarter remains
    w = weight.copy()
    xs = ORIGIN[0] + (np.arange(N) + 0.5) * VOX
    w[xs < CENTRE[0]] = np.minimum(w[xs < CENTRE[0]], 3)
    mq = extract_mesh(tsdf, w, color, ORIGIN, VOX, min_weight=5)
    assert not mq.is_empty and len(mq.faces) < 0.6 * len(m16.faces)
    assert mq.vertices[:, 0].min() >= CENTRE[0] - 1e-5


def test_empty_inputs():
    z = np.ones((8, 8, 8), np.float32)
    w0 = np.zeros((8, 8, 8), np.uint8)
    c = np.zeros((8, 8, 8, 3), np.uint8)
    for m in (
        extract_mesh(z, w0, c, np.zeros(3), VOX),  # all unobserved
        extract_mesh(z, w0 + 1, c, np.zeros(3), VOX),  # observed, all free
        extract_mesh(np.ones((0, 4, 4), np.float32), np.zeros((0, 4, 4), np.uint8), None, np.zeros(3), VOX),
        extract_mesh(np.ones((1, 4, 4), np.float32), np.ones((1, 4, 4), np.uint8), None, np.zeros(3), VOX),
    ):
        assert isinstance(m, Mesh) and m.is_empty
        assert m.vertices.shape == (0, 3) and m.faces.shape == (0, 3)
    # a zero crossing whose cubes each touch an unobserved voxel gives nothing either
    t = np.ones((8, 8, 8), np.float32)
    t[:, :, 4:] = -0.5
    w = np.zeros((8, 8, 8), np.uint8)
    w[::2] = 1  # every other x slab unobserved
    assert extract_mesh(t, w, None, np.zeros(3), VOX).is_empty


def test_ply_round_trip_open3d(sphere, tmp_path):
    from profusion_live.util import import_open3d

    o3d = import_open3d()
    *_, mesh = sphere
    p = tmp_path / "mesh.ply"
    p.write_bytes(b"old content")
    write_ply(p, mesh, chunk=97)  # written 97 vertices / faces at a time: the bytes of one piece
    assert not (tmp_path / "mesh.ply.tmp").exists()
    assert len(mesh.faces) > 10 * 97
    write_ply(tmp_path / "whole.ply", mesh, chunk=len(mesh.faces))
    assert p.read_bytes() == (tmp_path / "whole.ply").read_bytes()
    m = o3d.io.read_triangle_mesh(str(p))
    assert len(m.vertices) == len(mesh.vertices)
    assert np.array_equal(np.asarray(m.triangles), mesh.faces)
    np.testing.assert_allclose(np.asarray(m.vertices), mesh.vertices, atol=1e-6)
    assert m.has_vertex_colors()
    cols = np.rint(np.asarray(m.vertex_colors) * 255).astype(np.uint8)
    assert np.array_equal(cols, mesh.colors)


def test_ply_empty_mesh(tmp_path):
    p = tmp_path / "empty.ply"
    write_ply(p, Mesh.empty())
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
