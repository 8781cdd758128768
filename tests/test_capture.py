"""Capture backends against fakes at the SDK boundary, the real OpenNI2 Dummy device, `profusion devices`."""
from __future__ import annotations

import enum
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.capture.replay import DatasetSource
from profusion_live.cli.main import main
from profusion_live.errors import DeviceError




# ------------------------------------------------------------------------------------- devices
class _FakeUsbDev:
    def __init__(self, pid: int, serial: str | None, error: Exception | None = None) -> None:
        self.idVendor, self.idProduct, self.bus, self.address = 0x2BC5, pid, 2, 7
        self._serial, self._error = serial, error

    @property
    def serial_number(self) -> str | None:
        if self._error is not None:
            raise self._error
        return self._serial


def _fake_usb_core(devs=None, exc: Exception | None = None):
    calls = []

    def find(find_all=False, idVendor=None, **kw):
        calls.append(idVendor)
        if exc is not None:
            raise exc
        return iter([d for d in devs or [] if d.idVendor == idVendor])

    return types.SimpleNamespace(find=find, calls=calls)


@pytest.fixture
def no_sdks(monkeypatch):
    """No Orbbec SDK, no OpenNI2 library, no USB cameras, no /dev/video*: a machine without a camera."""
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", None)
    monkeypatch.setenv("OPENNI2_REDIST", "/nonexistent")
    import profusion_live.capture.openni2 as on2
    import profusion_live.capture.v4l2 as v4

    monkeypatch.setattr(on2, "LIB_DIRS", ())
    monkeypatch.setattr(v4, "list_video_devices", lambda: [])
    import usb.core

    fake = _fake_usb_core([])
    monkeypatch.setattr(usb.core, "find", fake.find)
    return fake


def test_devices_without_camera_is_helpful_and_exits_0(no_sdks, capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "No depth camera found" in out
    assert "99-profusion-orbbec.rules" in out and "udevadm" in out
    assert "pyorbbecsdk2" in out  # says how to get the SDK backend
    assert no_sdks.calls == [0x2BC5]
    assert (Path(__file__).resolve().parents[1] / "drivers" / "99-profusion-orbbec.rules").is_file()


def test_devices_without_libusb_does_not_crash(no_sdks, monkeypatch, capsys):
    import usb.core

    class NoBackendError(Exception):
        pass

    monkeypatch.setattr(usb.core, "find", _fake_usb_core(exc=NoBackendError("No backend available")).find)
    assert main(["devices", "--no-sdk"]) == 0
    out = capsys.readouterr().out
    assert "USB enumeration failed" in out and "libusb" in out and "No depth camera found" in out


def test_devices_lists_orbbec_models_and_explains_permissions(no_sdks, monkeypatch, capsys):
    import usb.core

    devs = [_FakeUsbDev(0x066B, None, ValueError("The device has no langid (permission issue, no string descriptors "
                                                  "supported or device error)")),
            _FakeUsbDev(0x0670, "AY1234")]
    monkeypatch.setattr(usb.core, "find", _fake_usb_core(devs).find)
    assert main(["devices", "--no-sdk"]) == 0
    out = capsys.readouterr().out
    assert "Femto Bolt" in out and "no permission" in out and "udevadm" in out
    assert "Gemini 2" in out and "AY1234" in out
    assert "No depth camera found" not in out


def test_record_unknown_camera_is_one_line_error(tmp_path, capsys):
    assert main(["record", "--camera", "kinect9000", "--out", str(tmp_path / "x.mcap")]) == 1
    err = capsys.readouterr().err
    assert "unknown camera" in err and err.count("\n") == 1


# ------------------------------------------------------------------------------ replay source
def test_dataset_source_paces_loops_and_ends(tmp_path):
    seq = shared_seq("tum_fr1_desk_first9")
    src = DatasetSource(seq, max_frames=3, fps=20.0)
    with src:
        t0 = time.monotonic()
        frames = list(src.frames())
        dt = time.monotonic() - t0
    assert [f.index for f in frames] == [0, 1, 2] and src.end_of_stream
    assert dt >= 0.09  # 3 frames at 20 fps: 2 periods at least
    assert src.read(0.01) is None
    m = src.metadata
    assert m.backend == "replay-folder" and m.depth_scale == 5000.0 and m.intrinsics.width == 640
    for f in frames:
        assert f.depth.dtype == np.float32 and f.color.dtype == np.uint8
        assert isinstance(f.meta["device_ts_ns"], int) and f.timestamp == f.meta["device_ts_ns"] / 1_000_000_000
    loop = DatasetSource(seq, max_frames=3, loop=True)
    with loop:
        got = [loop.read(1.0) for _ in range(7)]
    assert [f.index for f in got] == list(range(7)) and not loop.end_of_stream
    ts = [f.meta["device_ts_ns"] for f in got]
    assert all(b > a for a, b in zip(ts, ts[1:]))


# ---------------------------------------------------------------------------- fake Orbbec SDK
def _fake_pyorbbecsdk(tmp_path: Path, *, n_devices: int = 1, color_format: str = "MJPG"):
    """A stand-in for pyorbbecsdk (SDK v2 API names and call shapes), recording what was called."""
    ob = types.ModuleType("pyorbbecsdk")
    pkg = tmp_path / "pyorbbecsdk"
    (pkg / "config").mkdir(parents=True)
    (pkg / "config" / "OrbbecSDKConfig.xml").write_text(
        "<Config><Device><EnumerateNetDevice>true</EnumerateNetDevice></Device></Config>")
    ob.__file__ = str(pkg / "__init__.py")
    log: dict[str, list] = {"context": [], "align": [], "started": [], "stopped": 0, "enabled": [], "sync": 0}
    ob._log = log

    class OBSensorType(enum.Enum):
        DEPTH_SENSOR = 3
        COLOR_SENSOR = 2
        ACCEL_SENSOR = 5
        GYRO_SENSOR = 6

    class OBFormat(enum.Enum):
        Y16 = 1
        RGB = 2
        BGR = 3
        MJPG = 4
        YUYV = 5

    class OBStreamType(enum.Enum):
        COLOR_STREAM = 2
        DEPTH_STREAM = 3

    class OBFrameAggregateOutputMode(enum.Enum):
        FULL_FRAME_REQUIRE = 1

    class OBAlignMode(enum.Enum):
        DISABLE = 0
        HW_MODE = 1

    class OBFrameType(enum.Enum):
        ACCEL_FRAME = 1
        GYRO_FRAME = 2

    for e in (OBSensorType, OBFormat, OBStreamType, OBFrameAggregateOutputMode, OBAlignMode, OBFrameType):
        setattr(ob, e.__name__, e)

    class OBCameraIntrinsic:
        def __init__(self, fx, fy, cx, cy, w, h):
            self.fx, self.fy, self.cx, self.cy, self.width, self.height = fx, fy, cx, cy, w, h

    class OBCameraDistortion:
        k1, k2, k3, k4, k5, k6, p1, p2 = 0.1, -0.05, 0.01, 0.0, 0.0, 0.0, 0.001, -0.002

    class OBExtrinsic:
        rot = [1, 0, 0, 0, 1, 0, 0, 0, 1]
        transform = [-32.0, 0.5, 1.0]  # mm

    class VideoStreamProfile:
        def __init__(self, sensor, w, h, fmt, fps):
            self.sensor, self.w, self.h, self.fmt, self.fps = sensor, w, h, fmt, fps

        def as_video_stream_profile(self):
            return self

        def get_width(self):
            return self.w

        def get_height(self):
            return self.h

        def get_format(self):
            return self.fmt

        def get_fps(self):
            return self.fps

        def get_intrinsic(self):
            if self.sensor == OBSensorType.COLOR_SENSOR:
                return OBCameraIntrinsic(373.9, 373.6, 317.4, 186.3, self.w, self.h)
            return OBCameraIntrinsic(252.6, 252.6, 160.3, 144.2, self.w, self.h)

        def get_distortion(self):
            return OBCameraDistortion()

        def get_extrinsic_to(self, other):
            return OBExtrinsic()

    class StreamProfileList:
        def __init__(self, sensor):
            self.sensor = sensor
            if sensor == OBSensorType.DEPTH_SENSOR:
                self.profiles = [VideoStreamProfile(sensor, 320, 288, OBFormat.Y16, 30)]
            else:
                self.profiles = [VideoStreamProfile(sensor, 640, 360, OBFormat[color_format], 30)]

        def get_count(self):
            return len(self.profiles)

        def get_video_stream_profile(self, width=0, height=0, format=None, fps=0):
            for p in self.profiles:
                if (width in (0, p.w)) and (height in (0, p.h)) and format in (None, p.fmt) and fps in (0, p.fps):
                    return p
            raise RuntimeError("Invalid input, No matched video stream profile found!")

        def get_default_video_stream_profile(self):
            return self.profiles[0]

    class DeviceInfo:
        def __init__(self, i):
            self.i = i

        def get_name(self):
            return "Femto Bolt"

        def get_serial_number(self):
            return f"CL8F{self.i:04d}"

        def get_firmware_version(self):
            return "1.0.9"

        def get_pid(self):
            return 0x066B

        def get_vid(self):
            return 0x2BC5

    class SensorList:
        def get_count(self):
            return 3

        def get_type_by_index(self, i):
            return [OBSensorType.DEPTH_SENSOR, OBSensorType.COLOR_SENSOR, OBSensorType.ACCEL_SENSOR][i]

    class Device:
        def __init__(self, i):
            self.i = i

        def get_device_info(self):
            return DeviceInfo(self.i)

        def get_sensor_list(self):
            return SensorList()

    class DeviceList:
        def get_count(self):
            return n_devices

        def get_device_by_index(self, i):
            if i >= n_devices:
                raise RuntimeError("index out of range")
            return Device(i)

    class Context:
        def __init__(self, config_path: str = ""):
            log["context"].append(config_path)

        def query_devices(self):
            return DeviceList()

    class Frame:
        def __init__(self, kind, w, h, data, fmt, ts_us, index, scale=1.0):
            self.kind, self.w, self.h, self.data, self.fmt = kind, w, h, data, fmt
            self.ts_us, self.index, self.scale = ts_us, index, scale

        def get_width(self):
            return self.w

        def get_height(self):
            return self.h

        def get_data(self):
            return self.data

        def get_format(self):
            return self.fmt

        def get_timestamp_us(self):
            return self.ts_us

        def get_system_timestamp_us(self):
            return 1_700_000_000_000_000 + self.ts_us

        def get_index(self):
            return self.index

        def get_depth_scale(self):
            return self.scale

    class FrameSet:
        def __init__(self, depth, color, aligned=False):
            self.depth, self.color, self.aligned = depth, color, aligned

        def get_depth_frame(self):
            return self.depth

        def get_color_frame(self):
            return self.color

        def as_frame_set(self):
            return self

    class Config:
        def enable_stream(self, profile):
            log["enabled"].append(profile)

        def set_frame_aggregate_output_mode(self, mode):
            log["aggregate"] = mode

        def set_align_mode(self, mode):
            log["align_mode"] = mode

    class Pipeline:
        def __init__(self, device=None):
            if device is None:
                raise RuntimeError("No device found")
            self.device, self.n = device, 0

        def get_stream_profile_list(self, sensor):
            return StreamProfileList(sensor)

        def enable_frame_sync(self):
            log["sync"] += 1

        def start(self, config=None):
            log["started"].append(config)

        def stop(self):
            log["stopped"] += 1

        def wait_for_frames(self, timeout_ms):
            self.n += 1
            if self.n == 2:
                return None  # a timeout now and then
            dh, dw = 288, 320
            depth = (np.arange(dh * dw, dtype=np.uint16).reshape(dh, dw) % 4000 + 500).astype(np.uint16)
            depth[0, 0] = 0
            color = np.zeros((360, 640, 3), np.uint8)
            color[..., 0] = 200  # red
            if color_format == "MJPG":
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
                cdata = buf.tobytes()
            else:
                cdata = color.tobytes()
            ts = 1_000_000 + 33_333 * self.n
            return FrameSet(Frame("depth", dw, dh, depth.tobytes(), OBFormat.Y16, ts, self.n),
                            Frame("color", 640, 360, cdata, OBFormat[color_format], ts + 100, self.n))

        def get_camera_param(self):
            raise RuntimeError("not used")

    class AlignFilter:
        def __init__(self, align_to_stream):
            log["align"].append(align_to_stream)

        def process(self, frames):
            # aligned to colour: depth resampled onto the 640x360 colour grid (nearest, enough for a fake)
            d = np.frombuffer(frames.depth.data, np.uint16).reshape(frames.depth.h, frames.depth.w)
            up = cv2.resize(d, (640, 360), interpolation=cv2.INTER_NEAREST)
            f = frames.depth
            return FrameSet(Frame("depth", 640, 360, up.tobytes(), OBFormat.Y16, f.ts_us, f.index, 1.0),
                            frames.color, aligned=True)

    for c in (Context, Pipeline, Config, AlignFilter, Frame, FrameSet, OBCameraIntrinsic, OBCameraDistortion):
        setattr(ob, c.__name__, c)
    return ob


def test_orbbec_backend_against_fake_sdk(tmp_path, monkeypatch):
    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(tmp_path / "cache"))
    ob = _fake_pyorbbecsdk(tmp_path / "site")
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
    from profusion_live.capture.backends import open_source
    from profusion_live.capture.orbbec import OrbbecSource

    src = open_source("orbbec", fps=30)
    assert isinstance(src, OrbbecSource)
    with src:
        m = src.metadata
        frames = [f for f in (src.read(0.1) for _ in range(4)) if f is not None]
    # network discovery switched off through a config copy
    cfg_path = ob._log["context"][0]
    assert cfg_path and "<EnumerateNetDevice>false</EnumerateNetDevice>" in Path(cfg_path).read_text()
    assert ob._log["align"] == [ob.OBStreamType.COLOR_STREAM] and ob._log["sync"] == 1
    assert ob._log["aggregate"] == ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE
    assert len(ob._log["enabled"]) == 2 and ob._log["stopped"] == 1
    assert m.backend == "orbbec" and m.model == "Femto Bolt" and m.serial == "CL8F0000" and m.firmware == "1.0.9"
    assert m.registered and m.has_imu is False  # IMU present but not requested
    # aligned depth uses the colour profile's intrinsics; Orbbec k1..k6,p1,p2 -> OpenCV order
    assert (m.intrinsics.fx, m.intrinsics.width, m.intrinsics.height) == (373.9, 640, 360)
    assert m.intrinsics.dist == (0.1, -0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0)
    assert m.extra["T_color_depth_raw"][0][3] == pytest.approx(-0.032)  # mm -> m
    assert len(frames) == 3  # one wait_for_frames timed out
    f = frames[0]
    assert f.depth.shape == (360, 640) and f.depth.dtype == np.float32 and f.depth[0, 0] == 0.0
    assert f.depth[0, 2] == pytest.approx(0.501)  # raw 501 (1 mm per unit) after the 2x nearest upsampling
    assert f.color.shape == (360, 640, 3) and abs(int(f.color[100, 100, 0]) - 200) < 8  # MJPG decoded to RGB
    assert f.meta["device_ts_ns"] == (1_000_000 + 33_333) * 1000 and f.timestamp == pytest.approx(1.033333)
    assert f.meta["host_ts_ns"] > 1.6e18 and f.meta["seq"] == 1


def test_orbbec_backend_serial_selection_and_no_device(tmp_path, monkeypatch):
    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(tmp_path / "cache"))
    from profusion_live.capture.orbbec import OrbbecSource, list_orbbec

    ob = _fake_pyorbbecsdk(tmp_path / "a", n_devices=2, color_format="RGB")
    assert [d["serial"] for d in list_orbbec(ob)] == ["CL8F0000", "CL8F0001"]
    src = OrbbecSource("CL8F0001", sdk=ob, align="none")
    with src:
        f = src.read(0.1)
    assert src.metadata.serial == "CL8F0001" and not src.metadata.registered
    assert f.depth.shape == (288, 320) and f.color is None  # unregistered colour stays out of the RGB-D frame
    assert src.metadata.intrinsics.fx == 252.6
    with pytest.raises(DeviceError, match="serial NOPE"):
        OrbbecSource("NOPE", sdk=ob).open()
    with pytest.raises(DeviceError, match="no Orbbec camera found"):
        OrbbecSource(sdk=_fake_pyorbbecsdk(tmp_path / "b", n_devices=0)).open()


def test_orbbec_missing_sdk_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", None)
    from profusion_live.capture.orbbec import OrbbecSource

    with pytest.raises(DeviceError, match="--no-deps pyorbbecsdk2"):
        OrbbecSource().open()


# ----------------------------------------------------------------------------------- OpenNI2
def _fake_openni2(*, orbbec_params: bool = True):
    """A stand-in for ``openni.openni2`` (same function and attribute names) with one Astra device."""
    import ctypes

    n2 = types.SimpleNamespace()
    state = {"init": False, "registration": None, "started": [], "mirroring": []}
    n2._state = state
    n2.PIXEL_FORMAT_DEPTH_1_MM, n2.PIXEL_FORMAT_DEPTH_100_UM, n2.PIXEL_FORMAT_RGB888 = 100, 101, 200
    n2.IMAGE_REGISTRATION_DEPTH_TO_COLOR = 1
    n2.is_initialized = lambda: state["init"]
    n2.initialize = lambda d=None: state.update(init=True, dir=d)
    n2.get_version = lambda: types.SimpleNamespace(major=2, minor=3, maintenance=0, build=63)

    class Frame:
        def __init__(self, kind, n):
            self.frameIndex, self.timestamp = n, 33_000 * n
            self.width, self.height = 640, 480
            if kind == "depth":
                arr = np.full((480, 640), 1234, np.uint16)
                arr[:, :10] = 0
                self.stride = 1280
                self._buf = (ctypes.c_uint16 * arr.size).from_buffer_copy(arr.tobytes())
            else:
                arr = np.zeros((480, 640, 3), np.uint8)
                arr[..., 1] = 77
                self.stride = 1920
                self._buf = (ctypes.c_uint8 * arr.size).from_buffer_copy(arr.tobytes())

        def get_buffer_as_uint16(self):
            return self._buf

        def get_buffer_as_uint8(self):
            return self._buf

    class Stream:
        def __init__(self, kind):
            self.kind, self.n, self.mode = kind, 0, None

        def configure_mode(self, w, h, fps, fmt):
            self.mode = types.SimpleNamespace(resolutionX=w, resolutionY=h, fps=fps, pixelFormat=fmt)

        def get_video_mode(self):
            return self.mode

        def set_mirroring_enabled(self, v):
            state["mirroring"].append((self.kind, v))

        def get_horizontal_fov(self):
            return 1.0226

        def get_vertical_fov(self):
            return 0.7966

        def start(self):
            state["started"].append(self.kind)

        def stop(self):
            pass

        def read_frame(self):
            self.n += 1
            return Frame(self.kind, self.n)

    class OBParams(ctypes.Structure):
        pass

    class Device:
        def __init__(self):
            self.info = types.SimpleNamespace(uri=b"2bc5/0401@1/5", vendor=b"Orbbec", name=b"Astra",
                                              usbVendorId=0x2BC5, usbProductId=0x0401)

        @classmethod
        def open_any(cls):
            return cls()

        @classmethod
        def open_file(cls, uri):
            return cls()

        @classmethod
        def enumerate_uris(cls):
            return [b"2bc5/0401@1/5"]

        def get_device_info(self):
            return self.info

        def create_depth_stream(self):
            return Stream("depth")

        def create_color_stream(self):
            return Stream("color")

        def is_image_registration_mode_supported(self, mode):
            return True

        def set_image_registration_mode(self, mode):
            state["registration"] = mode

        def set_depth_color_sync_enabled(self, v):
            state["sync"] = v

        def get_property(self, pid, rettype):
            if not orbbec_params or pid != 14:
                raise RuntimeError("ONI_STATUS_NOT_SUPPORTED")
            p = rettype()
            p.l_intr_p[:] = [577.0, 577.0, 319.0, 239.0]
            p.r_intr_p[:] = [517.0, 517.0, 318.0, 243.0]
            p.r2l_r[:] = [1, 0, 0, 0, 1, 0, 0, 0, 1]
            p.r2l_t[:] = [-25.0, 0, 0]
            return p

        def close(self):
            state["closed"] = True

    n2.Device = Device

    def wait_for_any_stream(streams, timeout=None):
        return streams[0] if streams else None

    n2.wait_for_any_stream = wait_for_any_stream
    return n2


def test_openni2_backend_against_fake_binding(tmp_path):
    from profusion_live.capture.openni2 import OpenNI2Source, list_openni2

    n2 = _fake_openni2()
    redist = tmp_path / "OpenNI2-redist"  # the fake binding stands in for the library too: an empty redist folder
    redist.mkdir()
    (redist / "libOpenNI2.so").write_bytes(b"")
    src = OpenNI2Source(binding=n2, redist=str(redist))
    with src:
        f = src.read(0.5)
    m = src.metadata
    st = n2._state
    assert st["registration"] == n2.IMAGE_REGISTRATION_DEPTH_TO_COLOR and st["sync"] is True
    assert ("depth", False) in st["mirroring"] and st["started"] == ["depth", "color"] and st["closed"]
    assert m.backend == "openni2" and m.model == "Orbbec Astra" and m.registered and m.depth_scale == 1000.0
    assert (m.intrinsics.fx, m.intrinsics.cy) == (517.0, 243.0)  # Orbbec camera params, colour side
    assert f.depth.shape == (480, 640) and f.depth[0, 0] == 0.0 and f.depth[0, 20] == pytest.approx(1.234)
    assert f.color is not None and f.color[5, 5, 1] == 77
    assert f.meta["device_ts_ns"] == 33_000_000 and f.index == 1
    assert list_openni2(binding=n2)[0]["uri"] == "2bc5/0401@1/5"
    # without Orbbec's property: intrinsics from the field of view
    src2 = OpenNI2Source(binding=_fake_openni2(orbbec_params=False), register=False, redist=str(redist))
    src2.open()
    assert src2.metadata.intrinsics.fx == pytest.approx(320 / np.tan(1.0226 / 2))
    src2.stop()


def _openni2_lib_dir() -> str | None:
    import os

    for d in (os.environ.get("OPENNI2_REDIST"), "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu"):
        if d and (Path(d) / "OpenNI2" / "Drivers").is_dir() and any(Path(d).glob("libOpenNI2.so*")):
            return d
    return None


def test_openni2_dummy_device_real_binding(tmp_path):
    pytest.importorskip("openni", reason="the openni binding is not installed (pip install openni)")
    if _openni2_lib_dir() is None:
        pytest.skip("libOpenNI2 is not installed (Debian: apt install libopenni2-0); the Dummy device needs it")
    # In a child process: OpenNI2's atexit shutdown can crash the interpreter after streams were used.
    code = textwrap.dedent(f"""
        import json, os, sys
        os.environ["PROFUSION_CACHE_DIR"] = {str(tmp_path)!r}
        from profusion_live.capture.openni2 import OpenNI2Source
        src = OpenNI2Source("Dummy", redist={_openni2_lib_dir()!r})
        cwd = os.getcwd()
        with src:
            fs = [src.read(2.0) for _ in range(3)]
        m = src.metadata
        f = fs[-1]
        print(json.dumps(dict(model=m.model, w=int(f.depth.shape[1]), h=int(f.depth.shape[0]),
            dtype=str(f.depth.dtype), ts=[x.meta["device_ts_ns"] for x in fs], idx=[x.index for x in fs],
            color=None if f.color is None else list(f.color.shape), fx=m.intrinsics.fx, cwd_kept=os.getcwd() == cwd)))
        sys.stdout.flush()
        os._exit(0)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    import json

    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert (d["w"], d["h"], d["dtype"]) == (320, 240, "float32")
    assert d["idx"] == sorted(d["idx"]) and len(set(d["ts"])) == 3 and all(t > 0 for t in d["ts"])
    assert d["color"] == [240, 320, 3] and d["fx"] > 0 and d["cwd_kept"]


def test_openni2_missing_library_is_clear(monkeypatch):
    import profusion_live.capture.openni2 as on2

    monkeypatch.setattr(on2, "LIB_DIRS", ())
    monkeypatch.delenv("OPENNI2_REDIST", raising=False)
    monkeypatch.delenv("OPENNI2_REDIST64", raising=False)
    with pytest.raises(DeviceError, match="libOpenNI2.so not found"):
        on2.OpenNI2Source(binding=types.SimpleNamespace(is_initialized=lambda: False)).open()


# -------------------------------------------------------------------------------------- V4L2
def test_v4l2_colour_only_against_fake_capture():
    from profusion_live.capture.v4l2 import V4L2Source

    class Cap:
        def __init__(self, dev, api):
            self.dev, self.props = dev, {cv2.CAP_PROP_FRAME_WIDTH: 640, cv2.CAP_PROP_FRAME_HEIGHT: 480,
                                         cv2.CAP_PROP_FPS: 30, cv2.CAP_PROP_POS_MSEC: 0}

        def isOpened(self):
            return self.dev == "/dev/video0"

        def set(self, k, v):
            self.props[k] = v

        def get(self, k):
            return self.props.get(k, 0)

        def read(self):
            self.props[cv2.CAP_PROP_POS_MSEC] += 33.0
            img = np.zeros((480, 640, 3), np.uint8)
            img[..., 0] = 255  # blue in BGR
            return True, img

        def release(self):
            pass

    fake_cv2 = types.SimpleNamespace(**{k: getattr(cv2, k) for k in dir(cv2) if k.startswith(("CAP_", "COLOR_"))})
    fake_cv2.VideoCapture, fake_cv2.cvtColor = Cap, cv2.cvtColor
    src = V4L2Source("/dev/video0", cv2_module=fake_cv2)
    with src:
        f = src.read(0.1)
    assert not src.metadata.has_depth and f.depth.shape == (480, 640) and not f.depth.any()
    assert f.color[0, 0].tolist() == [0, 0, 255] and f.meta["device_ts_ns"] == 33_000_000
    with pytest.raises(DeviceError, match="cannot open"):
        V4L2Source("/dev/video9", cv2_module=fake_cv2).open()
