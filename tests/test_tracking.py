"""RO tracking on real data: recovers known perturbations, depth gate and failure rule."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import need_kernels, shared_seq
from profusion_live.config import TrackingConfig, VolumeConfig
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, quat_to_rot, rotation_angle
from profusion_live.tracking.particles import generate_set, particle_sets
from profusion_live.tracking.ro import RandomizedOptimizer, prepare_points
from profusion_live.tracking.tracker import Tracker


def test_particle_sets_are_deterministic_and_well_spread():
    a = generate_set(1024, 7)
    b = generate_set(1024, 7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, generate_set(1024, 8))
    assert np.all(a[0] == 0)
    n = np.linalg.norm(a[1:], axis=1)
    assert n.max() <= 1.0 + 1e-6
    assert 0.45 < (n > 0.95).mean() < 0.55
    # Blue-noise-like: nearest-neighbour distances far more even than uniform random samples.
    rng = np.random.default_rng(0)
    r = rng.standard_normal((1023, 6))
    r *= (rng.random(1023) ** (1 / 6) / np.linalg.norm(r, axis=1))[:, None]
    d_ours = cKDTree(a[1:]).query(a[1:], k=2)[0][:, 1]
    d_rand = cKDTree(r).query(r, k=2)[0][:, 1]
    assert d_ours.min() > 2 * d_rand.min()
    sets = particle_sets(1024, 3)
    assert sets.shape == (20, 1024, 6) and sets.dtype == np.float32
    assert not np.array_equal(sets[0], sets[1])
    assert np.array_equal(particle_sets.__wrapped__(1024, 3), sets)  # reloaded from the disk cache


def _desk():
    from profusion_live.datasets import open_dataset

    return open_dataset(shared_seq("tum_fr1_desk_first9"))


def _rel_gt(frames):
    """Ground truth re-expressed with camera 0 as the world (as the pipeline does)."""
    T0 = inv_se3(frames[0].T_world_cam_gt)
    return [T0 @ f.T_world_cam_gt for f in frames]


def _volume_from(frames, poses, voxel=0.01):
    vol = TSDFVolume.around_camera((256, 256, 256), voxel, (0.5, 0.5, 0.1), poses[0], trunc=0.04, depth_max=4.0)
    for f, p in zip(frames, poses):
        vol.integrate(f.depth, f.color, f.intrinsics, p)
    return vol


def _perturb(T, trans_m, rot_deg, seed=0):
    rng = np.random.default_rng(seed)
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    d = rng.standard_normal(3)
    d *= trans_m / np.linalg.norm(d)
    h = np.radians(rot_deg) / 2
    dR = quat_to_rot(np.r_[ax * np.sin(h), np.cos(h)])
    out = T.copy()
    out[:3, :3] = dR @ T[:3, :3]
    out[:3, 3] += d
    return out


def _err(A, B):
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), np.degrees(rotation_angle(A[:3, :3] @ B[:3, :3].T))


@pytest.mark.parametrize("seed", [0, 1])
def test_ro_recovers_5cm_5deg_perturbation_on_real_pair(seed):
    ds = _desk()
    frames = list(ds)
    gt = _rel_gt(frames)
    # Model from frame 0 (ground-truth pose), then refine frame 2 started 5 cm / 5 deg off.
    vol = _volume_from(frames[:1], gt[:1])
    ro = RandomizedOptimizer(vol, TrackingConfig(early_stop=False))
    f = frames[2]
    start = _perturb(gt[2], 0.05, 5.0, seed)
    res = ro.optimize(prepare_points(f.depth, f.intrinsics), [start], gt[0], f.intrinsics)
    e_start = _err(start, gt[2])
    e_res = _err(res.pose, gt[2])
    assert res.ok and res.fit < res.start_fit
    assert e_start[0] > 0.049 and e_start[1] > 4.9
    assert e_res[0] < 0.015, f"translation error after RO {e_res[0]*100:.2f} cm"
    assert e_res[1] < 1.0, f"rotation error after RO {e_res[1]:.2f} deg"


def test_mix_start_picks_the_better_candidate():
    ds = _desk()
    frames = list(ds)
    gt = _rel_gt(frames)
    vol = _volume_from(frames[:2], gt[:2])
    ro = RandomizedOptimizer(vol, TrackingConfig())
    f = frames[4]
    bad = _perturb(gt[4], 0.25, 25.0, 3)
    good = _perturb(gt[4], 0.01, 1.0, 4)
    res = ro.optimize(prepare_points(f.depth, f.intrinsics), [bad, good], gt[1], f.intrinsics)
    assert res.start_index == 1
    assert _err(res.pose, gt[4])[0] < 0.02


def test_depth_gate_and_failure_rule():
    ds = _desk()
    frames = list(ds)
    vcfg = VolumeConfig(depth_max=4.0)
    vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), np.eye(4), trunc=0.04, depth_max=4.0)
    tr = Tracker(vol, TrackingConfig(start="zero"), vcfg)
    r0 = tr.process(frames[0])
    assert r0.state == "first" and r0.fused
    w_before = int(vol.weight.sum())
    # A frame with 70% of its depth removed: gated (not tracked, not fused, last fused pose kept).
    import dataclasses
    d = frames[1].depth.copy()
    d[: int(0.7 * d.shape[0])] = 0
    r1 = tr.process(dataclasses.replace(frames[1], depth=d))
    assert r1.state == "gated" and not r1.fused
    assert np.array_equal(r1.pose, tr.last_fused_pose)
    assert int(vol.weight.sum()) == w_before
    # A frame whose points all land in empty space (moved 3 m away): RO cannot improve -> failed, not fused.
    far = dataclasses.replace(frames[1], depth=np.where(frames[1].depth > 0, frames[1].depth + 3.0, 0).astype(np.float32))
    r2 = tr.process(far)
    assert r2.state == "failed" and not r2.fused
    assert int(vol.weight.sum()) == w_before
    r3 = tr.process(frames[2])
    assert r3.state == "tracked" and r3.fused


def test_point_sampling_kernel_matches_the_numpy_oracle():
    """RO's sub-grid sampling (C++ when built) equals the numpy implementation on real depth with holes, NaN
    and out-of-range depth, at every stride/offset RO uses, and at a resolution other than 640x480."""
    from profusion_live import ops
    from profusion_live.datasets import open_dataset
    from profusion_live.frame import Intrinsics

    need_kernels()  # without them FramePoints.sample is the numpy implementation itself
    assert ops.has_kernel("ro_sample_points")
    f = next(iter(open_dataset(shared_seq("tum_fr1_rpy_first20"), max_frames=1)))
    d = f.depth.copy()
    d[100:110, 200:300] = np.nan
    d[300:320, :50] = 9.5  # beyond depth_max
    d[::7, ::11] = 0.0
    half = d[::2, ::2].copy()
    K = f.intrinsics
    cases = [(d, K), (half, Intrinsics(K.fx / 2, K.fy / 2, K.cx / 2, K.cy / 2, K.width // 2, K.height // 2))]
    n = 0
    for depth, intr in cases:
        fp = prepare_points(depth, intr, 0.1, 8.0)
        for stride in (32, 16, 8):
            for offset in range(0, 40, 5):
                got = fp.sample(stride, offset)
                w = depth.shape[1]
                s_eff = max(1, int(round(stride * w / 640.0))) if w != 640 else stride
                o = ((offset % stride) * s_eff // stride if w != 640 else offset) % s_eff
                v0 = max(o, 1) if o >= 1 else o + s_eff
                want = prepare_points(depth, intr, 0.1, 8.0).sample_numpy(s_eff, v0)
                assert got.dtype == np.float32 and np.array_equal(got, want), (depth.shape, stride, offset)
                n += len(got)
    assert n > 10000


def test_kernel_ro_loop_matches_the_python_loop():
    """The C++ RO loop (ops.ro_loop) and the Python loop it mirrors give the same poses and iteration counts on
    real frames (up to float rounding of the step's sums)."""
    from profusion_live import ops
    from profusion_live.config import load_config
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.reconstruct import Reconstruction

    need_kernels()  # without them the Python loop is the only one
    assert ops.has_kernel("ro_loop")
    ds = open_dataset(shared_seq("tum_fr1_rpy_first20"), max_frames=14)
    frames = list(ds)
    out = {}
    for kernel in (True, False):
        rec = Reconstruction(load_config(None), ds.layout)
        rec.tracker.ro.use_kernel_loop = kernel
        rec.run(iter(frames), progress=False)
        out[kernel] = (rec.trajectory()[1], [r.ro.iterations for r in rec.results if r.ro],
                       [r.ro.successes for r in rec.results if r.ro], [r.fused for r in rec.results])
    (pa, ia, sa, fa), (pb, ib, sb, fb) = out[True], out[False]
    assert ia == ib and sa == sb and fa == fb and len(ia) == 13
    assert max(np.abs(pa - pb).max(axis=(1, 2))) < 1e-9


def test_ro_deadline_stops_after_one_level_cycle_in_both_loops():
    """A passed deadline stops RO right after the first sweep plus one full level cycle (4 iterations), in the
    C++ loop and in the Python loop alike; without a deadline the run goes on to convergence."""
    import time

    from profusion_live import ops
    from profusion_live.config import load_config
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.reconstruct import Reconstruction
    from profusion_live.tracking.ro import prepare_points

    frames = list(open_dataset(shared_seq("tum_fr1_rpy_first20"), max_frames=6))
    rec = Reconstruction(load_config(None), "tum")
    rec.run(iter(frames[:5]), progress=False)
    tr = rec.tracker
    f = frames[5]
    loops = (True, False) if ops.has_kernel("ro_loop") else (False,)
    for kernel in loops:
        tr.ro.use_kernel_loop = kernel
        fp = prepare_points(f.depth, f.intrinsics, 0.1, 8.0)
        late = tr.ro.optimize(fp, [tr.poses[-1]], tr.ref_pose, tr.ref_intr, deadline=time.perf_counter() - 1.0)
        assert late.budget_stop and late.iterations == 1 + len(tr.ro.levels)
        full = tr.ro.optimize(prepare_points(f.depth, f.intrinsics, 0.1, 8.0), [tr.poses[-1]], tr.ref_pose,
                              tr.ref_intr)
        assert not full.budget_stop and full.iterations > late.iterations
        # a budget-stopped run is not memoised as the frame's result
        again = tr.ro.optimize(fp, [tr.poses[-1]], tr.ref_pose, tr.ref_intr)
        assert not again.budget_stop and again.iterations == full.iterations


def test_track_states_are_the_strings_of_the_reports():
    """States and qualities are enums whose values are what report.json and the live status line show."""
    import json

    from profusion_live.tracking.result import Quality, TrackResult, TrackState

    assert [s.value for s in TrackState] == ["first", "tracked", "poor", "failed", "gated", "lost", "relocalising"]
    assert [q.value for q in Quality] == ["GOOD", "POOR", "LOST"]
    assert json.dumps({TrackState.TRACKED: [Quality.GOOD]}) == '{"tracked": ["GOOD"]}'
    assert f"{TrackState.GATED}|{Quality.POOR:>5}" == "gated| POOR" and str(TrackState.LOST) == "lost"
    assert ["tracked", "gated", "tracked"].count(TrackState.TRACKED) == 2 and {"GOOD": 1}[Quality.GOOD] == 1
    with pytest.raises(TypeError):  # keyword-only: no result built by position
        TrackResult(0, 0.0, np.eye(4), TrackState.FIRST, True)


def test_quality_thresholds_come_from_the_config():
    """The quality test's thresholds are TrackingConfig fields: the same frames change verdict when they do."""
    import dataclasses

    frames = list(_desk())[:3]

    def run(**kw):
        vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), np.eye(4), trunc=0.04, depth_max=4.0)
        tr = Tracker(vol, dataclasses.replace(TrackingConfig(start="features", feature_policy="always"), **kw),
                     VolumeConfig(depth_max=4.0))
        return [tr.process(f) for f in frames][1:]

    base = run()
    assert all(r.quality == "GOOD" and r.fused and "feature_disagreement" in r.stats for r in base), base
    # No feature pose is confident enough to judge RO: no disagreement test at all.
    assert all("feature_disagreement" not in r.stats for r in run(feature_min_confidence=1.01))
    # A surface band of a millionth of the truncation: no point is an inlier, nothing is GOOD.
    tight = run(inlier_band=1e-6)
    assert all(r.quality != "GOOD" and not r.fused and r.stats["inlier"] < 0.1 for r in tight), tight
    # Feature poses can only agree within zero distance: none agrees.
    assert all(not r.stats["feature_agrees"] for r in run(agree_divisor=1e9))
    assert any(r.stats["feature_agrees"] for r in base)


def test_tracking_functions_stay_short():
    """Every function in tracking/ reads in one screen (under 60 lines): the orchestrator is a list of named steps."""
    import ast
    from pathlib import Path

    import profusion_live.tracking

    root = Path(profusion_live.tracking.__file__).parent
    sizes = {}
    for p in sorted(root.rglob("*.py")):
        for n in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                sizes[f"{p.relative_to(root)}:{n.lineno} {n.name}"] = n.end_lineno - n.lineno + 1
    assert len(sizes) > 100 and "tracker.py" in " ".join(sizes)  # the walk sees the package
    long = {k: v for k, v in sizes.items() if v >= 60}
    assert not long, f"functions of 60 lines or more in tracking/: {long}"
    assert sizes[next(k for k in sizes if k.startswith("tracker.py") and k.endswith(" process"))] < 40
