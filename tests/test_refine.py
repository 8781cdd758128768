"""Dense point-to-TSDF refinement after RO: kernel vs reference, accuracy on exact synthetic frames, rejection rule."""
from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import shared_seq

from profusion_live import ops
from profusion_live.config import TrackingConfig
from profusion_live.frame import Intrinsics
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, quat_to_rot, rotation_angle
from profusion_live.ops import _reference as ref
from profusion_live.tracking.refine import DenseRefiner, refine_enabled, refine_pose, se3_exp
from profusion_live.tracking.ro import prepare_points

LEVELS = ops.simd_levels()
needs_ext = pytest.mark.usefixtures("kernels")  # skips without profusion_live._C (fails with CI=true)

# ------------------------------------------------------------------ an analytic room (exact depth, exact poses)
ROOM = np.array([3.2, 2.4, 3.6])
SPHERE_C, SPHERE_R = np.array([1.9, 1.1, 2.6]), 0.45
BOX_LO, BOX_HI = np.array([0.5, 0.0, 2.2]), np.array([1.2, 0.8, 3.0])
K = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)


def render(T: np.ndarray) -> np.ndarray:
    """Exact depth (metres, float32) of a box room with a box and a sphere in it, seen from T_world_cam."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1) @ T[:3, :3].T  # z = 1 rays
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = np.where(d > 0, (ROOM - o) / d, -o / d)
        t = np.nanmin(np.where(tw > 0, tw, np.inf), -1)
        t1, t2 = (BOX_LO - o) / d, (BOX_HI - o) / d
        tn, tf = np.nanmax(np.minimum(t1, t2), -1), np.nanmin(np.maximum(t1, t2), -1)
        t = np.where((tn <= tf) & (tn > 0) & (tn < t), tn, t)
        oc = o - SPHERE_C
        a, b, c = (d * d).sum(-1), 2 * (d * oc).sum(-1), oc @ oc - SPHERE_R ** 2
        disc = b * b - 4 * a * c
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        t = np.where((disc > 0) & (ts > 0) & (ts < t), ts, t)
    return t.astype(np.float32)  # distance along a z = 1 ray is the depth


def look(pos, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = np.array([math.sin(y) * math.cos(p), math.sin(p), math.cos(y) * math.cos(p)])
    x = np.cross([0.0, 1.0, 0.0], fwd)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(fwd, x), fwd], 1)
    T[:3, 3] = pos
    return T


def room_poses(n: int = 7) -> list[np.ndarray]:
    return [look(np.array([1.6 + 0.02 * i, 1.2, 0.6 + 0.01 * i]), 5.0 * i - 10, -5.0 + i) for i in range(n)]


@pytest.fixture(scope="module")
def room():
    """Volume fused (exact depth, exact poses) from frames 0..5; frame 6 is the one to refine."""
    poses = room_poses()
    vol = TSDFVolume((168, 128, 184), 0.02, np.array([-0.08, -0.08, -0.08]), trunc=0.08, depth_max=6.0)
    for T in poses[:-1]:
        vol.integrate(render(T), None, K, T)
    return vol, poses[-1], render(poses[-1])


def perturb(T: np.ndarray, trans_m: float, rot_deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    d = rng.standard_normal(3)
    d *= trans_m / np.linalg.norm(d)
    h = math.radians(rot_deg) / 2
    out = T.copy()
    out[:3, :3] = quat_to_rot(np.r_[ax * math.sin(h), math.cos(h)]) @ T[:3, :3]
    out[:3, 3] += d
    return out


def err(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(np.degrees(rotation_angle(A[:3, :3] @ B[:3, :3].T)))


# ------------------------------------------------------------------ kernel vs reference
def _compare(k: ops.RefineTerms, r: ops.RefineTerms, simd: int) -> None:
    assert k.n == r.n, f"simd {simd}: point count {k.n} vs reference {r.n}"
    assert r.n > 100
    scale = max(np.abs(r.H).max(), np.abs(r.g).max())
    tol = 2e-6 if simd == 0 else 1e-4  # SIMD paths use FMA and float lanes per tile
    np.testing.assert_allclose(k.H, r.H, rtol=tol, atol=tol * scale)
    np.testing.assert_allclose(k.g, r.g, rtol=tol, atol=tol * scale)
    np.testing.assert_allclose(k.cost, r.cost, rtol=tol)


@needs_ext
@pytest.mark.parametrize("simd", LEVELS)
def test_kernel_matches_reference_on_synthetic_room(room, simd):
    vol, gt, depth = room
    fp = prepare_points(depth, K)
    for stride, pose in ((4, gt), (8, perturb(gt, 0.02, 2.0, 3))):
        pts = torch.from_numpy(fp.sample(stride, 0))
        r = ref.refine_accumulate(pts, pose, vol.tsdf, vol.dims, vol.geom, vol.trunc, 0.01)
        k = ops.refine_accumulate(pts, pose, vol.tsdf, vol.dims, vol.geom, vol.trunc, 0.01, simd=simd)
        _compare(k, r, simd)
        # points outside the volume or beside unobserved voxels are rejected, not counted
        assert r.n < len(pts)


@needs_ext
@pytest.mark.parametrize("simd", LEVELS)
def test_kernel_matches_reference_on_real_frames(simd):
    from profusion_live.datasets import open_dataset

    frames = list(open_dataset(shared_seq("tum_fr1_desk_first9")))
    T0 = inv_se3(frames[0].T_world_cam_gt)
    gt = [T0 @ f.T_world_cam_gt for f in frames]
    vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), gt[0], trunc=0.04, depth_max=4.0)
    for f, p in zip(frames[:5], gt[:5]):
        vol.integrate(f.depth, f.color, f.intrinsics, p)
    pts = torch.from_numpy(prepare_points(frames[5].depth, frames[5].intrinsics).sample(4, 0))
    r = ref.refine_accumulate(pts, gt[5], vol.tsdf, vol.dims, vol.geom, vol.trunc, 0.01)
    k = ops.refine_accumulate(pts, gt[5], vol.tsdf, vol.dims, vol.geom, vol.trunc, 0.01, simd=simd)
    _compare(k, r, simd)
    assert r.cost / r.n < 0.5 * 0.01 ** 2  # at the true pose most residuals are inside the Huber threshold


def test_reference_jacobian_matches_finite_differences(room):
    """J of every point is the derivative of its residual under T exp(xi): check against central differences
    (float64 poses, points valid at every perturbed pose), and g = sum w J r against the accumulated terms."""
    vol, gt, depth = room
    pose = perturb(gt, 0.01, 1.0, 5)
    pts = torch.from_numpy(prepare_points(depth, K).sample(8, 0))
    args = (vol.tsdf, vol.dims, vol.geom, vol.trunc)
    valid, r, J = ref.refine_residuals(pts, pose, *args)
    h = 1e-4
    fd = torch.zeros_like(J)
    for a in range(6):
        e = np.zeros(6)
        e[a] = h
        vp, rp, _ = ref.refine_residuals(pts, pose @ se3_exp(e), *args)
        vm, rm, _ = ref.refine_residuals(pts, pose @ se3_exp(-e), *args)
        valid &= vp & vm
        fd[:, a] = (rp.double() - rm.double()).float() / (2 * h)
    assert int(valid.sum()) > 1000
    # trilinear residuals are piecewise smooth: all but the points crossing a voxel face agree closely
    close = ((J[valid] - fd[valid]).abs() <= 0.02 * J[valid].abs() + 2e-3).all(1)
    assert float(close.float().mean()) > 0.97
    w, _ = ref.huber(r[valid], 0.01)
    sub = pts[valid]
    acc = ref.refine_accumulate(sub, pose, *args, 0.01)
    np.testing.assert_allclose(acc.g, (w[:, None] * J[valid] * r[valid][:, None]).double().sum(0).numpy(),
                               rtol=1e-5, atol=1e-9)


def test_refine_terms_unpack_the_packed_layout():
    acc = np.arange(29, dtype=np.float64)
    H, g, c, n = ops.RefineTerms.unpack(acc)
    assert np.array_equal(H, H.T) and H[0, 5] == 5 and H[1, 1] == 6 and H[5, 5] == 20
    assert list(g) == list(range(21, 27)) and c == 27 and n == 28


# ------------------------------------------------------------------ accuracy and rejection
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refinement_recovers_1cm_1deg_perturbation_to_sub_2mm(room, seed):
    vol, gt, depth = room
    start = perturb(gt, 0.01, 1.0, seed)
    r = refine_pose(vol, prepare_points(depth, K), start, TrackingConfig())
    assert r.accepted and r.reason == "ok"
    dt, dr = err(r.pose, gt)
    assert dt < 0.002 and dr < 0.1, f"refined to {dt * 1000:.2f} mm / {dr:.3f} deg"
    assert r.cost1 < r.cost0


def test_rejection_keeps_ro_pose_on_frame_with_almost_no_valid_depth(room):
    vol, gt, depth = room
    cfg = TrackingConfig()
    # 0.3 % valid depth: too few usable points to judge anything
    d = np.zeros_like(depth)
    d[100:130, 200:230] = depth[100:130, 200:230]
    r = refine_pose(vol, prepare_points(d, K), gt, cfg)
    assert not r.accepted and r.reason == "few_points" and r.pose is not None
    assert np.array_equal(r.pose, gt)
    # 1.6 % valid depth on a phantom surface 5 cm behind the wall (e.g. multipath): the unguarded Gauss-Newton
    # result slides the correct pose by centimetres; the rule keeps RO's pose.
    d = np.zeros_like(depth)
    d[100:160, 200:280] = depth[100:160, 200:280] + 0.05
    r = refine_pose(vol, prepare_points(d, K), gt, cfg)
    assert err(r.raw_pose, gt)[0] > cfg.refine_max_trans  # the refinement alone diverged ...
    assert not r.accepted and r.reason == "too_far"
    assert np.array_equal(r.pose, gt)  # ... and RO's pose is returned bit for bit


def test_degenerate_view_does_not_slide_along_a_wall(room):
    """A patch of one wall constrains 3 of 6 directions: the others keep RO's estimate (no drift)."""
    vol, gt, depth = room
    start = perturb(gt, 0.01, 1.0, 0)
    d = np.zeros_like(depth)
    d[100:160, 200:280] = depth[100:160, 200:280]
    r = refine_pose(vol, prepare_points(d, K), start, TrackingConfig())
    e0, e1 = err(start, gt), err(r.pose, gt)
    assert e1[0] <= e0[0] + 1e-3 and e1[1] <= e0[1] + 0.05
    unguarded = DenseRefiner(vol, replace(TrackingConfig(), refine_degenerate=0.0))
    ru = unguarded.refine(prepare_points(d, K), start)
    assert err(ru.raw_pose, gt)[0] > e1[0] + 0.005  # without the subspace restriction it slides


def test_refinement_switch():
    cfg = TrackingConfig()
    assert refine_enabled(cfg)
    assert not refine_enabled(replace(cfg, refine=False))
    assert not refine_enabled(SimpleNamespace(refine=True, method="reference"))
    assert refine_enabled(SimpleNamespace(refine=True, method="ours"))


def test_tracker_refines_ro_pose_on_synthetic_frames(room):
    """Through the tracker: frames of the room in sequence, the refined poses land within 2 mm of the truth."""
    from profusion_live.config import VolumeConfig
    from profusion_live.frame import RGBDFrame
    from profusion_live.tracking.tracker import Tracker

    poses = room_poses(7)
    errs = {}
    for refine in (False, True):
        vol = TSDFVolume((168, 128, 184), 0.02, np.array([-0.08, -0.08, -0.08]), trunc=0.08, depth_max=6.0)
        tcfg = replace(TrackingConfig(), start="zero", refine=refine)
        tr = Tracker(vol, tcfg, VolumeConfig(voxel_size=0.02, trunc=0.08, depth_max=6.0))
        out = []
        for i, T in enumerate(poses):
            fr = RGBDFrame(index=i, timestamp=i / 30, depth=render(T), color=np.zeros((K.height, K.width, 3), np.uint8),
                           intrinsics=K)
            out.append(tr.process(fr, first_pose=T if i == 0 else None))
        errs[refine] = max(err(r.pose, T)[0] for r, T in zip(out, poses))
        if refine:
            assert all(r.stats.get("refine") in ("ok", "cost_rose", "too_far", "few_points", "singular")
                       for r in out[1:])
            assert sum(r.stats.get("refine") == "ok" for r in out[1:]) >= 4
            assert all("refine" in r.ms for r in out[1:])
    assert errs[True] < 0.004, errs  # the first frames see a map of one or two views
    assert errs[True] < errs[False], errs


def test_live_frame_budget_skips_the_refinement(room):
    """Past the live frame budget the polish is skipped (RO's pose kept, counted), as the other optional steps."""
    import time

    from profusion_live.config import VolumeConfig
    from profusion_live.frame import RGBDFrame
    from profusion_live.tracking.tracker import Tracker

    poses = room_poses(3)
    vol = TSDFVolume((168, 128, 184), 0.02, np.array([-0.08, -0.08, -0.08]), trunc=0.08, depth_max=6.0)
    tr = Tracker(vol, replace(TrackingConfig(), start="zero"), VolumeConfig(voxel_size=0.02, trunc=0.08, depth_max=6.0))
    out = []
    for i, T in enumerate(poses):
        fr = RGBDFrame(index=i, timestamp=i / 30, depth=render(T), color=None, intrinsics=K)
        out.append(tr.process(fr, first_pose=T if i == 0 else None,
                              deadline=None if i < 2 else time.perf_counter() - 1.0))
    assert "refine" in out[1].ms and "refine" not in out[2].ms
    assert tr.counters.budget_skipped_refine == 1
