"""Dataset readers and camera profiles, on the shipped real sequences (tests/data), the extended set and tmp copies."""
from __future__ import annotations

import logging
import shutil
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from profusion_live.calib import list_profiles, load_profile, save_profile
from profusion_live.datasets import (
    Dataset, DatasetArgumentError, associate, detect_layout, open_dataset, select_indices,
)
from profusion_live.errors import CalibrationError, DatasetError
from profusion_live.frame import Intrinsics

from conftest import extended_root, seven_scenes_folder, shared_seq

RPY = "tum_fr1_rpy_first20"  # shipped; the 40-frame extended version is checked by test_shared_sequence_opens
DESK = "tum_fr1_desk_first9"
KITCHEN = "7scenes_redkitchen_0000-0199"
CABINET = "tum_fr3_cabinet_keyframes58"

FR1 = (517.3, 516.5, 318.6, 255.3)
FR3 = (535.4, 539.2, 320.1, 247.6)
SEVEN = (585.0, 585.0, 320.0, 240.0)

SEQUENCES = [
    # folder, layout, frames, (fx fy cx cy), has_timestamps
    (RPY, "tum", 20, FR1, True),
    ("tum_fr1_rpy_first40", "tum", 40, FR1, True),
    (DESK, "tum", 9, FR1, True),
    (KITCHEN, "7scenes", 200, SEVEN, False),
    (CABINET, "tum_keyframes", 58, FR3, True),
]


def need(name: str) -> Path:
    return shared_seq(name)


@pytest.fixture
def kitchen(tmp_path: Path) -> Path:
    """A 200-frame 7-Scenes-layout folder (the real kitchen when the extended set is here, else shipped TUM frames)."""
    return seven_scenes_folder(tmp_path / "kitchen", 200)


def prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("profusion-prefetch-") and t.is_alive()]


# --- the shared sequences --------------------------------------------------------------------------

@pytest.mark.parametrize("name,layout,n,k,stamps", SEQUENCES, ids=lambda v: v if isinstance(v, str) and "_" in v else None)
def test_shared_sequence_opens(name: str, layout: str, n: int, k: tuple, stamps: bool) -> None:
    folder = need(name)
    ds = open_dataset(folder)
    assert isinstance(ds, Dataset)
    assert detect_layout(folder) == layout and ds.layout == layout
    assert ds.name == folder.name
    assert len(ds) == n and ds.indices == list(range(n))
    assert ds.intrinsics.as_tuple() == pytest.approx(k)
    assert (ds.intrinsics.width, ds.intrinsics.height) == (640, 480)
    assert ds.has_timestamps is stamps
    assert ds.depth_scale == (1000.0 if layout == "7scenes" else 5000.0)

    f = ds[0]
    assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
    assert f.color is not None and f.color.dtype == np.uint8 and f.color.shape == (480, 640, 3)
    valid = f.depth[f.depth > 0]
    assert valid.size > 0.5 * f.depth.size
    assert 0.5 < float(np.median(valid)) < 4.0
    assert float(valid.max()) < 10.0
    assert f.intrinsics == ds.intrinsics and f.index == 0
    assert f.T_world_cam_gt is not None and f.T_world_cam_gt.shape == (4, 4)

    gt = ds.groundtruth()
    assert gt is not None
    ts, poses = gt
    assert poses.shape == (len(ts), 4, 4) and len(ts) >= n
    assert np.all(np.diff(ts) > 0)
    R = poses[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-3
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-3
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])
    stamps_kept = ds.timestamps
    assert np.all(np.diff(stamps_kept) > 0)
    if not stamps:
        assert np.array_equal(stamps_kept, np.arange(n, dtype=float))
    # the frame's GT pose is the GT pose at its time
    j = int(np.argmin(np.abs(ts - f.timestamp)))
    assert abs(ts[j] - f.timestamp) <= 0.02
    assert np.allclose(f.T_world_cam_gt, poses[j])


def test_tum_association_matches_associate_py() -> None:
    rpy = need(RPY)
    ds = open_dataset(rpy)
    ref = [line.split() for line in (rpy / "associations.txt").read_text().splitlines() if line.strip()]
    assert len(ref) == len(ds) == 20
    for f, (t_rgb, rgb, t_dep, dep) in zip(ds, ref):
        assert abs(f.meta["timestamp_rgb"] - f.timestamp) < 0.02
        assert f.timestamp == pytest.approx(float(t_dep), abs=1e-9)
        assert f.meta["timestamp_rgb"] == pytest.approx(float(t_rgb), abs=1e-9)
        assert Path(f.meta["depth_path"]).name == Path(dep).name
        assert Path(f.meta["color_path"]).name == Path(rgb).name
    desk = open_dataset(need(DESK))
    diffs = [abs(r["timestamp_rgb"] - r["timestamp_depth"]) for r in (desk[i].meta for i in range(len(desk)))]
    assert max(diffs) < 0.02


def test_associate_is_greedy_one_to_one() -> None:
    # 0.010 is closer to 0.012 than 0.0 is, so 0.0 stays unmatched; 0.05 has no partner within 0.02.
    assert associate([0.0, 0.010, 0.05], [0.012, 0.1]) == [(1, 0)]
    assert associate([0.3, 0.1, 0.2], [0.2, 0.1, 0.3]) == [(1, 1), (2, 0), (0, 2)]
    assert associate([0.0], [0.02]) == []  # strictly below max_difference


def test_seven_scenes_pose_file(kitchen: Path) -> None:
    ds = open_dataset(kitchen, stride=50)
    assert len(ds) == 4
    for f in ds:
        T = np.loadtxt(kitchen / f"frame-{f.index:06d}.pose.txt")
        assert np.allclose(f.T_world_cam_gt, T) and f.timestamp == float(f.index)


def test_keyframe_rows() -> None:
    cabinet = need(CABINET)
    cab = open_dataset(cabinet, max_frames=3)
    rows = np.loadtxt(cabinet / "truth_cam_poses.txt")
    for f in cab:
        assert f.timestamp == rows[f.index, 0]
        assert np.allclose(f.T_world_cam_gt[:3, 3], rows[f.index, 1:4])


# --- selection -------------------------------------------------------------------------------------

def test_stride_drop_max_frames(kitchen: Path) -> None:
    KITCHEN = kitchen
    ds = open_dataset(KITCHEN, stride=3)
    assert len(ds) == 67 and ds.indices[:3] == [0, 3, 6] and ds.indices[-1] == 198
    a = open_dataset(KITCHEN, drop=0.5, seed=7)
    b = open_dataset(KITCHEN, drop=0.5, seed=7)
    c = open_dataset(KITCHEN, drop=0.5, seed=8)
    assert len(a) == 100 and a.indices == b.indices and a.indices != c.indices
    assert a.indices[0] == 0 and a.indices == sorted(set(a.indices))
    d = open_dataset(KITCHEN, stride=2, drop=0.25, seed=1, max_frames=10)
    assert len(d) == 10 and d.indices[0] == 0 and all(i % 2 == 0 for i in d.indices)
    assert d.indices == select_indices(200, stride=2, drop=0.25, seed=1)[:10]
    assert len(open_dataset(KITCHEN, max_frames=5000)) == 200
    assert select_indices(1, drop=0.9) == [0]
    for bad in ({"stride": 0}, {"stride": 1.5}, {"drop": 1.0}, {"drop": -0.1}, {"max_frames": 0},
                {"depth_scale": 0}, {"depth_scale": float("nan")}, {"layout": "kitti"}):
        with pytest.raises(DatasetArgumentError) as ei:
            open_dataset(KITCHEN, **bad)
        assert isinstance(ei.value, ValueError) and isinstance(ei.value, DatasetError)


def test_overrides(kitchen: Path) -> None:
    KITCHEN = kitchen
    base = open_dataset(KITCHEN, max_frames=1)[0]
    half = open_dataset(KITCHEN, max_frames=1, depth_scale=2000)[0]
    assert np.allclose(half.depth, base.depth / 2)
    intr = Intrinsics(600.0, 601.0, 321.0, 241.0, 640, 480)
    assert open_dataset(KITCHEN, intrinsics=intr).intrinsics == intr
    assert open_dataset(KITCHEN, intrinsics="tum_fr3").intrinsics.as_tuple() == pytest.approx(FR3)
    if (extended_root() / CABINET).is_dir():
        assert open_dataset(extended_root() / CABINET, layout="tum_keyframes").layout == "tum_keyframes"
    with pytest.raises(CalibrationError, match="640x480"):
        open_dataset(KITCHEN, intrinsics=intr.scaled(0.5))


# --- corrupt and odd frames ------------------------------------------------------------------------

def copy_7scenes(dst: Path, n: int) -> Path:
    return seven_scenes_folder(dst, n)


def test_corrupt_frames_are_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    seq = copy_7scenes(tmp_path / "kitchen5", 6)
    (seq / "frame-000002.depth.png").write_bytes(b"\x89PNG garbage, not an image" * 10)
    cv2.imwrite(str(seq / "frame-000003.depth.png"), np.full((480, 640), 7, np.uint8))  # 8-bit depth
    cv2.imwrite(str(seq / "frame-000004.color.jpg"), np.zeros((240, 320, 3), np.uint8))  # size mismatch
    raw = cv2.imread(str(seq / "frame-000005.depth.png"), cv2.IMREAD_UNCHANGED)
    raw[:10] = 65535
    cv2.imwrite(str(seq / "frame-000005.depth.png"), raw)
    ds = open_dataset(seq)
    assert len(ds) == 6
    with caplog.at_level(logging.WARNING, logger="profusion_live.datasets.base"):
        frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 5]
    assert [i for i, _ in ds.skipped] == [2, 3, 4]
    assert "uint8" in ds.skipped[1][1] and "colour" in ds.skipped[2][1]
    assert sum("skipping frame" in r.getMessage() for r in caplog.records) == 3
    assert np.all(frames[2].depth[:10] == 0) and np.median(frames[2].depth[10:][frames[2].depth[10:] > 0]) > 0.5
    again = list(ds.iter_frames(prefetch=2))
    assert [f.index for f in again] == [0, 1, 5] and [i for i, _ in ds.skipped] == [2, 3, 4]
    with pytest.raises(DatasetError, match="frame 2"):
        ds[2]


def test_all_frames_unreadable_raises(tmp_path: Path) -> None:
    seq = copy_7scenes(tmp_path / "bad", 2)
    for i in range(2):
        (seq / f"frame-{i:06d}.depth.png").write_bytes(b"junk")
    ds = open_dataset(seq)
    with pytest.raises(DatasetError, match="all 2 frames were unreadable"):
        list(ds)


# --- errors ----------------------------------------------------------------------------------------

def test_path_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nope")
    (tmp_path / "file.tgz").write_text("x")
    with pytest.raises(DatasetError, match="not a directory"):
        open_dataset(tmp_path / "file.tgz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"unknown dataset layout.*rgb\.txt.*frame-NNNNNN"):
        detect_layout(tmp_path / "empty")
    with pytest.raises(DatasetError, match="has no frames"):
        open_dataset(tmp_path / "empty", layout="7scenes")
    (tmp_path / "empty" / "seq-01").mkdir()
    (tmp_path / "empty" / "seq-01" / "frame-000000.depth.png").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"seq-01 \(7scenes\)"):
        open_dataset(tmp_path / "empty")


def test_tum_errors(tmp_path: Path) -> None:
    RPY = need("tum_fr1_rpy_first20")
    seq = tmp_path / "unnamed_sequence"
    shutil.copytree(RPY / "depth", seq / "depth")
    shutil.copytree(RPY / "rgb", seq / "rgb")
    for name in ("rgb.txt", "depth.txt"):  # drop the '# file: ...freiburg1...' header
        lines = (RPY / name).read_text().splitlines()
        (seq / name).write_text("\n".join(line for line in lines if not line.startswith("#")) + "\n")
    with pytest.raises(CalibrationError, match="intrinsics"):
        open_dataset(seq)
    assert open_dataset(seq, intrinsics="tum_fr1").intrinsics.as_tuple() == pytest.approx(FR1)
    # ground truth covering only the first 0.1 s: later frames get no GT pose (nearest must be < 0.02 s)
    gt_lines = [line for line in (RPY / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    t0 = open_dataset(seq, intrinsics="tum_fr1", max_frames=1).timestamps[0]
    (seq / "groundtruth.txt").write_text("\n".join(x for x in gt_lines if float(x.split()[0]) < t0 + 0.1) + "\n")
    has_gt = [f.T_world_cam_gt is not None for f in open_dataset(seq, intrinsics="tum_fr1", stride=5)]
    assert has_gt[0] and not any(has_gt[2:])
    (seq / "calibration.txt").write_text("525 525 319.5 239.5\n")
    assert open_dataset(seq).intrinsics.as_tuple() == (525, 525, 319.5, 239.5)
    (seq / "calibration.txt").write_text("nan 525 319.5 239.5\n")
    with pytest.raises(CalibrationError):
        open_dataset(seq)
    (seq / "calibration.txt").unlink()
    (seq / "depth.txt").write_text("100.0 depth/x.png\n")
    with pytest.raises(DatasetError, match="no frames"):
        open_dataset(seq, intrinsics="tum_fr1")


def test_nan_and_bad_profiles(tmp_path: Path, kitchen: Path) -> None:
    KITCHEN = kitchen
    good = tmp_path / "good.yaml"
    save_profile(good, Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480), camera_name="k", depth_scale=1000)
    assert load_profile(good) == (Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480), 1000.0)
    text = good.read_text()
    for i, bad in enumerate([text.replace("585.0", ".nan", 1), text.replace("585.0", "nan", 1),
                             text.replace("585.0", "0.0", 1), text.replace("585.0", "-5.0", 1),
                             text.replace("585.0", "abc", 1), "camera_name: x\nimage_width: [\n"]):
        p = tmp_path / f"bad{i}.yaml"
        p.write_text(bad)
        with pytest.raises(CalibrationError):
            load_profile(p)
        with pytest.raises(CalibrationError):
            open_dataset(KITCHEN, intrinsics=p)
    with pytest.raises(CalibrationError, match="not found"):
        load_profile("no_such_camera")


def test_profiles() -> None:
    names = list_profiles()
    for n in ("tum_fr1", "tum_fr2", "tum_fr3", "7scenes", "fastcamo_synth", "orbbec_femto_bolt_640x576_nfov"):
        assert n in names
        intr, scale = load_profile(n)
        assert intr.fx > 0 and scale in (1000.0, 5000.0)
    assert load_profile("tum_fr3")[0].as_tuple() == FR3 and load_profile("tum_fr2.yaml")[0].cx == 325.1
    assert load_profile("fastcamo_synth")[0].as_tuple() == (320.0, 320.0, 319.5, 239.5)
    if (extended_root() / CABINET).is_dir():  # OpenCV/ORB-SLAM style file with '%YAML:1.0' and Camera.fx keys, no size
        intr, scale = load_profile(extended_root() / CABINET / "TUM3.yaml", size=(640, 480))
        assert intr.as_tuple() == FR3 and scale == 5000.0


# --- synthetic ETH3D / FastCaMo / Femto folders built from real 7-Scenes frames ---------------------

def _pose_line(i: int) -> str:
    return f"{0.1 * i} 0.2 0.3 0 0 0 1"


def test_eth3d_fastcamo_femto_layouts(tmp_path: Path) -> None:
    KITCHEN = seven_scenes_folder(tmp_path / "k3", 3)
    depth = [cv2.imread(str(KITCHEN / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED) for i in range(3)]
    color = [cv2.imread(str(KITCHEN / f"frame-{i:06d}.color.jpg")) for i in range(3)]

    eth = tmp_path / "eth3d_seq"
    (eth / "rgb").mkdir(parents=True)
    (eth / "depth").mkdir()
    assoc, gt = [], []
    for i in range(3):
        t = 100.0 + i / 30
        cv2.imwrite(str(eth / "rgb" / f"{t:.6f}.png"), color[i])
        cv2.imwrite(str(eth / "depth" / f"{t:.6f}.png"), (depth[i].astype(np.uint32) * 5).astype(np.uint16))
        assoc.append(f"{t:.6f} rgb/{t:.6f}.png {t:.6f} depth/{t:.6f}.png")
        gt.append(f"{t + 0.001:.6f} {_pose_line(i)}")
    (eth / "associated.txt").write_text("\n".join(assoc) + "\n")
    (eth / "rgb.txt").write_text("")
    (eth / "depth.txt").write_text("")
    (eth / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n")
    (eth / "calibration.txt").write_text("585 586 320 240\n")
    ds = open_dataset(eth)
    assert ds.layout == "eth3d" and len(ds) == 3 and ds.depth_scale == 5000 and ds.has_timestamps
    assert ds.intrinsics.as_tuple() == (585, 586, 320, 240)
    frames = list(ds)
    ref = depth[1].astype(np.float32) / 1000
    assert np.allclose(frames[1].depth, ref, atol=1e-6)
    assert frames[2].T_world_cam_gt[0, 3] == pytest.approx(0.2)

    fc = tmp_path / "fastcamo_seq"
    (fc / "color").mkdir(parents=True)
    (fc / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(fc / "color" / f"{i:06d}.png"), color[i])
        cv2.imwrite(str(fc / "depth" / f"{i:06d}.png"), depth[i])
    (fc / "notes.txt").write_text("rendered with blender\n")
    (fc / "traj.txt").write_text("\n".join(f"{i} {_pose_line(i)}" for i in range(3)) + "\n")
    ds = open_dataset(fc)
    assert ds.layout == "fastcamo" and not ds.has_timestamps and ds.depth_scale == 1000
    assert ds.intrinsics.as_tuple() == (320.0, 320.0, 319.5, 239.5)
    ts, poses = ds.groundtruth()
    assert list(ts) == [0.0, 1.0, 2.0] and poses[2][0, 3] == pytest.approx(0.2)
    f2 = ds[2]
    assert f2.timestamp == 2.0 and np.allclose(f2.T_world_cam_gt, poses[2])
    assert np.array_equal(f2.color, cv2.cvtColor(color[2], cv2.COLOR_BGR2RGB))

    fm = tmp_path / "femto_rec"
    (fm / "color").mkdir(parents=True)
    (fm / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(fm / "depth" / f"depth_{i:06d}.png"), depth[i])
        if i != 1:
            cv2.imwrite(str(fm / "color" / f"color_{i:06d}.jpg"), color[i])
    assert detect_layout(fm) == "femto"
    with pytest.raises(CalibrationError, match="--intrinsics"):
        open_dataset(fm)
    ds = open_dataset(fm, intrinsics=Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
    assert ds.depth_scale == 1000 and ds.groundtruth() is None
    frames = list(ds)
    assert len(frames) == 3 and frames[1].color is None and frames[0].color is not None
    (fm / "config.yaml").write_text("fps: 30\n")  # not a calibration: ignored
    save_profile(fm / "camera_calibration.yaml", Intrinsics(501.0, 502.0, 320.0, 240.0, 640, 480),
                 camera_name="femto", depth_scale=1000)
    assert open_dataset(fm).intrinsics.fx == 501.0
    with pytest.raises(CalibrationError):  # the nominal 640x576 profile does not fit 640x480 images
        open_dataset(fm, intrinsics="orbbec_femto_bolt_640x576_nfov")


# --- prefetch --------------------------------------------------------------------------------------

def test_iter_frames_prefetch_identical_and_closes() -> None:
    ds = open_dataset(need(RPY), max_frames=12)
    plain = list(ds)
    fetched = list(ds.iter_frames(prefetch=3))
    assert len(fetched) == len(plain) == 12
    for a, b in zip(plain, fetched):
        assert a.index == b.index and a.timestamp == b.timestamp
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.color, b.color)
        assert np.array_equal(a.T_world_cam_gt, b.T_world_cam_gt)
    assert not prefetch_threads()

    gen = ds.iter_frames(prefetch=2)
    first = next(gen)
    assert first.index == 0 and len(prefetch_threads()) == 1
    gen.close()
    assert not prefetch_threads()

    for f in ds.iter_frames(prefetch=1):  # consumer breaks out of a for loop
        if f.index == 2:
            break
    del f
    assert not prefetch_threads()
    with pytest.raises(DatasetArgumentError):
        next(ds.iter_frames(prefetch=0))
