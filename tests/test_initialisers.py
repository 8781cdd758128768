"""Weight-free initialisers: feature relative pose on real pairs, IMU gyro integration, start modes, quality."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.config import TrackingConfig, VolumeConfig, load_config
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, make_se3, quat_to_rot, rotation_angle
from profusion_live.frame import ImuSample
from profusion_live.tracking.initialisers import (estimate_relative_pose, extract_features, feature_relative_pose,
                                                  integrate_gyro)
from profusion_live.tracking.tracker import START_MODES, Tracker


def _rpy(n=13, stride=3):
    from profusion_live.datasets import open_dataset

    # the shipped 20-frame slice when it is long enough, else the extended set's 40 frames
    name = "tum_fr1_rpy_first20" if (n - 1) * stride < 20 else "tum_fr1_rpy_first40"
    return list(open_dataset(shared_seq(name), stride=stride, max_frames=n))


def _err(A, B):
    E = inv_se3(B) @ A
    return np.linalg.norm(E[:3, 3]), np.degrees(rotation_angle(E[:3, :3]))


def test_ransac_recovers_a_known_motion_with_outliers():
    rng = np.random.default_rng(0)
    pb = rng.uniform([-1, -1, 1], [1, 1, 3], (300, 3))
    T = make_se3(quat_to_rot(np.r_[np.sin(0.2) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3]), np.cos(0.2)]),
                 [0.1, -0.05, 0.2])
    pa = pb @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.003, pb.shape)
    pa[:120] = rng.uniform([-1, -1, 1], [1, 1, 3], (120, 3))  # 40% outliers
    rp = estimate_relative_pose(pa, pb)
    assert rp.ok and 170 <= rp.inliers <= 185
    et, er = _err(rp.T, T)
    assert et < 0.005 and er < 0.3
    assert 0.4 < rp.confidence <= 1.0


def test_feature_pose_on_real_pairs_is_accurate():
    fr = _rpy(7)
    F = [extract_features(f) for f in fr]
    assert all(len(x) > 300 for x in F)
    rot = []
    for a, b, fa, fb in zip(fr[:-1], fr[1:], F[:-1], F[1:]):
        rp = feature_relative_pose(fa, fb)
        assert rp.ok and rp.inliers >= 50
        gt = inv_se3(a.T_world_cam_gt) @ b.T_world_cam_gt
        et, er = _err(rp.T, gt)
        assert et < 0.05 and er < 2.5, (et, er)
        rot.append(er)
    assert np.median(rot) < 1.0


def test_gyro_integration_matches_ground_truth_rotation():
    rng = np.random.default_rng(1)
    w = np.array([0.3, -2.0, 0.5])  # rad/s, body frame
    R_ci = quat_to_rot(rng.normal(size=4))
    dt_ns = 5_000_000  # 200 Hz
    samples = [ImuSample(k * dt_ns, gyro=R_ci.T @ w, accel=(0, 9.81, 0)) for k in range(0, 8)]
    R = integrate_gyro(samples, 0, 7 * dt_ns + 1_000_000, R_cam_imu=R_ci)  # 36 ms
    th = 0.036 * np.linalg.norm(w)
    k = w / np.linalg.norm(w)
    gt = quat_to_rot(np.r_[k * np.sin(th / 2), np.cos(th / 2)])
    assert np.degrees(rotation_angle(R @ gt.T)) < 1e-4
    assert integrate_gyro([], 0, 10) is None


def test_start_modes_and_config_fields():
    assert {"zero", "const_vel", "features", "imu", "mix"} <= set(START_MODES)
    cfg = load_config()
    assert cfg.tracking.start == "mix" and cfg.tracking.regressor_weights is None
    with pytest.raises(ValueError):
        Tracker(TSDFVolume.around_camera((64, 64, 64), 0.02, (0.5, 0.5, 0.1), np.eye(4), trunc=0.06),
                TrackingConfig(start="nope"), VolumeConfig())


def _imu_frames(fr):
    """Attach gyro samples made from the ground truth: frame i at t = (i+1) * 100 ms carries one sample
    (t = i * 100 ms, constant body rate, camera axes) covering the interval since frame i-1."""
    import dataclasses

    out = [dataclasses.replace(fr[0], meta={"t_ns": int(1e8)})]
    for i in range(1, len(fr)):
        R = fr[i - 1].T_world_cam_gt[:3, :3].T @ fr[i].T_world_cam_gt[:3, :3]
        ang = rotation_angle(R)
        ax = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(ang) + 1e-12)
        out.append(dataclasses.replace(fr[i], meta={"t_ns": int((i + 1) * 1e8),
                                                    "imu": [ImuSample(int(i * 1e8), gyro=ax * ang / 0.1, frame="camera")]}))
    return out


@pytest.mark.parametrize("mode", ["features", "mix", "imu"])
def test_tracker_modes_track_real_frames_and_report_quality(mode):
    fr = _rpy(6)
    if mode == "imu":
        fr = _imu_frames(fr)
    vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), np.eye(4), trunc=0.04, depth_max=4.0)
    # 'always' puts the feature pose among every frame's candidates (the default 'on_demand' only on trouble).
    tr = Tracker(vol, TrackingConfig(start=mode, feature_policy="always"), VolumeConfig(depth_max=4.0))
    G0 = inv_se3(fr[0].T_world_cam_gt)
    won = set()
    for f in fr:
        r = tr.process(f)
        assert r.quality in ("GOOD", "POOR", "LOST")
        if r.state != "first":
            won.add(r.start_mode)
            assert r.quality == "GOOD" and r.fused, (r.state, r.stats)
            assert r.stats["overlap"] > 0.5 and r.stats["inlier"] > 0.75
            et, er = _err(r.pose, G0 @ f.T_world_cam_gt)
            assert et < 0.05 and er < 3.0
    assert won & {"features", "imu"}, won
    assert len(tr.keyframes) >= 1


def test_on_demand_features_only_when_cheap_starts_fail():
    """Default policy: easy frames never pay for feature matching; a hard jump triggers it and is recovered."""
    from profusion_live.datasets import open_dataset

    desk = list(open_dataset(shared_seq("tum_fr1_desk_first9")))  # ~1 deg, 1.4 cm per frame: cheap starts suffice
    vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), np.eye(4), trunc=0.04, depth_max=4.0)
    tr = Tracker(vol, TrackingConfig(start="mix"), VolumeConfig(depth_max=4.0))
    for f in desk:
        r = tr.process(f)
        assert r.state in ("first", "tracked")
        assert "features_match" not in r.ms
    assert tr.counters.feature_retries == 0
    # fr1_rpy at stride 3, then a jump of 6 more steps (~15 deg of rotation): cheap starts fall short (zero
    # motion alone ends 17 deg off); the retry with the feature pose recovers the orientation.
    fr = _rpy(10)
    vol = TSDFVolume.around_camera((256, 256, 256), 0.01, (0.5, 0.5, 0.1), np.eye(4), trunc=0.04, depth_max=4.0)
    tr = Tracker(vol, TrackingConfig(start="mix"), VolumeConfig(depth_max=4.0))
    G0 = inv_se3(fr[0].T_world_cam_gt)
    for f in fr[:4]:
        tr.process(f)
    retries = tr.counters.feature_retries
    r = tr.process(fr[9])
    et, er = _err(r.pose, G0 @ fr[9].T_world_cam_gt)
    assert tr.counters.feature_retries == retries + 1 and r.start_mode == "features", (r.start_mode, tr.counters)
    assert et < 0.06 and er < 3.0, (et, er, r.stats)


def test_background_keyframe_features_match_inline_extraction():
    """Keyframe features extracted in the worker thread are the inline ones, and relocalisation queries see them."""
    from profusion_live.tracking.keyframes import KeyframeStore
    from profusion_live.tracking.tracker import _LazyFeatures

    fr = _rpy(7, 1)
    stores = {bg: KeyframeStore(every=2, background=bg) for bg in (False, True)}
    for bg, store in stores.items():
        for f in fr:
            store.maybe_add(f.index, f.T_world_cam_gt, f.intrinsics, _LazyFeatures(extract_features, f))
    a, b = stores[False].frames, stores[True].frames
    assert [k.index for k in a] == [k.index for k in b] and len(a) >= 3
    for ka, kb in zip(a, b):
        assert np.array_equal(ka.feats.desc, kb.feats.desc) and np.array_equal(ka.feats.pts, kb.feats.pts)
    q = extract_features(fr[-1])
    ha, hb = stores[False].query(q, 2), stores[True].query(q, 2)
    assert [h.keyframe.index for h in ha] == [h.keyframe.index for h in hb] and ha
    stores[True].close()


def test_feature_objects_are_per_thread():
    """The tracking thread and the keyframe worker never share an OpenCV detector or matcher."""
    import threading

    from profusion_live.tracking import initialisers as ini

    seen = {}

    def grab(name):
        frame = _rpy(1)[0]
        ini.extract_features(frame)
        f = ini.extract_features(frame)
        ini.match_features(f, f)
        seen[name] = (dict(ini._thread_cache("detectors")), dict(ini._thread_cache("matchers")))

    grab("main")
    t = threading.Thread(target=grab, args=("worker",))
    t.start()
    t.join()
    (d0, m0), (d1, m1) = seen["main"], seen["worker"]
    assert d0.keys() == d1.keys() and m0.keys() == m1.keys() and d0 and m0
    assert all(d0[k] is not d1[k] for k in d0) and all(m0[k] is not m1[k] for k in m0)
