"""Capture backends against fakes at the SDK boundary, the real OpenNI2 Dummy device, `profusion devices`."""
from __future__ import annotations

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


# ------------------------------------------------------------------------------ Orbbec SDK
# The Orbbec driver is tested in test_drivers.py against a fake built from the real binding's manifest.
def test_orbbec_missing_sdk_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", None)
    from profusion_live.capture.orbbec import OrbbecSource

    with pytest.raises(DeviceError, match="--no-deps pyorbbecsdk2"):
        OrbbecSource().open()


# ----------------------------------------------------------------------------------- OpenNI2
def _fake_openni2(*, orbbec_params: bool = True, registration: bool = True, params_size: int | None = None):
    """A stand-in for ``openni.openni2`` (same function and attribute names) with one Astra device."""
    import ctypes

    n2 = types.SimpleNamespace()
    state = {"init": False, "registration": None, "started": [], "mirroring": [], "calls": [], "sizes": []}
    n2._state = state
    n2.PIXEL_FORMAT_DEPTH_1_MM, n2.PIXEL_FORMAT_DEPTH_100_UM, n2.PIXEL_FORMAT_RGB888 = 100, 101, 200
    n2.IMAGE_REGISTRATION_DEPTH_TO_COLOR = 1
    n2.is_initialized = lambda: state["init"]
    n2.unload = lambda: (state.update(init=False), state["calls"].append("unload"))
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
            state["calls"].append(f"stop {self.kind}")

        def close(self):
            state["calls"].append(f"destroy {self.kind}")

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
            return registration

        def set_image_registration_mode(self, mode):
            state["registration"] = mode

        def set_depth_color_sync_enabled(self, v):
            state["sync"] = v

        def get_property(self, pid, rettype):
            state["sizes"].append(ctypes.sizeof(rettype))
            if not orbbec_params or pid != 14:
                raise RuntimeError("ONI_STATUS_NOT_SUPPORTED")
            if params_size is not None and ctypes.sizeof(rettype) != params_size:
                raise RuntimeError("ONI_STATUS_BAD_PARAMETER")  # the driver checks the buffer size
            p = rettype()
            p.l_intr_p[:] = [577.0, 577.0, 319.0, 239.0]
            p.r_intr_p[:] = [517.0, 517.0, 318.0, 243.0]
            p.r2l_r[:] = [1, 0, 0, 0, 1, 0, 0, 0, 1]
            p.r2l_t[:] = [-25.0, 0, 0]
            p.l_k[:] = [0.1, 0.2, 0.3, 0.4, 0.5]  # Orbbec order k1 k2 k3 p1 p2
            return p

        def close(self):
            state["closed"] = True
            state["calls"].append("close device")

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
    assert list_openni2(str(redist), binding=n2)[0]["uri"] == "2bc5/0401@1/5"  # re-initialises after the unload
    # shut down in order: streams stopped, then destroyed, device closed, library unloaded
    assert st["calls"] == ["stop color", "stop depth", "destroy color", "destroy depth", "close device", "unload"]
    assert st["sizes"][0] == 120  # OBCameraParams as in the OpenNI SDK header (30 floats)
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
    # In a child process that exits normally: the ordered shutdown must not crash it (it did: exit 139).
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
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    import json

    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert (d["w"], d["h"], d["dtype"]) == (320, 240, "float32")
    assert d["idx"] == sorted(d["idx"]) and len(set(d["ts"])) == 3 and all(t > 0 for t in d["ts"])
    # the Dummy device neither registers colour nor has a calibration linking it to depth: depth only
    assert d["color"] is None and d["fx"] > 0 and d["cwd_kept"]


def _fake_redist(tmp_path: Path) -> str:
    redist = tmp_path / "OpenNI2-redist"  # the fake binding stands in for the library: an empty redist folder
    redist.mkdir(exist_ok=True)
    (redist / "libOpenNI2.so").write_bytes(b"")
    return str(redist)


def test_openni2_unregistered_colour_is_registered_in_software_or_dropped(tmp_path):
    from profusion_live.capture.openni2 import OpenNI2Source

    # no device registration, but Orbbec's camera parameters link the cameras: depth moves to the colour grid
    n2 = _fake_openni2(registration=False)
    with OpenNI2Source(binding=n2, redist=_fake_redist(tmp_path)) as src:
        f = src.read(0.5)
    m = src.metadata
    assert m.registered and m.extra["registration"] == "software" and m.has_color
    assert (m.intrinsics.fx, m.intrinsics.cy) == (517.0, 243.0)  # the colour camera's pinhole
    assert np.allclose(m.extra["T_color_depth_raw"][0][3], 0.025)  # r2l (colour -> depth) inverted, mm -> m
    assert f.color is not None and f.color.shape == (480, 640, 3)
    assert f.depth.shape == (480, 640) and (f.depth > 0).mean() > 0.5
    assert np.allclose(f.depth[f.depth > 0], 1.234, atol=1e-3)  # a flat wall stays at its distance
    # no registration and no calibration: colour stays out of the frames
    n2 = _fake_openni2(registration=False, orbbec_params=False)
    with OpenNI2Source(binding=n2, redist=_fake_redist(tmp_path)) as src:
        f = src.read(0.5)
    assert f.color is None and not src.metadata.registered and not src.metadata.has_color
    assert src.metadata.extra["registration"] == "none"


def test_openni2_camera_params_struct_size_and_distortion_order(tmp_path):
    import ctypes

    from profusion_live.capture.openni2 import OBCameraParams, OBCameraParamsMirror, OpenNI2Source

    assert ctypes.sizeof(OBCameraParams) == 120 and ctypes.sizeof(OBCameraParamsMirror) == 124
    n2 = _fake_openni2(params_size=124)  # a driver that only knows the 124-byte layout
    src = OpenNI2Source(binding=n2, redist=_fake_redist(tmp_path), color=False)
    src.open()
    assert n2._state["sizes"][:2] == [120, 124]
    assert src.metadata.intrinsics.fx == 577.0  # depth side (no colour stream)
    assert src.metadata.intrinsics.dist == pytest.approx((0.1, 0.2, 0.4, 0.5, 0.3))  # k1 k2 p1 p2 k3
    src.stop()


def test_openni2_orbbec_abi_shim_reads_the_1028_byte_device_info(monkeypatch, tmp_path):
    import ctypes
    import types as _types

    import profusion_live.capture.openni2 as on2

    assert ctypes.sizeof(on2.OrbbecOniDeviceInfo) == 1028 and on2.OrbbecOniDeviceInfo.usbVendorId.offset == 1024

    def orbbec_bytes(uri: bytes, serial: bytes, pid: int) -> bytes:
        b = bytearray(1028)
        for off, v in ((0, uri), (256, b"Orbbec"), (512, b"Astra"), (768, serial)):
            b[off:off + len(v)] = v
        b[1024:1028] = (0x2BC5).to_bytes(2, "little") + pid.to_bytes(2, "little")
        return bytes(b)

    devices = [orbbec_bytes(b"2bc5/0401@1/5", b"AD1234567", 0x0401), orbbec_bytes(b"2bc5/0402@1/6", b"AE7", 0x0402)]
    arr = (ctypes.c_char * (1028 * 2)).from_buffer_copy(b"".join(devices))

    class Fn:
        def __init__(self, f):
            self.f, self.restype = f, None

        def __call__(self, *a):
            return self.f(*a)

    def get_info(handle, pinfo):  # Orbbec's library writes 1028 bytes
        ctypes.memmove(ctypes.addressof(pinfo._obj), devices[0], 1028)
        return 0

    def get_list(ppdevs, pcount):
        ctypes.memmove(ctypes.addressof(ppdevs._obj), ctypes.byref(ctypes.c_void_p(ctypes.addressof(arr))), 8)
        pcount._obj.value = 2
        return 0

    fns = {"oniDeviceGetInfo": Fn(get_info), "oniGetDeviceList": Fn(get_list), "oniReleaseDeviceList": Fn(lambda p: 0)}

    class BaseDevice:  # the binding's Device: reads the info on open
        def __init__(self, uri):
            self._handle, self._devinfo, self.uri = 1, None, uri
            self.get_device_info()

        @classmethod
        def open_file(cls, uri):
            return cls(uri)

    drivers = tmp_path / "redist" / "OpenNI2" / "Drivers"
    drivers.mkdir(parents=True)
    (drivers / "liborbbec.so").write_bytes(b"")
    binding = _types.SimpleNamespace(Device=BaseDevice, c_api=_types.SimpleNamespace(_the_dll=fns),
                                     loaded_dll_directory=str(tmp_path / "redist"),
                                     get_version=lambda: _types.SimpleNamespace(major=2, minor=3))
    Dev = on2.device_class(binding)
    assert Dev is not BaseDevice
    info = Dev.open_file(b"x").get_device_info()
    assert (info.usbVendorId, info.usbProductId, info.serialNumber) == (0x2BC5, 0x0401, b"AD1234567")
    assert Dev.enumerate_uris() == [b"2bc5/0401@1/5", b"2bc5/0402@1/6"]
    # read with the upstream 772-byte layout, the same bytes give a wrong vid/pid (from the serial number)
    class UpstreamInfo(ctypes.Structure):  # the openni binding's OniDeviceInfo (772 bytes)
        _fields_ = [("uri", ctypes.c_char * 256), ("vendor", ctypes.c_char * 256), ("name", ctypes.c_char * 256),
                    ("usbVendorId", ctypes.c_uint16), ("usbProductId", ctypes.c_uint16)]

    up = UpstreamInfo.from_buffer_copy(devices[0][:772])
    assert ctypes.sizeof(UpstreamInfo) == 772 and up.usbVendorId != 0x2BC5  # "AD" of the serial number
    # Debian's upstream build keeps the binding's own class
    binding.loaded_dll_directory, binding.get_version = "/usr/lib", lambda: _types.SimpleNamespace(major=2, minor=2)
    binding._profusion_orbbec_device = None
    assert on2.device_class(binding) is BaseDevice
    monkeypatch.setenv("PROFUSION_OPENNI2_ABI", "orbbec")
    assert on2.device_class(binding) is not BaseDevice


def test_openni2_replaces_the_bindings_atexit_shutdown(monkeypatch, tmp_path):
    import atexit

    import profusion_live.capture.openni2 as on2

    reg, unreg = [], []
    monkeypatch.setattr(atexit, "register", lambda f, *a: reg.append((f, a)))
    monkeypatch.setattr(atexit, "unregister", lambda f: unreg.append(f))
    monkeypatch.setattr(on2, "_atexit_for", set())
    n2 = _fake_openni2()
    src = on2.OpenNI2Source(binding=n2, redist=_fake_redist(tmp_path))
    src.start()
    assert unreg == [n2.unload] and reg == [(on2._shutdown_at_exit, (n2,))]
    on2._shutdown_at_exit(n2)  # what runs at exit: the open source is stopped first, then the library unloaded
    assert n2._state["calls"][-2:] == ["close device", "unload"] and not src._started


def test_openni2_dummy_recording_exits_0_three_times(tmp_path):
    pytest.importorskip("openni", reason="the openni binding is not installed (pip install openni)")
    if _openni2_lib_dir() is None:
        pytest.skip("libOpenNI2 is not installed (Debian: apt install libopenni2-0); the Dummy device needs it")
    import os

    from profusion_live.capture.replay import McapDataset

    env = {**os.environ, "PROFUSION_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    for i in range(3):
        out = tmp_path / f"dummy{i}.mcap"
        r = subprocess.run([sys.executable, "-m", "profusion_live.cli.main", "record", "--camera", "openni2:Dummy",
                            "--out", str(out), "--max-frames", "4"], capture_output=True, text=True, timeout=120,
                           env=env)
        assert r.returncode == 0, (i, r.returncode, r.stderr[-2000:])
        assert len(McapDataset(out)) == 4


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


def _negotiating_capture(modes: dict[str, list[tuple[int, int, int]]]):
    """A fake cv2 whose VideoCapture behaves like a V4L2 camera offering ``modes`` (fourcc -> [(w, h, fps)])."""
    from profusion_live.capture.v4l2 import fourcc_code, fourcc_text

    log: list = []

    class Cap:
        def __init__(self, dev, api):
            self.fmt = next(iter(modes), "")
            self.w, self.h, self.fps = (modes[self.fmt][0] if modes else (640, 480, 30))

        def isOpened(self):
            return True

        def set(self, k, v):
            log.append((k, v))
            if k == cv2.CAP_PROP_FOURCC and fourcc_text(v) in modes:  # the driver keeps its format otherwise
                self.fmt = fourcc_text(v)
                self.w, self.h, self.fps = modes[self.fmt][0]
            elif k in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FPS) and self.fmt in modes:
                want = {cv2.CAP_PROP_FRAME_WIDTH: 0, cv2.CAP_PROP_FRAME_HEIGHT: 1, cv2.CAP_PROP_FPS: 2}[k]
                cur = [self.w, self.h, self.fps]
                cur[want] = int(v)
                # the nearest mode the camera has (V4L2 drivers adjust, they do not fail)
                best = min(modes[self.fmt], key=lambda m: sum(abs(a - b) for a, b in zip(m, cur)))
                self.w, self.h, self.fps = best

        def get(self, k):
            return {cv2.CAP_PROP_FOURCC: float(fourcc_code(self.fmt)) if self.fmt else 0.0,
                    cv2.CAP_PROP_FRAME_WIDTH: self.w, cv2.CAP_PROP_FRAME_HEIGHT: self.h,
                    cv2.CAP_PROP_FPS: self.fps}.get(k, 0)

        def read(self):
            return True, np.zeros((self.h, self.w, 3), np.uint8)

        def release(self):
            log.append("release")

    fake_cv2 = types.SimpleNamespace(**{k: getattr(cv2, k) for k in dir(cv2) if k.startswith(("CAP_", "COLOR_"))})
    fake_cv2.VideoCapture, fake_cv2.cvtColor = Cap, cv2.cvtColor
    fake_cv2._log = log
    return fake_cv2


def test_v4l2_negotiates_format_size_and_rate(caplog):
    import logging

    from profusion_live.capture.v4l2 import V4L2Source, fourcc_code

    # MJPG at 1280x720@30 is there: asked for and read back, FOURCC set before the size
    cv = _negotiating_capture({"YUYV": [(640, 480, 30)], "MJPG": [(640, 480, 30), (1280, 720, 30)]})
    with V4L2Source(0, size=(1280, 720), fps=30, cv2_module=cv) as src:
        f = src.read(0.1)
    assert src.metadata.extra["fourcc"] == "MJPG" and f.color.shape == (720, 1280, 3)
    keys = [k for k, _ in (e for e in cv._log if isinstance(e, tuple))]
    assert keys[:4] == [cv2.CAP_PROP_FOURCC, cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FPS]
    assert cv._log[0] == (cv2.CAP_PROP_FOURCC, fourcc_code("MJPG"))
    # a YUYV-only camera that cannot do 1280x720 nor 60 fps: YUYV taken, the refusals said clearly
    cv = _negotiating_capture({"YUYV": [(640, 480, 30)]})
    with caplog.at_level(logging.WARNING, logger="profusion_live.capture.v4l2"):
        src = V4L2Source("/dev/video0", size=(1280, 720), fps=60, cv2_module=cv)
        src.open()
    assert src.metadata.extra["fourcc"] == "YUYV" and src.metadata.fps == 30
    assert src.metadata.intrinsics.width == 640
    assert "refused MJPG; using YUYV" in caplog.text and "refused 1280x720 in YUYV; it delivers 640x480" in caplog.text
    assert "refused 60 fps" in caplog.text
    src.stop()
    # a camera that takes neither format: a clear error naming what it did, and the capture released
    cv = _negotiating_capture({"GREY": [(640, 480, 30)]})
    with pytest.raises(DeviceError, match=r"takes neither MJPG nor YUYV \(MJPG -> GREY; YUYV -> GREY\).*v4l2-ctl"):
        V4L2Source("/dev/video0", cv2_module=cv).open()
    assert cv._log[-1] == "release"
