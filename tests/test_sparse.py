"""Sparse TSDF volumes (brick pool + brick table): kernels vs the dense grid and the torch reference, allocation
on integration, window growth, memory cap, save/load, meshes and snapshots over allocated bricks only."""
from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from test_ops import (
    TUM_INTR,
    backproject,
    compare_fitness,
    f32,
    load_tum,
    make_pose,
    random_particles,
    random_ro_workload,
    tum_volume,
)
from test_refine import K, render, room_poses

from profusion_live import ops
from profusion_live.errors import ConfigError, ProfusionError
from profusion_live.fusion.mesh import extract_mesh
from profusion_live.fusion.volume import TSDFVolume, VolumeFullError
from profusion_live.ops import _reference as ref
from profusion_live.pipeline.live import MapSnapshot

LEVELS = ops.simd_levels()
needs_ext = pytest.mark.usefixtures("kernels")  # skips without profusion_live._C (fails with CI=true)
VS = 1.0 / 32  # exactly representable voxel size: window origins moved by whole bricks stay exact in float32


def to_sparse(tsdf: torch.Tensor, dims, keep: torch.Tensor, gen: torch.Generator):
    """A sparse copy of a dense grid: bricks where ``keep`` get pool slots in random order (slot 0 empty);
    returns (dense grid with the other bricks reset to unobserved, pool tsdf, table)."""
    nb = dims[0] * dims[1] * dims[2] // 512
    dense = tsdf.clone()
    dense[: nb * 512].view(nb, 512)[~keep] = 1.0
    ids = torch.nonzero(keep).flatten()
    perm = ids[torch.randperm(len(ids), generator=gen)]
    table = torch.zeros(nb, dtype=torch.int32)
    table[perm] = torch.arange(1, len(perm) + 1, dtype=torch.int32)
    pool = torch.ones((len(perm) + 1) * 512 + 16, dtype=torch.float16)
    pool[512: (len(perm) + 1) * 512].view(-1, 512)[:] = dense[: nb * 512].view(nb, 512)[perm]
    return dense, pool, table


# ----------------------------------------------------------------------------------------------- kernels
@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_ro_fitness_sparse_equals_dense_and_reference(level):
    """A random grid with 40 % of its bricks unallocated: the sparse kernel returns exactly the dense kernel's
    sums and counts on the equivalent dense grid (unallocated = +1), and matches the reference on the pool."""
    gen = torch.Generator().manual_seed(7)
    dims = (64, 48, 80)
    nvox = dims[0] * dims[1] * dims[2]
    tsdf = (torch.rand(nvox + 16, generator=gen) * 2 - 1).half()
    keep = torch.rand(nvox // 512, generator=gen) < 0.6
    dense, pool, table = to_sparse(tsdf, dims, keep, gen)
    N = 1203
    geom, pts, pose, ref_cw, intr, parts = random_ro_workload(N, 517, gen)
    for scale in (f32([0.5, 0.5, 0.5, 0.4, 0.4, 0.4]), f32([0.01] * 6)):  # edge points, then mostly inner points
        sd, cd = ops.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), dense, dims, geom, simd=level)
        ss, cs = ops.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), pool, dims, geom, simd=level,
                                table=table)
        assert torch.equal(cd, cs) and torch.equal(sd, ss)
        sr, cr = ref.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), pool, dims, geom, table=table)
        sr_d, cr_d = ref.ro_fitness(pts, parts, scale, pose, ref_cw, intr, (640, 480), dense, dims, geom)
        assert torch.equal(cr, cr_d) and torch.equal(sr, sr_d)
        compare_fitness(ss, cs, sr, cr, N)
        assert 0.05 < float(cr.float().mean()) / N < 1.0


@needs_ext
@pytest.mark.parametrize("level", LEVELS)
def test_lookups_in_unallocated_bricks_read_unobserved(level):
    """An empty sparse volume (every brick on slot 0): each kept point reads |tsdf| = 1, refinement keeps none."""
    dims = (64, 64, 64)
    pool = torch.ones(512 + 16, dtype=torch.float16)
    table = torch.zeros(dims[0] * dims[1] * dims[2] // 512, dtype=torch.int32)
    geom = f32([-1.0, -1.0, 0.0, 0.03125])
    gen = torch.Generator().manual_seed(2)
    pts = torch.stack([torch.rand(500, generator=gen) - 0.5, torch.rand(500, generator=gen) - 0.5,
                       torch.rand(500, generator=gen) + 0.2], 1)
    parts = random_particles(64, gen)
    eye = f32(np.eye(4))
    s, c = ops.ro_fitness(pts, parts, f32([0.05] * 6), eye, eye, f32([300.0, 300.0, 320.0, 240.0]), (640, 480),
                          pool, dims, geom, simd=level, table=table)
    assert int(c.min()) > 0 and torch.equal(s, c.float())
    acc = ops.refine_accumulate(pts, np.eye(4), pool, dims, geom, 0.1, simd=level, table=table)
    assert acc.n == 0


@needs_ext
def test_integrate_and_refine_through_the_table():
    """Integration into pool slots (marked, allocated in random order, integrated with ``bricks``) gives the dense
    grid's voxels brick for brick, kernel and reference; refinement terms and RO iterations equal the dense ones."""
    frames = load_tum(4)
    dims, geom = tum_volume(frames[0][2])
    intr = f32(TUM_INTR)
    nvox = dims[0] * dims[1] * dims[2]
    nb = nvox // 512
    dense = (torch.ones(nvox + 16, dtype=torch.float16), torch.zeros(nvox, dtype=torch.uint8),
             torch.zeros(nvox, 3, dtype=torch.uint8))
    cap = 4000
    pools = [(torch.ones(cap * 512 + 16, dtype=torch.float16), torch.zeros(cap * 512, dtype=torch.uint8),
              torch.zeros(cap * 512, 3, dtype=torch.uint8)) for _ in range(2)]
    table = torch.zeros(nb, dtype=torch.int32)
    gen = torch.Generator().manual_seed(4)
    used = 1
    for depth, color, T in frames[:3]:
        cw = f32(np.linalg.inv(T))
        td = ops.integrate(depth, color, intr, cw, *dense, dims, geom, 0.06, 40, 4.0, 2)
        marked = ops.integrate_mark(depth, intr, cw, dims, geom, 0.06, 4.0, 2)
        assert torch.equal(marked, td)
        assert torch.equal(ref.integrate_mark(depth, intr, cw, dims, geom, 0.06, 4.0, 2), td)
        new = marked[table[marked] == 0]
        new = new[torch.randperm(len(new), generator=gen)]
        table[new] = torch.arange(used, used + len(new), dtype=torch.int32)
        used += len(new)
        assert used <= cap
        tk = ops.integrate(depth, color, intr, cw, *pools[0], dims, geom, 0.06, 40, 4.0, 2, table=table,
                           bricks=marked)
        tr = ref.integrate(depth, color, intr, cw, *pools[1], dims, geom, 0.06, 40, 4.0, 2, table=table,
                           bricks=marked)
        assert torch.equal(tk, td) and torch.equal(tr, td)
    ids = torch.nonzero(table).flatten()
    sl = table[ids].long()
    assert torch.equal(pools[0][0][: cap * 512].view(cap, 512)[sl], dense[0][:nvox].view(nb, 512)[ids])
    assert torch.equal(pools[0][1].view(cap, 512)[sl], dense[1].view(nb, 512)[ids])
    assert torch.equal(pools[0][2].view(cap, 512, 3)[sl], dense[2].view(nb, 512, 3)[ids])
    assert torch.equal(pools[1][1].view(cap, 512)[sl], dense[1].view(nb, 512)[ids])
    assert float((pools[1][0][: cap * 512].view(cap, 512)[sl].float() - pools[0][0][: cap * 512].view(cap, 512)[sl]
                  .float()).abs().max()) <= 2e-3
    assert bool((pools[0][1][:512] == 0).all()) and bool((pools[0][0][:512] == 1).all())  # slot 0 never written
    # reads: refinement terms and a full RO iteration
    depth, _, T = frames[3]
    pts = backproject(depth, 8)
    pose = np.asarray(T, np.float64) @ make_pose([0.01, -0.01, 0.005], [0.02, 0.0, -0.01])
    for level in LEVELS:
        a_d = ops.refine_accumulate(pts, pose, dense[0], dims, geom, 0.06, simd=level)
        a_s = ops.refine_accumulate(pts, pose, pools[0][0], dims, geom, 0.06, simd=level, table=table)
        assert a_d.n > 100 and a_d.n == a_s.n and a_d.cost == a_s.cost
        assert np.array_equal(a_d.H, a_s.H) and np.array_equal(a_d.g, a_s.g)
    a_r = ref.refine_accumulate(pts, pose, pools[0][0], dims, geom, 0.06, 0.01, table=table)
    a_k = ops.refine_accumulate(pts, pose, dense[0], dims, geom, 0.06, simd=0)
    assert a_r.n == a_k.n
    np.testing.assert_allclose(a_r.H, a_k.H, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(a_r.g, a_k.g, rtol=1e-4, atol=1e-6)
    parts = random_particles(1024, gen)
    ref_cw = f32(np.linalg.inv(frames[2][2]))
    got_d = ops.ro_step(pts, parts, np.full(6, 0.03), pose, ref_cw, intr, (640, 480), dense[0], dims, geom, 200)
    got_s = ops.ro_step(pts, parts, np.full(6, 0.03), pose, ref_cw, intr, (640, 480), pools[0][0], dims, geom,
                        200, table=table)
    assert got_d.ok and np.array_equal(got_d.pose, got_s.pose) and got_d.fit == got_s.fit


# ----------------------------------------------------------------------------------------------- the volume
def _room_volume(sparse: bool, **kw) -> TSDFVolume:
    return TSDFVolume((112, 80, 120), VS, np.array([-0.0625, -0.0625, -0.0625]), trunc=0.1, depth_max=6.0,
                      sparse=sparse, **kw)


@pytest.fixture(scope="module")
def fused():
    """The analytic room fused into a dense grid and a sparse volume of the same (fixed) window."""
    vd, vs = _room_volume(False), _room_volume(True, grow=False)
    for i, T in enumerate(room_poses()):
        col = np.random.default_rng(i).integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
        vd.integrate(render(T), col, K, T)
        vs.integrate(render(T), col, K, T)
    return vd, vs


@needs_ext
def test_sparse_volume_allocates_what_integration_touches(fused):
    vd, vs = fused
    assert np.array_equal(vd.touched, vs.touched)
    ids = np.flatnonzero(vd.touched)
    assert vs.n_allocated == len(ids) > 100
    for a, b in zip(vd.bricks(ids), vs.bricks(ids)):
        assert np.array_equal(a, b)
    assert vs.capacity >= vs.n_slots == len(ids) + 1 and vs.n_allocated < 0.5 * vd.n_bricks
    assert vs.memory_bytes == vs.capacity * 512 * 6 + vs.n_bricks * 5  # pool + table and touched flags
    # reading bricks that were never touched: the empty brick
    free = np.flatnonzero(~vs.touched)[:5]
    t, w, c = vs.bricks(free)
    assert np.all(t == 1) and np.all(w == 0) and np.all(c == 0)
    i = np.array([0, 5, 100]), np.array([0, 7, 70]), np.array([0, 9, 110])
    assert np.array_equal(vd.weight.numpy()[vd.voxel_index(*i)], vs.weight.numpy()[vs.voxel_index(*i)])


@needs_ext
def test_mesh_and_snapshot_over_allocated_bricks_equal_dense(fused):
    vd, vs = fused
    md = vd.extract_mesh()
    assert len(md.faces) > 1000
    ms = vs.extract_mesh(max_crop_voxels=0)  # block by block over the allocated bricks

    from scipy.spatial import cKDTree
    assert len(ms.faces) == len(md.faces) and len(ms.vertices) == len(md.vertices)
    dist, vmap = cKDTree(md.vertices.astype(np.float64)).query(ms.vertices.astype(np.float64))
    assert float(dist.max()) < 1e-5 and len(np.unique(vmap)) == len(vmap)  # the same vertices (float32 rounding)
    fs, fd = np.sort(vmap[ms.faces], axis=1), np.sort(md.faces, axis=1)
    assert np.array_equal(fs[np.lexsort(fs.T[::-1])], fd[np.lexsort(fd.T[::-1])])  # the same faces
    np.testing.assert_allclose(ms.face_normals().sum(0), md.face_normals().sum(0), atol=1e-2)  # same winding
    assert len(ms.vertices) == len(md.vertices)
    sd, ss = MapSnapshot.of(vd, 6, np.eye(4)), MapSnapshot.of(vs, 6, np.eye(4))
    assert np.array_equal(sd.brick_coords, ss.brick_coords) and np.array_equal(sd.tsdf, ss.tsdf)
    pd, ps = sd.points(), ss.points()
    assert np.array_equal(pd[0], ps[0]) and len(pd[0]) > 1000
    assert len(ss.mesh().faces) == len(md.faces)


@needs_ext
def test_window_growth_preserves_content():
    """A sparse volume whose window starts small and grows as the frames leave it holds exactly the bricks of
    one whose window covers the whole room from the start."""
    poses = room_poses()
    big = TSDFVolume((160, 128, 160), VS, np.array([-0.453125] * 3), trunc=0.1, depth_max=6.0, sparse=True,
                     grow=False)
    small = TSDFVolume((32, 32, 32), VS, np.array([1.296875, 1.046875, 0.546875]), trunc=0.1, depth_max=6.0,
                       sparse=True)
    for i, T in enumerate(poses):
        col = np.random.default_rng(i).integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
        big.integrate(render(T), col, K, T)
        small.integrate(render(T), col, K, T)
    assert small.dims != (32, 32, 32) and np.any(small.brick_offset < 0)
    assert small.n_allocated == big.n_allocated > 100
    shift = np.rint((small.anchor - big.anchor) / (8 * VS)).astype(np.int64)
    ids_s, ids_b = np.flatnonzero(small.touched), np.flatnonzero(big.touched)
    cs, cb = small.brick_coords(ids_s) + shift, big.brick_coords(ids_b)
    os_, ob = np.lexsort(cs.T[::-1]), np.lexsort(cb.T[::-1])
    assert np.array_equal(cs[os_], cb[ob])
    for a, b in zip(small.bricks(ids_s), big.bricks(ids_b)):
        assert np.array_equal(a[os_], b[ob])
    # RO reads the same through both windows
    fp_pts = torch.from_numpy(np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 20), np.linspace(-0.4, 0.4, 15), [1.5]),
                                       -1).reshape(-1, 3).astype(np.float32))
    T = poses[-1]
    parts = random_particles(256, torch.Generator().manual_seed(1))
    args = (parts, f32([0.02] * 6), f32(T), f32(np.linalg.inv(T)), f32(K.as_tuple()), (640, 480))
    s1, c1 = ops.ro_fitness(fp_pts, *args, small.tsdf, small.dims, small.geom, table=small.table)
    s2, c2 = ops.ro_fitness(fp_pts, *args, big.tsdf, big.dims, big.geom, table=big.table)
    assert torch.equal(c1, c2) and int(c1[0]) > 100
    assert float((s1 - s2).abs().max()) <= 1e-3 * float(s2.abs().max())


@needs_ext
def test_memory_cap_is_one_clear_error():
    # 8 mm voxels: the room needs far more bricks than the first pool chunk (4096 slots, 12 MiB) that the cap allows
    v = TSDFVolume((64, 64, 64), 1 / 128, np.array([1.5, 1.1, 0.5]), trunc=0.03, depth_max=6.0, sparse=True,
                   max_memory=16 * 2**20)
    with pytest.raises(VolumeFullError, match="memory cap") as e:
        for T in room_poses():
            v.integrate(render(T), None, K, T)
    assert isinstance(e.value, ConfigError) and "\n" not in str(e.value) and "volume.max_memory" in str(e.value)
    assert v.memory_bytes <= 16 * 2**20


@needs_ext
def test_save_load_sparse_and_old_dense_files(fused, tmp_path):
    vd, vs = fused
    vs.save(tmp_path / "s.npz")
    back = TSDFVolume.load(tmp_path / "s.npz")
    assert back.sparse and np.array_equal(back.touched, vs.touched)
    ids = np.flatnonzero(vs.touched)
    for a, b in zip(back.bricks(ids), vs.bricks(ids)):
        assert np.array_equal(a, b)
    as_dense = TSDFVolume.load(tmp_path / "s.npz", sparse=False)
    assert not as_dense.sparse and np.array_equal(as_dense.weight.numpy(), vd.weight.numpy())
    # an old (v1) file: dense brick ids
    t, w, c = vd.bricks(ids)
    buf = io.BytesIO()
    np.savez_compressed(buf, format="profusion-tsdf-v1", dims=np.array(vd.dims), voxel_size=vd.voxel_size,
                        origin=vd.origin, trunc=vd.trunc, max_weight=vd.max_weight, depth_max=vd.depth_max,
                        bricks=ids, tsdf=t, weight=w, rgb=c)
    (tmp_path / "v1.npz").write_bytes(buf.getvalue())
    old = TSDFVolume.load(tmp_path / "v1.npz", sparse=True)
    assert old.sparse and old.n_allocated == len(ids)
    assert np.array_equal(old.bricks(ids)[0], t)
    m_old, m_new = old.extract_mesh(), vd.extract_mesh()
    assert len(m_old.faces) == len(m_new.faces)
    (tmp_path / "bad.npz").write_bytes(buf.getvalue()[:1000])
    with pytest.raises(ProfusionError, match="not a readable"):
        TSDFVolume.load(tmp_path / "bad.npz")


def test_dense_volume_cannot_grow():
    with pytest.raises(ConfigError, match="sparse"):
        TSDFVolume((16, 16, 16), 0.05, np.zeros(3), trunc=0.1, grow=True)


def test_extract_mesh_dense_crop_helper_matches():
    """extract_mesh of a crop built from bricks equals the crop itself (dense_from_bricks round trip)."""
    from profusion_live.fusion.volume import dense_from_bricks
    rng = np.random.default_rng(0)
    t = rng.uniform(-1, 1, (16, 8, 24)).astype(np.float32)
    w = np.ones_like(t, dtype=np.uint8)
    c = rng.integers(0, 255, (16, 8, 24, 3), dtype=np.uint8)
    bricks = t.reshape(2, 8, 1, 8, 3, 8).transpose(0, 2, 4, 1, 3, 5).reshape(6, 512)
    wb = w.reshape(2, 8, 1, 8, 3, 8).transpose(0, 2, 4, 1, 3, 5).reshape(6, 512)
    cb = c.reshape(2, 8, 1, 8, 3, 8, 3).transpose(0, 2, 4, 1, 3, 5, 6).reshape(6, 512, 3)
    tt, ww, cc, o = dense_from_bricks(np.arange(6), bricks, wb, cb, (2, 1, 3), np.zeros(3), 0.1,
                                      np.zeros(3, np.int64), np.array([2, 1, 3]))
    assert np.array_equal(tt, t) and np.array_equal(cc, c)
    m1, m2 = extract_mesh(tt, ww, cc, o, 0.1), extract_mesh(t, w, c, np.zeros(3), 0.1)
    assert np.array_equal(m1.faces, m2.faces)


@needs_ext
def test_spill_evicts_far_bricks_to_disk_and_brings_them_back(tmp_path):
    """With --spill, a volume at its memory cap moves the bricks farthest from the camera to disk and loads them
    back when a frame touches them again: in the end it holds exactly the bricks of an uncapped volume."""
    poses = room_poses() + room_poses()[::-1]  # walk there and back: evicted bricks are touched again
    kw = dict(trunc=0.03, depth_max=6.0, sparse=True)
    free = TSDFVolume((64, 64, 64), 1 / 128, np.array([1.5, 1.1, 0.5]), **kw)
    capped = TSDFVolume((64, 64, 64), 1 / 128, np.array([1.5, 1.1, 0.5]), max_memory=20 * 2**20,
                        spill=tmp_path / "spill", **kw)
    for T in poses:
        free.integrate(render(T), None, K, T)
        capped.integrate(render(T), None, K, T)
        assert capped.memory_bytes <= 20 * 2**20
    assert capped._spill_files and free.n_allocated * 512 * 6 > 20 * 2**20
    a, b = free.all_bricks(), capped.all_bricks()
    oa, ob = np.lexsort(a[0].T[::-1]), np.lexsort(b[0].T[::-1])
    for x, y in zip(a, b):
        assert np.array_equal(x[oa], y[ob])
    capped.save(tmp_path / "v.npz")
    back = TSDFVolume.load(tmp_path / "v.npz")
    assert back.n_allocated == len(a[0])


@needs_ext
def test_weighted_fusion_and_deintegration_on_a_sparse_volume():
    """integrate_ex through the table: weighted fusion and de-integration give the dense grid's bricks exactly."""
    vd = _room_volume(False, weighting="depth")
    vs = _room_volume(True, grow=False, weighting="depth")
    poses = room_poses(3)
    for v in (vd, vs):
        for T in poses:
            v.integrate(render(T), None, K, T)
        v.deintegrate(render(poses[1]), None, K, poses[1])
    ids = np.flatnonzero(vd.touched)
    assert np.array_equal(vd.touched, vs.touched) and len(ids) > 100
    for a, b in zip(vd.bricks(ids), vs.bricks(ids)):
        assert np.array_equal(a, b)


def _vertex_order(m) -> tuple[np.ndarray, np.ndarray]:
    """(vertex order by position, each vertex's place in it) of a mesh whose vertices are distinct."""
    order = np.lexsort(m.vertices.T[::-1])
    place = np.empty_like(order)
    place[order] = np.arange(len(order))
    return order, place


@needs_ext
@pytest.mark.parametrize("block, voxel, anchor", [(8, VS, None), (2, VS, None), (2, 0.01, (0.1234, -4.5678, 2.71))])
def test_brick_mesh_welded_block_by_block_equals_merging_all_blocks(fused, block, voxel, anchor):
    """extract_mesh_bricks welds each block's mesh into the output as it comes (memory: one block and the mesh)
    and TSDFVolume.extract_mesh reads the pool in place: the very mesh of merge_meshes over all the blocks'
    meshes at once (same vertices, colours and faces, faces in the same order; vertices in another order),
    also with a voxel size and an anchor that floats do not hold exactly."""
    from profusion_live.fusion.mesh import extract_mesh_bricks, merge_meshes, mesh_brick_block

    _, vs = fused
    ids = np.flatnonzero(vs.touched)
    coords, (t, w, c) = vs.brick_coords(ids), vs.bricks(ids)
    anchor = vs.anchor if anchor is None else np.array(anchor)
    row = {(int(a), int(b), int(d)): i for i, (a, b, d) in enumerate(coords)}
    blocks = [mesh_brick_block((int(k[0]), int(k[1]), int(k[2])), block, row, t, w, c, anchor, voxel)
              for k in np.unique(coords // block, axis=0)]
    want = merge_meshes(blocks)
    got = extract_mesh_bricks(coords, t, w, c, anchor, voxel, block=block)
    assert len(want.faces) > 10000 and sum(len(m.vertices) for m in blocks) - len(want.vertices) > 200  # welds
    assert len(got.vertices) == len(want.vertices) and len(got.faces) == len(want.faces)
    assert got.vertices.dtype == np.float32 and got.faces.dtype == np.int32 and got.colors.dtype == np.uint8
    (og, pg), (ow, pw) = _vertex_order(got), _vertex_order(want)
    assert np.array_equal(got.vertices[og], want.vertices[ow]) and np.array_equal(got.colors[og], want.colors[ow])
    assert np.array_equal(pg[got.faces], pw[want.faces])
    if block == 8 and voxel == VS:
        m = vs.extract_mesh(max_crop_voxels=0)  # the pool read in place through the brick table
        assert all(np.array_equal(a, b) for a, b in zip((m.vertices, m.faces, m.colors),
                                                        (got.vertices, got.faces, got.colors)))
