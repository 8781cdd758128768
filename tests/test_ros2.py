"""ROS 2 bags in and out (rosbags), and the frame tree of recordings: every frame_id reachable from world."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.capture import mcap_io
from profusion_live.capture.convert import convert_dataset
from profusion_live.capture.recorder import record
from profusion_live.capture.replay import DatasetSource
from profusion_live.cli.main import main
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.errors import RecordingError

rosbags = pytest.importorskip("rosbags", reason="ROS 2 bag support needs `pip install rosbags` (the ros2 extra)")
DESK = "tum_fr1_desk_first9"


def _orbbec_style_bag(dst: Path, seq: Path, *, depth: str = "32FC1", n: int = 9, info: bool = True) -> Path:
    """A rosbag2 written by rosbags' own writer with OrbbecSDK_ROS2's topic names and message types."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Image, Info, Header, Time = (T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"],
                                 T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"])
    RoI = T["sensor_msgs/msg/RegionOfInterest"]
    frames = list(open_dataset(seq, max_frames=n))
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cc = w.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=ts)
        cd = w.add_connection("/camera/depth/image_raw", Image.__msgtype__, typestore=ts)
        ci = w.add_connection("/camera/color/camera_info", Info.__msgtype__, typestore=ts)
        ci_imu = w.add_connection("/camera/imu", "sensor_msgs/msg/Imu", typestore=ts)
        Imu, V3, Q = T["sensor_msgs/msg/Imu"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        for f in frames:
            t = int(round(f.timestamp * 1e6)) * 1000
            tc = int(round(f.meta["timestamp_rgb"] * 1e6)) * 1000
            hdr = lambda s, fid: Header(stamp=Time(sec=s // 10**9, nanosec=s % 10**9), frame_id=fid)  # noqa: E731
            if depth == "32FC1":
                d = np.ascontiguousarray(f.depth.astype("<f4"))
                step = 4 * d.shape[1]
            else:
                d = np.ascontiguousarray(np.round(f.depth * 1000).astype("<u2"))
                step = 2 * d.shape[1]
            w.write(cd, t, ts.serialize_cdr(Image(header=hdr(t, "camera_color_optical_frame"), height=480, width=640,
                                                  encoding=depth, is_bigendian=0, step=step,
                                                  data=np.frombuffer(d.tobytes(), np.uint8)), Image.__msgtype__))
            w.write(cc, tc, ts.serialize_cdr(Image(header=hdr(tc, "camera_color_optical_frame"), height=480, width=640,
                                                   encoding="bgr8", is_bigendian=0, step=3 * 640,
                                                   data=np.frombuffer(np.ascontiguousarray(f.color[..., ::-1]).tobytes(),
                                                                      np.uint8)), Image.__msgtype__))
            for k in (1, 2):  # two gyro+accel samples just before each depth image (the first frame's too)
                ti = t - k * 5_000_000
                w.write(ci_imu, ti, ts.serialize_cdr(Imu(
                    header=hdr(ti, "camera_gyro_optical_frame"), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=np.array([-1.0] + [0.0] * 8),
                    angular_velocity=V3(x=0.1 * k, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=V3(x=0.0, y=9.81, z=0.0),
                    linear_acceleration_covariance=np.zeros(9)), Imu.__msgtype__))
            if info:
                K = f.intrinsics
                w.write(ci, tc, ts.serialize_cdr(Info(
                    header=hdr(tc, "camera_color_optical_frame"), height=480, width=640, distortion_model="plumb_bob",
                    d=np.array(K.dist, dtype=np.float64), k=np.array(K.K, dtype=np.float64).reshape(-1),
                    r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0,
                    roi=RoI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)), Info.__msgtype__))
    return dst


def test_orbbec_ros2_bag_replays_to_the_folder_trajectory(tmp_path: Path) -> None:
    """Aligned depth on OrbbecSDK_ROS2's topics (frame ids equal, the colour camera_info): the same frames as the
    folder, so the same trajectory bit for bit (32FC1 depth is lossless)."""
    from profusion_live.capture.rosbag import RosbagDataset
    from profusion_live.pipeline.reconstruct import reconstruct_dataset

    seq = shared_seq(DESK)
    bag = _orbbec_style_bag(tmp_path / "desk_bag", seq)
    rb = RosbagDataset(bag)
    assert (rb.depth_topic, rb.color_topic, rb.info_topic) == (
        "/camera/depth/image_raw", "/camera/color/image_raw", "/camera/color/camera_info")
    ref = list(open_dataset(seq))
    got = list(rb)
    assert len(got) == 9
    for a, b in zip(ref, got):
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.color, b.color)
        assert b.meta["device_ts_ns"] == round(a.timestamp * 1e6) * 1000
    assert rb.intrinsics.as_tuple() == pytest.approx(ref[0].intrinsics.as_tuple())
    # sensor_msgs/Imu: the samples before each depth image arrive with that frame, as ImuSample
    assert rb.imu_topic == "/camera/imu" and all(len(b.meta["imu"]) == 2 for b in got)
    s0 = got[3].meta["imu"][0]
    assert s0.gyro == pytest.approx((0.2, 0.0, 0.0)) and s0.accel == pytest.approx((0.0, 9.81, 0.0))
    assert s0.t_ns == got[3].meta["device_ts_ns"] - 10_000_000 and s0.frame == "imu"
    strided = list(RosbagDataset(bag, stride=2))  # skipped frames hand their samples on
    assert [len(b.meta["imu"]) for b in strided] == [2, 4, 4, 4, 4]
    cfg = load_config().with_overrides(volume=dict(voxel_size=0.02, dims=(128, 128, 128)))
    rb2 = RosbagDataset(bag)  # its own camera_info
    fa = reconstruct_dataset(open_dataset(seq), tmp_path / "folder", cfg, progress=False, mesh=False)
    fb = reconstruct_dataset(rb2, tmp_path / "bag", cfg, progress=False, mesh=False)
    ta = (tmp_path / "folder" / "trajectory.txt").read_text()
    assert ta == (tmp_path / "bag" / "trajectory.txt").read_text()
    assert fa["tracked"] == fb["tracked"] == 8 and fa["frames"] == fb["frames"] == 9
    # 16UC1 millimetres (what the camera driver publishes) through the CLI: within a millimetre of the folder
    bag16 = _orbbec_style_bag(tmp_path / "desk_bag16", seq, depth="16UC1", n=3)
    assert main(["replay", str(bag16), "--out", str(tmp_path / "b16"), "-q", "--dims", "128", "128", "128",
                 "--voxel-size", "0.02"]) == 0
    d16 = next(iter(RosbagDataset(bag16))).depth
    assert np.abs(d16 - ref[0].depth).max() <= 0.0005 + 1e-6


def test_bag_errors_are_one_line(tmp_path: Path) -> None:
    from profusion_live.capture.rosbag import RosbagDataset

    seq = shared_seq(DESK)
    bag = _orbbec_style_bag(tmp_path / "noinfo", seq, n=2, info=False)
    with pytest.raises(RecordingError, match="no camera_info"):
        RosbagDataset(bag)
    assert main(["replay", str(bag), "--out", str(tmp_path / "x"), "-q"]) == 1
    with pytest.raises(RecordingError, match="--topics"):
        RosbagDataset(bag, topics="depth=nope")


def test_convert_to_ros2_reads_back_with_rosbags(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    seq = shared_seq(DESK)
    out = tmp_path / "desk_ros2"
    assert main(["convert", str(seq), "--to", "ros2", "--out", str(out), "-q", "--depth-format", "float"]) == 0
    counts: dict[tuple[str, str], int] = {}
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for c in r.connections:
            counts[(c.topic, c.msgtype)] = c.msgcount
        tf_children = set()
        for c, _t, raw in r.messages(connections=[c for c in r.connections if c.msgtype == "tf2_msgs/msg/TFMessage"]):
            tf_children |= {(tr.header.frame_id, tr.child_frame_id) for tr in r.deserialize(raw, c.msgtype).transforms}
    assert counts[("/camera/depth/image_raw", "sensor_msgs/msg/Image")] == 9
    assert counts[("/camera/color/image_raw", "sensor_msgs/msg/Image")] == 9
    assert counts[("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")] == 9
    assert counts[("/tf", "tf2_msgs/msg/TFMessage")] == 9
    gt_n = counts[("/groundtruth", "tf2_msgs/msg/TFMessage")]
    assert 9 < gt_n < 300  # 100 Hz over 0.27 s + 2 s: only the images' time range (+ 1 s), not the 2335 poses of the whole sequence
    assert {("world", "camera_color"), ("camera_color", "camera_depth"), ("world", "camera_color_gt")} <= tf_children
    # and it replays, with the ground truth, like the folder
    assert main(["replay", str(out), "--out", str(tmp_path / "rep"), "-q", "--dims", "128", "128", "128",
                 "--voxel-size", "0.02", "--max-frames", "5"]) == 0
    assert main(["convert", str(seq), "--to", "ros2", "--out", str(out), "-q"]) == 1  # never overwritten


# ------------------------------------------------------------------------------- the frame tree
def _frame_tree(path: Path) -> tuple[set[str], dict[str, str]]:
    """(frame_ids used by images/calibrations, child -> parent from every FrameTransform) of an MCAP file."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    used: set[str] = set()
    parent: dict[str, str] = {}
    with open(path, "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if hasattr(msg, "child_frame_id"):
                parent[msg.child_frame_id] = msg.parent_frame_id
            elif getattr(msg, "frame_id", ""):
                used.add(msg.frame_id)
    return used, parent


def _reachable(frame: str, parent: dict[str, str]) -> bool:
    seen = set()
    while frame != "world":
        if frame in seen or frame not in parent:
            return False
        seen.add(frame)
        frame = parent[frame]
    return True


def test_every_used_frame_is_connected_to_world(tmp_path: Path) -> None:
    seq = shared_seq(DESK)
    conv = tmp_path / "conv.mcap"
    convert_dataset(seq, conv, max_frames=4)
    rec = tmp_path / "rec.mcap"
    record(DatasetSource(seq, max_frames=3), rec)
    for path in (conv, rec):
        used, parent = _frame_tree(path)
        assert used and {"camera_color"} <= used
        assert all(_reachable(f, parent) for f in used), (path.name, used, parent)
        assert parent.get("camera_depth") == "camera_color"
    _, parent = _frame_tree(conv)
    assert parent["camera_color_gt"] == "world" and parent["camera_color"] == "world"


def test_colour_has_its_own_stamp_and_gt_stays_in_range(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    seq = shared_seq(DESK)
    out = tmp_path / "c.mcap"
    convert_dataset(seq, out)
    ref = list(open_dataset(seq))
    stamps: dict[str, list[int]] = {}
    with open(out, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, msg in r.iter_decoded_messages(topics=[mcap_io.TOPIC_COLOR_JPEG, mcap_io.TOPIC_DEPTH,
                                                               mcap_io.TOPIC_GT]):
            stamps.setdefault(ch.topic, []).append(mcap_io._get_ts(msg))
        f.seek(0)
        st = make_reader(f).get_summary().statistics
    want_c = [round(fr.meta["timestamp_rgb"] * 1e6) * 1000 for fr in ref]
    want_d = [round(fr.timestamp * 1e6) * 1000 for fr in ref]
    assert stamps[mcap_io.TOPIC_COLOR_JPEG] == want_c and stamps[mcap_io.TOPIC_DEPTH] == want_d
    assert want_c != want_d
    g = stamps[mcap_io.TOPIC_GT]
    assert min(g) >= min(want_d) - 1_000_000_000 and max(g) <= max(want_d) + 1_000_000_000
    assert (st.message_end_time - st.message_start_time) / 1e9 < 3.0  # not the sequence's 23 s of ground truth
    with open(out, "rb") as f:  # the data-section CRC is computed (non-zero in the DataEnd record)
        from mcap.records import DataEnd
        from mcap.stream_reader import StreamReader

        crcs = [rec.data_section_crc for rec in StreamReader(f).records if isinstance(rec, DataEnd)]
    assert crcs and crcs[0] != 0
