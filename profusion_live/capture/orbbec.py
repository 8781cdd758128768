"""Orbbec cameras through Orbbec SDK v2 (``pip install --no-deps pyorbbecsdk2``, import name ``pyorbbecsdk``).

Covers Femto Bolt / Mega, Astra+ / Astra 2, Gemini 2 / 330. Depth is aligned to colour (software
``AlignFilter`` by default: hardware D2C returned zero intrinsics on some Femto Bolt firmware),
frames are synchronised (``enable_frame_sync`` + full-frame aggregation), intrinsics are read per
stream profile, and network device discovery is switched off (the SDK's bundled config enables it).
IMU (accel + gyro) is read by a second pipeline in its own thread when ``imu=True``.
"""
from __future__ import annotations

import logging
import re
import threading
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.source import RGBDSource, SourceMetadata, make_frame, now_ns
from profusion_live.errors import DeviceError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

INSTALL_HINT = ("install the Orbbec SDK v2 binding: `pip install --no-deps pyorbbecsdk2` "
                "(its declared dependencies clash with ours; it runs fine without them)")


def import_sdk() -> Any:
    try:
        import pyorbbecsdk as ob  # type: ignore[import-not-found]
    except ImportError as e:
        raise DeviceError(f"Orbbec SDK not available ({e}); {INSTALL_HINT}") from None
    return ob


def _nonet_config(ob: Any) -> str | None:
    """A copy of the SDK's bundled OrbbecSDKConfig*.xml with network enumeration off (None if not found)."""
    from profusion_live.capture.devices import cache_dir

    base = Path(getattr(ob, "__file__", "") or ".").resolve().parent
    for d in (base, base / "config", base / "shared", base / "pyorbbecsdk" / "config"):
        for src in sorted(d.glob("OrbbecSDKConfig*.xml")) if d.is_dir() else []:
            try:
                text = src.read_text(errors="replace")
            except OSError:
                continue
            text = re.sub(r"<EnumerateNetDevice>\s*true\s*</EnumerateNetDevice>",
                          "<EnumerateNetDevice>false</EnumerateNetDevice>", text, flags=re.IGNORECASE)
            out = cache_dir() / "orbbec_nonet.xml"
            out.write_text(text)
            return str(out)
    return None


def make_context(ob: Any, net: bool = False) -> Any:
    if not net:
        cfg = _nonet_config(ob)
        if cfg is not None:
            return ob.Context(cfg)
        log.debug("Orbbec SDK config not found; network discovery may stay on")
    return ob.Context()


def _intrinsics(p: Any, dist: Any | None) -> Intrinsics | None:
    try:
        fx, fy, cx, cy = float(p.fx), float(p.fy), float(p.cx), float(p.cy)
        w, h = int(p.width), int(p.height)
    except (AttributeError, TypeError, ValueError):
        return None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0 and w > 0 and h > 0):
        return None
    d: tuple[float, ...] = ()
    if dist is not None:
        try:  # Orbbec k1..k6, p1, p2 -> OpenCV rational order k1 k2 p1 p2 k3 k4 k5 k6
            d = tuple(float(getattr(dist, k)) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"))
            if not any(d):
                d = ()
        except (AttributeError, TypeError, ValueError):
            d = ()
    return Intrinsics(fx, fy, cx, cy, w, h, d)


def _extrinsic(e: Any) -> np.ndarray | None:
    try:
        R = np.asarray(e.rot, dtype=np.float64).reshape(3, 3)
        t = np.asarray(e.transform, dtype=np.float64).reshape(3) / 1000.0  # mm -> m
    except (AttributeError, TypeError, ValueError):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _call(obj: Any, name: str, default: Any = "") -> Any:
    try:
        return getattr(obj, name)()
    except Exception:  # noqa: BLE001 - optional device info
        return default


class OrbbecSource(RGBDSource):
    """An Orbbec camera as an :class:`RGBDSource` (depth aligned to colour unless ``align='none'``)."""

    def __init__(self, serial: str | None = None, *, depth_size: tuple[int, int] | None = None,
                 color_size: tuple[int, int] | None = None, fps: int = 30, align: str = "sw", imu: bool = False,
                 net: bool = False, sdk: Any | None = None) -> None:
        super().__init__()
        if align not in ("sw", "hw", "none"):
            raise DeviceError(f"align must be sw, hw or none, got {align!r}")
        self.serial, self.depth_size, self.color_size, self.fps_req = serial, depth_size, color_size, int(fps)
        self.align, self.want_imu, self.net = align, imu, net
        self._ob = sdk
        self._imu: list[dict[str, Any]] = []
        self._imu_lock = threading.Lock()
        self._imu_stop = threading.Event()
        self._imu_thread: threading.Thread | None = None

    def _profile(self, pipe: Any, sensor: Any, size: tuple[int, int] | None, formats: list[Any]) -> Any:
        pl = pipe.get_stream_profile_list(sensor)
        if size is None:
            for fmt in formats:
                try:
                    p = pl.get_video_stream_profile(0, 0, fmt, self.fps_req)  # 0 = any size
                    if p is not None:
                        return p
                except Exception:  # noqa: BLE001
                    continue
            return pl.get_default_video_stream_profile()
        for fmt in formats:
            try:
                p = pl.get_video_stream_profile(size[0], size[1], fmt, self.fps_req)
                if p is not None:
                    return p
            except Exception:  # noqa: BLE001
                continue
        raise DeviceError(f"the camera has no {size[0]}x{size[1]}@{self.fps_req} profile in {formats}")

    def _open(self) -> SourceMetadata:
        ob = self._ob = self._ob or import_sdk()
        ctx = self._ctx = make_context(ob, self.net)
        dl = ctx.query_devices()
        n = int(dl.get_count())
        if n == 0:
            raise DeviceError("no Orbbec camera found (run `profusion devices` for USB and permission checks)")
        dev = None
        if self.serial:
            for i in range(n):
                d = dl.get_device_by_index(i)
                if str(d.get_device_info().get_serial_number()) == self.serial:
                    dev = d
                    break
            if dev is None:
                raise DeviceError(f"no Orbbec camera with serial {self.serial} ({n} other attached)")
        else:
            dev = dl.get_device_by_index(0)
        self._dev = dev
        info = dev.get_device_info()
        pipe = self._pipe = ob.Pipeline(dev)
        dp = self._profile(pipe, ob.OBSensorType.DEPTH_SENSOR, self.depth_size, [ob.OBFormat.Y16])
        cp = self._profile(pipe, ob.OBSensorType.COLOR_SENSOR, self.color_size,
                           [ob.OBFormat.RGB, ob.OBFormat.MJPG])
        dvp, cvp = dp.as_video_stream_profile(), cp.as_video_stream_profile()
        d_intr = _intrinsics(dvp.get_intrinsic(), _call(dvp, "get_distortion", None))
        c_intr = _intrinsics(cvp.get_intrinsic(), _call(cvp, "get_distortion", None))
        if c_intr is None:  # seen with HW D2C on some firmware: fall back to the device's camera params
            try:
                cam = pipe.get_camera_param()
                c_intr = _intrinsics(cam.rgb_intrinsic, getattr(cam, "rgb_distortion", None))
            except Exception:  # noqa: BLE001
                c_intr = None
        T = _extrinsic(dp.get_extrinsic_to(cp)) if hasattr(dp, "get_extrinsic_to") else None
        cfg = self._cfg = ob.Config()
        cfg.enable_stream(dp)
        cfg.enable_stream(cp)
        cfg.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
        self._align_filter = None
        if self.align == "hw":
            cfg.set_align_mode(ob.OBAlignMode.HW_MODE)
        elif self.align == "sw":
            self._align_filter = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
        registered = self.align != "none"
        if registered and c_intr is None:
            raise DeviceError("the camera reports no valid colour intrinsics; try --align none")
        if not registered and d_intr is None:
            raise DeviceError("the camera reports no valid depth intrinsics")
        has_imu = False
        try:
            sl = dev.get_sensor_list()
            types = {sl.get_type_by_index(i) for i in range(int(sl.get_count()))}
            has_imu = ob.OBSensorType.ACCEL_SENSOR in types
        except Exception:  # noqa: BLE001
            pass
        self._registered = registered
        self._frame_intr = c_intr if registered else d_intr
        return SourceMetadata(
            backend="orbbec", model=str(info.get_name()), serial=str(info.get_serial_number()),
            firmware=str(_call(info, "get_firmware_version")), depth_intrinsics=self._frame_intr,
            color_intrinsics=c_intr, T_color_depth=np.eye(4) if registered else T, registered=registered,
            depth_scale=1000.0, fps=float(self.fps_req), has_imu=has_imu and self.want_imu,
            extra={"pid": f"{int(_call(info, 'get_pid', 0) or 0):04x}", "align": self.align,
                   "depth_profile_intrinsics": None if d_intr is None else d_intr.__dict__,
                   "T_color_depth_raw": None if T is None else T.tolist()})

    def _start(self) -> None:
        ob = self._ob
        try:
            self._pipe.enable_frame_sync()
        except Exception as e:  # noqa: BLE001
            log.debug("frame sync not available: %s", e)
        self._pipe.start(self._cfg)
        if self.metadata.has_imu:
            self._imu_pipe = ob.Pipeline(self._dev)
            icfg = ob.Config()
            icfg.enable_accel_stream()
            icfg.enable_gyro_stream()
            icfg.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
            self._imu_pipe.start(icfg)
            self._imu_stop.clear()
            self._imu_thread = threading.Thread(target=self._imu_loop, name="profusion-orbbec-imu", daemon=True)
            self._imu_thread.start()

    def _imu_loop(self) -> None:
        ob = self._ob
        while not self._imu_stop.is_set():
            try:
                fs = self._imu_pipe.wait_for_frames(100)
            except Exception as e:  # noqa: BLE001
                log.warning("IMU read failed: %s", e)
                return
            if fs is None:
                continue
            out = []
            for kind, ftype, conv in (("accel", ob.OBFrameType.ACCEL_FRAME, "as_accel_frame"),
                                      ("gyro", ob.OBFrameType.GYRO_FRAME, "as_gyro_frame")):
                f = fs.get_frame(ftype)
                if f is None:
                    continue
                f = getattr(f, conv)()
                out.append({"t_ns": int(f.get_timestamp_us()) * 1000, "kind": kind,
                            "x": float(f.get_x()), "y": float(f.get_y()), "z": float(f.get_z())})
            with self._imu_lock:
                self._imu.extend(out)

    def _color_rgb(self, cf: Any) -> np.ndarray | None:
        import cv2

        ob = self._ob
        w, h = int(cf.get_width()), int(cf.get_height())
        buf = np.frombuffer(cf.get_data(), dtype=np.uint8)
        fmt = cf.get_format()
        if fmt == ob.OBFormat.RGB:
            return buf.reshape(h, w, 3).copy()
        if fmt == ob.OBFormat.BGR:
            return buf.reshape(h, w, 3)[..., ::-1].copy()
        if fmt == ob.OBFormat.MJPG:
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if fmt == ob.OBFormat.YUYV:
            return cv2.cvtColor(buf.reshape(h, w, 2), cv2.COLOR_YUV2RGB_YUY2)
        log.warning("unsupported colour format %s; frame without colour", fmt)
        return None

    def _read(self, timeout: float) -> RGBDFrame | None:
        fs = self._pipe.wait_for_frames(max(1, int(timeout * 1000)))
        if fs is None:
            return None
        host = now_ns()
        if self._align_filter is not None:
            a = self._align_filter.process(fs)
            if a is None:
                return None
            fs = a.as_frame_set()
        df, cf = fs.get_depth_frame(), fs.get_color_frame()
        if df is None:
            return None
        w, h = int(df.get_width()), int(df.get_height())
        raw = np.frombuffer(df.get_data(), dtype=np.uint16).reshape(h, w)
        mm_per_unit = float(df.get_depth_scale())
        depth = raw.astype(np.float32) * np.float32(mm_per_unit / 1000.0)
        depth[raw == 0] = 0.0
        color = self._color_rgb(cf) if cf is not None else None
        intr = self._frame_intr
        if intr is None or (intr.width, intr.height) != (w, h):
            raise DeviceError(f"depth frame is {w}x{h} but the stream intrinsics are for "
                              f"{None if intr is None else (intr.width, intr.height)}")
        color_raw = color if not self._registered else None  # for software registration (capture/registration.py)
        if color is not None and color.shape[:2] != (h, w):
            color = None  # not registered: colour stays out of the RGB-D frame
        meta: dict[str, Any] = {"system_ts_us": int(_call(df, "get_system_timestamp_us", 0) or 0)}
        if color_raw is not None:
            meta["color_raw"] = color_raw
        if self.metadata.has_imu:
            with self._imu_lock:
                meta["imu"], self._imu = self._imu, []
        return make_frame(int(df.get_index()), depth, color, intr,
                          device_ts_ns=int(df.get_timestamp_us()) * 1000, host_ts_ns=host, **meta)

    def _stop(self) -> None:
        self._imu_stop.set()
        if self._imu_thread is not None:
            self._imu_thread.join(timeout=2.0)
            self._imu_thread = None
            try:
                self._imu_pipe.stop()
            except Exception:  # noqa: BLE001
                pass
        pipe = getattr(self, "_pipe", None)
        if pipe is not None and self._started:
            try:
                pipe.stop()
            except Exception as e:  # noqa: BLE001
                log.debug("pipeline stop: %s", e)


def list_orbbec(sdk: Any | None = None) -> list[dict[str, str]]:
    """Devices the Orbbec SDK sees (empty when the SDK is missing or sees none)."""
    try:
        ob = sdk or import_sdk()
        ctx = make_context(ob, net=False)
        dl = ctx.query_devices()
        out = []
        for i in range(int(dl.get_count())):
            info = dl.get_device_by_index(i).get_device_info()
            out.append({"backend": "orbbec", "model": str(info.get_name()), "serial": str(info.get_serial_number()),
                        "firmware": str(_call(info, "get_firmware_version")),
                        "uri": f"orbbec:{info.get_serial_number()}"})
        return out
    except DeviceError:
        raise
    except Exception as e:  # noqa: BLE001
        raise DeviceError(f"Orbbec SDK enumeration failed: {e}") from None

