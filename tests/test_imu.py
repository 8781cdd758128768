"""The IMU sample contract: one ImuSample type from the camera SDK through MCAP to the gyro initialiser.

End to end: `profusion synth --imu` renders a fast-rotation sequence with gyro/accel samples; a fake Orbbec
SDK (the binding boundary) streams it with an IMU whose axes differ from the camera's; `profusion record
--imu` writes MCAP; `profusion replay` (start: mix) uses the IMU candidate and tracks better than the same
frames recorded without IMU.
"""
from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from profusion_live.cli.main import main
from profusion_live.frame import ImuSample, Intrinsics, RGBDFrame
from profusion_live.geometry import rotation_angle
from profusion_live.tracking.initialisers import imu_relative_rotation, integrate_gyro


def _rot(axis: int, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    v = np.zeros(3)
    v[axis] = np.radians(deg)
    return Rotation.from_rotvec(v).as_matrix()


# ------------------------------------------------------------------------------------- the contract
def test_integrate_gyro_uses_gyro_only_and_rotates_imu_axes():
    # 1 rad/s about IMU x for 0.1 s; IMU x = camera y. Accel samples (9.81 on z) must not count as rates.
    R_cam_imu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    s = [ImuSample(0, gyro=(1.0, 0.0, 0.0)), ImuSample(0, accel=(0.0, 0.0, 9.81)),
         ImuSample(50_000_000, accel=(0.0, 0.0, 9.81)), ImuSample(50_000_000, gyro=(1.0, 0.0, 0.0))]
    R = integrate_gyro(s, 0, 100_000_000, R_cam_imu)
    assert np.allclose(R, _rot(1, np.degrees(0.1)), atol=1e-9)
    # the same rates already in camera axes are taken as they are
    sc = [ImuSample(x.t_ns, x.gyro, x.accel, frame="camera") for x in s]
    assert np.allclose(integrate_gyro(sc, 0, 100_000_000, R_cam_imu), _rot(0, np.degrees(0.1)), atol=1e-9)
    assert integrate_gyro([ImuSample(0, accel=(0.0, 0.0, 9.81))], 0, 100_000_000) is None
    with pytest.raises(TypeError, match="ImuSample"):
        integrate_gyro([{"t_ns": 0, "kind": "gyro", "x": 1.0, "y": 0.0, "z": 0.0}], 0, 1)


def test_imu_sample_validates():
    with pytest.raises(ValueError, match="frame"):
        ImuSample(0, gyro=(0, 0, 0), frame="world")
    with pytest.raises(ValueError, match="3 values"):
        ImuSample(0, gyro=(0, 0))
    assert ImuSample(5, gyro=[1, 2, 3]).gyro == (1.0, 2.0, 3.0)


def test_imu_relative_rotation_reads_frame_meta():
    K = Intrinsics(100, 100, 50, 40, 100, 80)
    d = np.ones((80, 100), np.float32)
    prev = RGBDFrame(0, 0.0, d, None, K, meta={"device_ts_ns": 0})
    R_ci = _rot(2, 90)  # IMU x -> camera y
    cur = RGBDFrame(1, 0.1, d, None, K, meta={"device_ts_ns": 100_000_000, "imu_R_cam_imu": R_ci,
                                              "imu": [ImuSample(0, gyro=(0.5, 0.0, 0.0))]})
    R = imu_relative_rotation(prev, cur)
    assert np.degrees(rotation_angle(R.T @ _rot(1, np.degrees(0.05)))) < 1e-6


def test_mcap_imu_round_trip(tmp_path):
    from profusion_live.capture import mcap_io as mio

    s = ImuSample(123, gyro=(0.1, 0.2, 0.3), accel=(1.0, 2.0, 9.0), frame="imu")
    msgs = mio.imu_messages(s)
    assert [m["kind"] for m in msgs] == ["gyro", "accel"]
    back = [mio.imu_sample_from_message(json.loads(json.dumps(m))) for m in msgs]
    assert back[0] == ImuSample(123, gyro=(0.1, 0.2, 0.3)) and back[1] == ImuSample(123, accel=(1.0, 2.0, 9.0))
    # recordings made before the "frame" field: IMU axes
    assert mio.imu_sample_from_message({"t_ns": 1, "kind": "gyro", "x": 0, "y": 0, "z": 1}).frame == "imu"


def test_synth_imu_integrates_to_the_ground_truth_rotation(tmp_path):
    from profusion_live.datasets import open_dataset
    from profusion_live.synth.imu import R_CAM_IMU, load_imu

    out = tmp_path / "rot"
    assert main(["synth", str(out), "--motion", "fast_rotation", "--frames", "8", "--width", "64", "--height",
                 "48", "--imu"]) == 0
    samples, R = load_imu(out)
    assert np.allclose(R, R_CAM_IMU) and len(samples) == 7 * 8
    # accel: gravity dominates the specific force (9.81 m/s^2 up, in IMU axes)
    acc = np.array([s.accel for s in samples])
    assert abs(np.linalg.norm(acc, axis=1).mean() - 9.81) < 0.5
    gt = open_dataset(out).groundtruth()
    t, P = gt
    errs, errs_no_extr = [], []
    for i in range(7):
        t0, t1 = int(round(t[i] * 1e9)), int(round(t[i + 1] * 1e9))
        Rg = P[i, :3, :3].T @ P[i + 1, :3, :3]
        errs.append(np.degrees(rotation_angle(integrate_gyro(samples, t0, t1, R).T @ Rg)))
        errs_no_extr.append(np.degrees(rotation_angle(integrate_gyro(samples, t0, t1, None).T @ Rg)))
    assert max(errs) < 0.05  # noise and bias only
    assert min(errs_no_extr) > 1.0  # the IMU axes are not the camera's: the extrinsics matter


# ------------------------------------------------------------------------------------- end to end
def _fake_sdk_streaming(tmp_path: Path, folder: Path):
    """The fake pyorbbecsdk of the driver tests, streaming a synthetic folder (+ its imu.txt) like a Femto Bolt
    whose IMU axes differ from the camera's (the gyro profile's extrinsics carry that rotation)."""
    from fake_orbbec import fake_pyorbbecsdk

    from profusion_live.datasets import open_dataset
    from profusion_live.synth.imu import load_imu

    ob = fake_pyorbbecsdk(tmp_path)
    frames = list(open_dataset(folder))
    K = frames[0].intrinsics
    samples, R_cam_imu = load_imu(folder)
    imu = list(samples)  # in time order
    state = {"frame": -1, "imu_next": 0, "imu_on": False}
    cond = threading.Condition()
    f_us = [int(round(f.timestamp * 1e6)) for f in frames]

    class Profile(ob.VideoStreamProfile):
        def get_intrinsic(self):
            i = ob.OBCameraIntrinsic()
            i.fx, i.fy, i.cx, i.cy, i.width, i.height = K.fx, K.fy, K.cx, K.cy, K.width, K.height
            return i

        def get_distortion(self):
            return ob.OBCameraDistortion()

        def get_extrinsic_to(self, arg0):
            e = ob.OBExtrinsic()
            e.transform = np.zeros(3, np.float32)
            if self._sensor == ob.OBSensorType.GYRO_SENSOR:
                e.rot = np.asarray(R_cam_imu, np.float32)
            return e

    def profiles(sensor):
        fmt = ob.OBFormat.Y16 if sensor == ob.OBSensorType.DEPTH_SENSOR else ob.OBFormat.RGB
        return ob.StreamProfileList([Profile(sensor, K.width, K.height, fmt, 30)])

    class Pipeline(ob.Pipeline):
        def get_stream_profile_list(self, arg0):
            return profiles(arg0)

        def start(self, arg0=None):
            super().start(arg0)
            if arg0 is not None and arg0._imu:
                state["imu_on"] = True

        def wait_for_frames(self, arg0):
            if self._config is not None and self._config._imu:
                # samples up to the next frame's time, once the frame before it was delivered
                with cond:
                    k = state["imu_next"]
                    nxt = state["frame"] + 1
                    limit = f_us[nxt] * 1000 if nxt < len(f_us) else 1 << 62
                    if k >= len(imu) or imu[k].t_ns > limit:
                        cond.wait(arg0 / 1000)
                        return None
                    state["imu_next"] = k + 1
                    cond.notify_all()
                s, t = imu[k], imu[k].t_ns // 1000
                return ob.FrameSet(accel=ob.Frame(ts_us=t, index=k, xyz=s.accel),
                                   gyro=ob.Frame(ts_us=t, index=k, xyz=s.gyro))
            with cond:  # a frame only after every IMU sample up to its time (as a real device's FIFO)
                i = state["frame"] + 1
                if i >= len(frames):
                    return None
                cond.wait_for(lambda: not state["imu_on"] or state["imu_next"] >= len(imu)
                              or imu[state["imu_next"]].t_ns > f_us[i] * 1000, timeout=5.0)
                state["frame"] = i
                cond.notify_all()
            f = frames[i]
            mm = np.rint(f.depth * 1000).astype(np.uint16)
            return ob.FrameSet(ob.DepthFrame(K.width, K.height, mm.tobytes(), ob.OBFormat.Y16, f_us[i], i, 1.0),
                               ob.ColorFrame(K.width, K.height, np.ascontiguousarray(f.color).tobytes(),
                                             ob.OBFormat.RGB, f_us[i], i))

    class AlignFilter(ob.AlignFilter):
        def process(self, arg0):
            return arg0  # the synthetic depth is already on the colour grid

    ob.Pipeline, ob.AlignFilter = Pipeline, AlignFilter
    return ob


def _ate_deg(out: Path, gt_path: Path) -> tuple[float, float]:
    from profusion_live.eval.trajectory import evaluate_files

    r = evaluate_files(out / "trajectory.txt", gt_path)
    return r["ate"]["rmse_cm"], r["ate"]["rot_rmse_rotalign_deg"]


@pytest.mark.slow
def test_record_imu_then_replay_mix_uses_the_imu(tmp_path, monkeypatch):
    syn = tmp_path / "rot"
    assert main(["synth", str(syn), "--motion", "fast_rotation", "--frames", "46", "--width", "160", "--height",
                 "120", "--imu", "--seed", "3"]) == 0
    results = {}
    for imu in (True, False):
        ob = _fake_sdk_streaming(tmp_path / f"site{imu}", syn)
        monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
        monkeypatch.chdir(tmp_path)  # the SDK's log folder
        rec = tmp_path / f"rec_{imu}.mcap"
        args = ["record", "--camera", "orbbec", "--out", str(rec), "--max-frames", "46", "--queue", "256",
                "--color", "raw"] + (["--imu"] if imu else [])
        assert main(args) == 0
        if imu:
            from profusion_live.capture.replay import McapDataset

            ds = McapDataset(rec)
            assert np.allclose(ds.imu_R_cam_imu, json.loads((syn / "synth.json").read_text())["imu"]["R_cam_imu"])
            fr = list(ds)
            # samples reach a frame when the SDK thread handed them over (a frame may get none, the next more)
            assert all(isinstance(s, ImuSample) for f in fr for s in f.meta.get("imu", []))
            assert sum(len(f.meta.get("imu", [])) for f in fr) >= 45 * 8 * 2 - 16  # gyro + accel messages
        out = tmp_path / f"out_{imu}"
        # an unstable stream: every 2nd frame, half of those dropped at random (10-30 degrees between tracked
        # frames, irregular gaps that fool the constant-velocity start)
        assert main(["replay", str(rec), "--out", str(out), "--stride", "2", "--drop", "0.5", "--no-mesh", "-q",
                     "--start", "mix"]) == 0
        rep = json.loads((out / "report.json").read_text())
        results[imu] = (rep, _ate_deg(out, syn / "groundtruth.txt"))
    rep_imu, (ate_imu, rot_imu) = results[True]
    _, (ate_no, rot_no) = results[False]
    won = rep_imu["tracking"]["start_modes_won"] if "tracking" in rep_imu else rep_imu["start_modes_won"]
    assert won.get("imu", 0) >= 5, won  # the IMU start wins most frames ...
    assert rot_imu < 0.6 * rot_no and rot_imu < 1.0, (rot_imu, rot_no, ate_imu, ate_no)  # ... and it helps
