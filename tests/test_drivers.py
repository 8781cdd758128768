"""Orbbec SDK v2 driver against a fake built from the real binding's manifest; the real binding where installed.

The fake (tests/fake_orbbec.py) is checked against ``tests/pyorbbecsdk2_manifest.json``; the manifest is
compared with the installed ``pyorbbecsdk`` whenever it imports (``pip install --no-deps pyorbbecsdk2``),
and the tests that need the real binding skip with the reason otherwise.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from fake_orbbec import ACCESS_DENIED, BUSY, fake_pyorbbecsdk
from orbbec_manifest import build_fake_sdk, compare, load_manifest

from profusion_live.errors import DeviceError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _fresh_sdk_state(monkeypatch):
    """Each test gets its own process-wide Context table (the driver keeps one Context per SDK module)."""
    import profusion_live.capture.orbbec_sdk as osdk

    monkeypatch.setattr(osdk, "_contexts", {})
    monkeypatch.setattr(osdk, "_logging_done", set())


def _real_sdk_or_skip() -> None:
    try:
        r = subprocess.run([sys.executable, "-c", "import pyorbbecsdk"], capture_output=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.skip("importing pyorbbecsdk timed out")
    if r.returncode != 0:
        pytest.skip("the real Orbbec binding is not installed (pip install --no-deps pyorbbecsdk2); "
                    "the fake built from tests/pyorbbecsdk2_manifest.json is tested instead")


def _pythonpath() -> str:
    return os.pathsep.join([str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])


def _imu_kind(s) -> str:
    """'accel' / 'gyro' of an IMU sample (a dict with 'kind', or an ImuSample with gyro/accel fields)."""
    if isinstance(s, dict):
        return s["kind"]
    if getattr(s, "kind", None):
        return str(s.kind)
    return "gyro" if getattr(s, "gyro", None) is not None else "accel" if getattr(s, "accel", None) is not None else ""


# ------------------------------------------------------------------------------ manifest and fake
def test_manifest_matches_installed_binding(tmp_path):
    _real_sdk_or_skip()
    code = textwrap.dedent("""
        import json, sys
        sys.path.insert(0, %r)
        from profusion_live.capture.orbbec_sdk import import_sdk
        from orbbec_manifest import build_manifest
        print(json.dumps(build_manifest(import_sdk())))
    """ % str(REPO / "tests"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": _pythonpath(), "PROFUSION_CACHE_DIR": str(tmp_path / "c")})
    assert r.returncode == 0, r.stderr[-2000:]
    live = json.loads(r.stdout)  # stdout is only our JSON: the SDK's import banner did not reach it
    man = load_manifest()
    diffs = compare(man, live)
    assert not diffs, f"pyorbbecsdk {live['version']} differs from the manifest ({man['version']}): {diffs[:20]}"


def test_fake_is_held_to_the_manifest():
    man = load_manifest()

    class Pipeline:
        def start_streaming(self):  # not an SDK name
            pass

    with pytest.raises(AssertionError, match="Pipeline.start_streaming does not exist"):
        build_fake_sdk({"Pipeline": Pipeline})

    class DeviceList:
        def get_device_by_index(self, index, access_mode, extra):  # one parameter too many
            pass

    with pytest.raises(AssertionError, match="matches no real overload"):
        build_fake_sdk({"DeviceList": DeviceList})

    class AlignFilter:
        def __init__(self, align_to):  # the real keyword is align_to_stream
            pass

    with pytest.raises(AssertionError, match="matches no real overload"):
        build_fake_sdk({"AlignFilter": AlignFilter})
    with pytest.raises(AssertionError, match="not in the real binding"):
        build_fake_sdk({"Camera": type("Camera", (), {})})

    ob = build_fake_sdk({})
    # enums carry the real binding's values (an older hand-written fake had ACCEL_SENSOR = 5)
    assert ob.OBSensorType.ACCEL_SENSOR.value == man["enums"]["OBSensorType"]["ACCEL_SENSOR"] == 4
    assert ob.OBFormat.Y16.value == 8 and ob.OBAlignMode.HW_MODE.value == 1
    assert issubclass(ob.OBError, Exception) and man["errors"]["OBError"][0] == "Exception"
    with pytest.raises(ob.OBError, match="not modelled"):
        ob.Pipeline()
    # the IMU API and get_camera_param are part of the manifest the fake is held to
    for cls, name in (("Pipeline", "get_camera_param"), ("Config", "enable_accel_stream"),
                      ("Config", "enable_gyro_stream"), ("AccelFrame", "get_x"), ("GyroFrame", "get_z"),
                      ("Frame", "as_accel_frame"), ("Pipeline", "get_d2c_depth_profile_list"),
                      ("DeviceList", "get_device_serial_number_by_index")):
        assert name in man["classes"][cls]["methods"], (cls, name)


# ------------------------------------------------------------------------------------- the driver
def test_orbbec_backend_against_fake_sdk(tmp_path, monkeypatch):
    ob = fake_pyorbbecsdk(tmp_path / "site")
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
    monkeypatch.chdir(tmp_path)
    from profusion_live.capture.backends import open_source
    from profusion_live.capture.orbbec import OrbbecSource

    src = open_source("orbbec", fps=30)
    assert isinstance(src, OrbbecSource)
    with src:
        m = src.metadata
        frames = [f for f in (src.read(0.1) for _ in range(4)) if f is not None]
    log = ob._log
    # network discovery off and the SDK log in the cache folder, through a config copy
    cfg = Path(log["context"][0]).read_text()
    assert "<EnumerateNetDevice>false</EnumerateNetDevice>" in cfg and log["net_enum"] is False
    cache = Path(os.environ["PROFUSION_CACHE_DIR"])
    assert f"<OutputDir>{cache / 'orbbec-sdk-log'}</OutputDir>" in cfg
    assert log["logger_file"] == [(ob.OBLogLevel.INFO, str(cache / "orbbec-sdk-log"))]
    assert log["logger_console"] == [ob.OBLogLevel.NONE]
    assert log["align"] == [ob.OBStreamType.COLOR_STREAM] and log["sync"] == 1
    assert log["aggregate"] == ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE
    assert len(log["enabled"]) == 2 and log["stopped"] == 1
    assert log["cam_param_calls"] == [True]  # camera parameters read once, after start()
    assert m.backend == "orbbec" and m.model == "Femto Bolt" and m.serial == "CL8F0000" and m.firmware == "1.0.9"
    assert m.registered and m.has_imu is False  # IMU present but not requested
    # aligned depth uses the colour profile's intrinsics; Orbbec k1..k6,p1,p2 -> OpenCV order
    assert (m.intrinsics.fx, m.intrinsics.width, m.intrinsics.height) == (373.9, 640, 360)
    assert m.intrinsics.dist == pytest.approx((0.1, -0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0))
    assert m.extra["T_color_depth_raw"][0][3] == pytest.approx(-0.032)  # mm -> m
    assert len(frames) == 3  # one wait_for_frames timed out
    f = frames[0]
    assert f.depth.shape == (360, 640) and f.depth.dtype == np.float32 and f.depth[0, 0] == 0.0
    assert f.depth[0, 2] == pytest.approx(0.501)  # raw 501 (1 mm per unit) after the 2x nearest upsampling
    assert f.color.shape == (360, 640, 3) and abs(int(f.color[100, 100, 0]) - 200) < 8  # MJPG decoded to RGB
    assert f.meta["device_ts_ns"] == (1_000_000 + 33_333) * 1000 and f.timestamp == pytest.approx(1.033333)
    assert f.meta["host_ts_ns"] > 1.6e18 and f.meta["seq"] == 1
    assert not (tmp_path / "Log").exists()


def test_orbbec_serial_selection_opens_one_device_and_listing_opens_none(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource, list_orbbec

    ob = fake_pyorbbecsdk(tmp_path / "a", n_devices=3, color_format="RGB")
    devs = list_orbbec(ob)
    assert [d["serial"] for d in devs] == ["CL8F0000", "CL8F0001", "CL8F0002"]
    assert devs[0]["model"] == "Femto Bolt" and devs[0]["pid"] == "066b"
    assert ob._log["opened"] == []  # listing reads the list's accessors, it opens nothing
    src = OrbbecSource("CL8F0001", sdk=ob, align="none")
    with src:
        f = src.read(0.1)
    assert ob._log["opened"] == [1]
    assert src.metadata.serial == "CL8F0001" and not src.metadata.registered and not src.metadata.has_color
    assert f.depth.shape == (288, 320) and f.color is None  # unregistered colour stays out of the RGB-D frame
    assert src.metadata.intrinsics.fx == 252.6
    with pytest.raises(DeviceError, match="serial NOPE.*CL8F0000, CL8F0001, CL8F0002"):
        OrbbecSource("NOPE", sdk=ob).open()
    with pytest.raises(DeviceError, match="no Orbbec camera found"):
        OrbbecSource(sdk=fake_pyorbbecsdk(tmp_path / "b", n_devices=0)).open()


def test_one_sdk_context_per_process(tmp_path, monkeypatch, capsys, caplog):
    ob = fake_pyorbbecsdk(tmp_path / "site")
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
    from profusion_live.capture.orbbec import OrbbecSource, list_orbbec
    from profusion_live.cli.main import main

    with caplog.at_level(logging.DEBUG, logger="profusion_live.capture.orbbec_sdk"):
        for _ in range(3):
            assert main(["devices"]) == 0
    assert "Femto Bolt" in capsys.readouterr().out
    # what -v shows: where the SDK's log went
    log_file = Path(os.environ["PROFUSION_CACHE_DIR"]) / "orbbec-sdk-log" / "OrbbecSDK.log.txt"
    assert f"Orbbec SDK log: {log_file}" in caplog.text
    list_orbbec()
    with OrbbecSource(sdk=ob) as src:
        src.read(0.1)
    with OrbbecSource(sdk=ob) as src:
        src.read(0.1)
    assert len(ob._log["context"]) == 1  # created once, kept (destroying the last one can stall 60 s)
    assert len(ob._log["logger_file"]) == 1


@pytest.mark.parametrize("where,message,expect", [
    ("open", ACCESS_DENIED, r"no permission to open the camera: install the udev rule.*99-profusion-orbbec\.rules"),
    ("start", BUSY, r"in use by another process"),
    ("open", "Device is deactivated/disconnected!", r"went away"),
    ("start", "Depth engine create and initialize failed,retCode -3", r"OpenGL 4\.4"),
])
def test_sdk_errors_become_one_line_device_errors(tmp_path, monkeypatch, capsys, where, message, expect):
    ob = fake_pyorbbecsdk(tmp_path / "site", **{f"{where}_error": message})
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
    from profusion_live.capture.orbbec import OrbbecSource
    from profusion_live.cli.main import main

    with pytest.raises(DeviceError, match=expect) as ei:
        with OrbbecSource(sdk=ob) as src:
            src.read(0.1)
    assert isinstance(ei.value.__context__, ob.OBError) or ei.value.__suppress_context__
    assert "\n" not in str(ei.value) and message.split("!")[0].split(",")[0] in str(ei.value)
    # through the CLI: exit 1, one line, no traceback
    rc = main(["record", "--camera", "orbbec", "--out", str(tmp_path / "x.mcap"), "--max-frames", "2"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and err.strip().count("\n") == 0, err
    assert not (tmp_path / "x.mcap").exists()


def test_unsupported_profile_lists_what_the_device_offers(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site")
    with pytest.raises(DeviceError, match=r"no 800x600@30 .*it offers 640x360@30 MJPG, 1280x720@30 MJPG"):
        OrbbecSource(sdk=ob, color_size=(800, 600)).open()


def test_sdk_error_mapping_rules():
    from profusion_live.capture.orbbec_sdk import classify, device_error

    ob = build_fake_sdk({})
    assert classify(ACCESS_DENIED) == "permission" and classify(BUSY) == "busy"
    assert classify("Invalid input, No matched video stream profile found!") == "profile"
    assert classify("No device found") == "no_device" and classify("weird failure 0x12") == "other"
    e = device_error(ob.OBError("line one\nline two\n  - where: X.cpp(3)"), "starting the streams")
    assert str(e).startswith("Orbbec SDK error while starting the streams: line one line two - where: X.cpp(3)")
    assert "\n" not in str(e) and "drivers/README.md" in str(e)
    assert device_error(e, "again") is e


# ---------------------------------------------------------------------------------- alignment
def test_hw_align_takes_the_depth_profile_from_the_d2c_list(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site")
    with OrbbecSource(sdk=ob, align="hw") as src:
        f = src.read(0.1)
    log = ob._log
    depth = [p for p in log["enabled"] if p._sensor == ob.OBSensorType.DEPTH_SENSOR]
    assert log["d2c_queries"] == 1 and (depth[0]._w, depth[0]._h) == (640, 576)  # not the default 320x288
    assert log["align_mode"] == ob.OBAlignMode.HW_MODE and log["align"] == []  # no software AlignFilter
    assert src.metadata.extra["align"] == "hw" and f.depth.shape == (360, 640)


def test_hw_align_falls_back_to_software_with_a_logged_reason(tmp_path, caplog):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site", hw_d2c=False)
    with caplog.at_level(logging.WARNING, logger="profusion_live.capture.orbbec"):
        with OrbbecSource(sdk=ob, align="hw") as src:
            f = src.read(0.1)
    assert "no hardware depth-to-colour pair for colour 640x360@30" in caplog.text and "software" in caplog.text
    assert "align_mode" not in ob._log and ob._log["align"] == [ob.OBStreamType.COLOR_STREAM]
    m = src.metadata
    assert m.extra["align"] == "sw" and m.extra["align_requested"] == "hw" and "no hardware" in m.extra["align_fallback"]
    assert m.registered and f.depth.shape == (360, 640)


def test_align_filter_returning_none_skips_the_frame(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site", align_none=(1,))
    with OrbbecSource(sdk=ob) as src:
        got = [src.read(0.1) for _ in range(4)]
    assert got[0] is None and got[1] is None  # frame 1: filter gave None; frame 2: timeout
    assert [f.index for f in got[2:]] == [3, 4]


# -------------------------------------------------------------------------------- intrinsics
def test_intrinsics_from_camera_params_after_start_when_profiles_report_zeros(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site", profile_intrinsics=False)
    src = OrbbecSource(sdk=ob, align="hw")
    src.open()
    assert src.metadata.intrinsics is None  # not known before start: the profiles report zeros
    with src:
        f = src.read(0.1)
    m = src.metadata
    assert ob._log["cam_param_calls"] == [True]
    assert (m.intrinsics.fx, m.intrinsics.cx, m.intrinsics.width, m.intrinsics.height) == (370.0, 319.5, 640, 360)
    assert f.intrinsics == m.intrinsics


def test_camera_params_for_another_stream_size_are_scaled_or_refused(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    # same aspect (1280x720 for a 640x360 stream): scaled to the stream
    ob = fake_pyorbbecsdk(tmp_path / "a", profile_intrinsics=False, cam_param_size=(1280, 720))
    with OrbbecSource(sdk=ob, align="hw") as src:
        src.read(0.1)
    assert src.metadata.intrinsics.fx == pytest.approx(370.0) and src.metadata.intrinsics.width == 640
    # another aspect (640x480): no intrinsics fit the stream, a clear error and the pipeline stopped
    ob = fake_pyorbbecsdk(tmp_path / "b", profile_intrinsics=False, cam_param_size=(640, 480))
    with pytest.raises(DeviceError, match="no valid colour intrinsics for 640x360.*--align none"):
        OrbbecSource(sdk=ob, align="hw").start()
    assert ob._log["stopped"] == 1


def test_orbbec_distortion_maps_by_name_to_opencv_order(tmp_path):
    """Orbbec's OBCameraDistortion has named k1..k6, p1, p2: the mapping goes by name, not position."""
    from profusion_live.capture.orbbec import _intrinsics

    ob = fake_pyorbbecsdk(tmp_path / "site")
    i, d = ob.OBCameraIntrinsic(), ob.OBCameraDistortion()
    i.fx, i.fy, i.cx, i.cy, i.width, i.height = 500.0, 501.0, 319.5, 239.5, 640, 480
    d.k1, d.k2, d.k3, d.k4, d.k5, d.k6, d.p1, d.p2 = 1, 2, 3, 4, 5, 6, 7, 8
    intr = _intrinsics(i, d)
    assert intr.dist == (1, 2, 7, 8, 3, 4, 5, 6)  # OpenCV rational: k1 k2 p1 p2 k3 k4 k5 k6
    assert _intrinsics(i, d, (1280, 960)).fx == 1000.0 and _intrinsics(i, d, (640, 360)) is None


# ------------------------------------------------------------------------------------------- IMU
def test_imu_through_a_second_pipeline(tmp_path):
    from profusion_live.capture.orbbec import OrbbecSource

    ob = fake_pyorbbecsdk(tmp_path / "site")
    import time

    with OrbbecSource(sdk=ob, imu=True) as src:
        assert src.metadata.has_imu
        samples = []
        deadline = time.monotonic() + 5.0
        while not samples and time.monotonic() < deadline:
            f = src.read(0.1)
            if f is not None:
                samples += list(f.meta.get("imu") or [])
    assert sorted(set(ob._log["imu_enabled"])) == ["accel", "gyro"]
    assert {"accel", "gyro"} <= {_imu_kind(s) for s in samples}


# ------------------------------------------------------------------------------- the real binding
def test_real_binding_without_device(tmp_path):
    """pyorbbecsdk2 imported for real, no camera: clean stdout, SDK log in the cache, real OBError mapped."""
    _real_sdk_or_skip()
    code = textwrap.dedent("""
        import json, os
        from profusion_live.capture import orbbec_sdk
        from profusion_live.capture.orbbec import OrbbecSource, _intrinsics, list_orbbec
        from profusion_live.errors import DeviceError
        ob = orbbec_sdk.import_sdk()
        out = {"lists": [list_orbbec(), list_orbbec()], "contexts": len(orbbec_sdk._contexts)}
        try:
            OrbbecSource().open()
        except DeviceError as e:
            out["open"] = str(e)
        ctx = orbbec_sdk.shared_context(ob)
        try:
            with orbbec_sdk.sdk_call("opening the camera"):
                ctx.query_devices().get_device_by_index(0)
        except DeviceError as e:
            out["index"] = str(e)
            out["index_cause"] = type(e.__context__).__name__
        out["access"] = str(orbbec_sdk.device_error(ob.OBError("Failed to open USB device: error=LIBUSB_ERROR_ACCESS."),
                                                    "opening the camera"))
        i, d = ob.OBCameraIntrinsic(), ob.OBCameraDistortion()
        i.fx, i.fy, i.cx, i.cy, i.width, i.height = 500.0, 501.0, 319.5, 239.5, 640, 480
        d.k1, d.k2, d.k3, d.k4, d.k5, d.k6, d.p1, d.p2 = 1, 2, 3, 4, 5, 6, 7, 8
        out["dist"] = list(_intrinsics(i, d).dist)
        out["zero_param"] = _intrinsics(ob.OBCameraParam().rgb_intrinsic, None) is None
        out["cwd"] = sorted(os.listdir("."))
        print(json.dumps(out))
    """)
    cache = tmp_path / "cache"
    work = tmp_path / "work"
    work.mkdir()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=work,
                       env={**os.environ, "PYTHONPATH": _pythonpath(), "PROFUSION_CACHE_DIR": str(cache)})
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1, r.stdout  # nothing but our line on stdout (the SDK's import banner is captured)
    d = json.loads(lines[0])
    assert d["lists"] == [[], []] and d["contexts"] == 1
    assert "no Orbbec camera found" in d["open"]
    assert d["index_cause"] == "OBError" and 'Invalid index value for argument "index"' in d["index"]
    assert "\n" not in d["index"] and "udev" in d["access"]
    assert d["dist"] == [1, 2, 7, 8, 3, 4, 5, 6] and d["zero_param"]
    assert d["cwd"] == []  # no ./Log in the working folder
    assert (cache / "orbbec-sdk-log" / "OrbbecSDK.log.txt").is_file()


# ------------------------------------------------------------------------------------------- USB
def _recording_usb_core(devs=()):
    calls: list[dict] = []

    def find(find_all=False, idVendor=None, **kw):
        calls.append({"idVendor": idVendor, **kw})
        return iter(devs)

    import types

    return types.SimpleNamespace(find=find, calls=calls)


def test_pyusb_gets_the_bundled_libusb_backend_when_the_system_has_none(monkeypatch):
    import ctypes.util
    import types

    from profusion_live.capture import devices

    backend = object()
    monkeypatch.setitem(sys.modules, "libusb_package",
                        types.SimpleNamespace(get_libusb1_backend=lambda: backend))
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    core = _recording_usb_core()
    assert devices.scan_usb(core) == ([], [])
    assert core.calls == [{"idVendor": 0x2BC5, "backend": backend}]
    # a system libusb: pyusb finds it itself, no backend is forced
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: "libusb-1.0.so.0" if name == "usb-1.0" else None)
    core = _recording_usb_core()
    devices.scan_usb(core)
    assert core.calls == [{"idVendor": 0x2BC5}]
    # neither: pyusb's NoBackendError becomes a note with the fix, not a crash
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    monkeypatch.setitem(sys.modules, "libusb_package", None)

    class NoBackendError(Exception):
        pass

    def find(**kw):
        raise NoBackendError("No backend available")

    cams, notes = devices.scan_usb(types.SimpleNamespace(find=find))
    assert cams == [] and "NoBackendError" in notes[0] and "libusb" in notes[0]


def test_pyusb_real_enumeration_works_on_this_machine():
    """The real pyusb + (system or bundled) libusb enumerate without NoBackendError (no camera needed)."""
    pytest.importorskip("usb.core", reason="pyusb is not installed")
    import ctypes.util

    if ctypes.util.find_library("usb-1.0") is None:
        pytest.importorskip("libusb_package", reason="no system libusb and no libusb-package")
    from profusion_live.capture.devices import scan_usb

    cams, notes = scan_usb()
    assert not any("enumeration failed" in n for n in notes), notes
