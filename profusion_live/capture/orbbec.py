"""Orbbec cameras through Orbbec SDK v2 (``pip install --no-deps pyorbbecsdk2``, import name ``pyorbbecsdk``).

Covers Femto Bolt / Mega, Astra+ / Astra 2, Gemini 2 / 330. Depth is aligned to colour (software
``AlignFilter`` by default: hardware D2C returned zero intrinsics on some Femto Bolt firmware),
frames are synchronised (``enable_frame_sync`` + full-frame aggregation), intrinsics are read per
stream profile, and network device discovery is switched off (the SDK's bundled config enables it).
IMU (accel + gyro) is read by a second pipeline in its own thread when ``imu=True``: each reading becomes an
:class:`~profusion_live.frame.ImuSample` in IMU axes (gyro rad/s, accel m/s^2, SDK v2 units), and the
gyro-to-camera rotation from the SDK's extrinsics goes into ``frame.meta["imu_R_cam_imu"]``.
"""
from __future__ import annotations

import contextlib
import logging
import threading
from typing import Any

import numpy as np

# The SDK boundary (quiet import, SDK log folder, one Context per process, error mapping):
from profusion_live.capture.orbbec_sdk import (
    INSTALL_HINT,
    describe_profiles,
    import_sdk,
    nonet_config,
    sdk_call,
    shared_context,
)
from profusion_live.capture.source import RGBDSource, SourceMetadata, depth_to_metres, make_frame, now_ns
from profusion_live.errors import DeviceError
from profusion_live.frame import ImuSample, Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

__all__ = ["INSTALL_HINT", "OrbbecSource", "import_sdk", "list_orbbec", "make_context", "nonet_config"]


def make_context(ob: Any, net: bool = False) -> Any:
    """The process-wide SDK Context (kept: destroying the last one can stall for a minute)."""
    return shared_context(ob, net)


def _intrinsics(p: Any, dist: Any | None, size: tuple[int, int] | None = None) -> Intrinsics | None:
    """Intrinsics from an ``OBCameraIntrinsic`` (None when invalid); checked against the stream ``size``.

    Values for another size of the same aspect are scaled to ``size``; another aspect gives None.
    """
    try:
        fx, fy, cx, cy = float(p.fx), float(p.fy), float(p.cx), float(p.cy)
        w, h = int(p.width), int(p.height)
    except (AttributeError, TypeError, ValueError):
        return None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0 and w > 0 and h > 0):
        return None
    if not (0 < cx < w and 0 < cy < h):
        return None
    scale = 1.0
    if size is not None and (w, h) != tuple(size):
        scale = size[0] / w
        if abs(h * scale - size[1]) > 0.5:
            log.debug("intrinsics for %dx%d do not fit a %dx%d stream", w, h, size[0], size[1])
            return None
    d: tuple[float, ...] = ()
    if dist is not None:
        try:  # Orbbec k1..k6, p1, p2 -> OpenCV rational order k1 k2 p1 p2 k3 k4 k5 k6
            d = tuple(float(getattr(dist, k)) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"))
            if not any(d):
                d = ()
        except (AttributeError, TypeError, ValueError):
            d = ()
    intr = Intrinsics(fx, fy, cx, cy, w, h, d)
    return intr if scale == 1.0 else intr.scaled(scale)


def _extrinsic(e: Any) -> np.ndarray | None:
    try:
        R = np.asarray(e.rot, dtype=np.float64).reshape(3, 3)
        t = np.asarray(e.transform, dtype=np.float64).reshape(3) / 1000.0  # mm -> m
    except (AttributeError, TypeError, ValueError):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _imu_rotation(ob: Any, pipe: Any, target: Any) -> np.ndarray | None:
    """Rotation of the gyro axes into the frames' camera axes (SDK extrinsics gyro -> ``target``), or None."""
    try:
        gp = pipe.get_stream_profile_list(ob.OBSensorType.GYRO_SENSOR).get_stream_profile_by_index(0)
        T = _extrinsic(gp.get_extrinsic_to(target))
    except Exception as e:  # noqa: BLE001 - optional calibration
        log.debug("no IMU extrinsics: %s", e)
        return None
    if T is None or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3):
        log.warning("the camera reports no usable IMU-to-camera rotation; IMU axes are taken as the camera's")
        return None
    return T[:3, :3].copy()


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
        self._ob: Any = sdk
        self._imu: list[ImuSample] = []
        self._imu_R: np.ndarray | None = None
        self._imu_lock = threading.Lock()
        self._imu_stop = threading.Event()
        self._imu_thread: threading.Thread | None = None

    def _profile(self, pipe: Any, sensor: Any, size: tuple[int, int] | None, formats: list[Any]) -> Any:
        with sdk_call("reading the stream profiles"):
            pl = pipe.get_stream_profile_list(sensor)
        if size is None:
            for fmt in formats:
                try:
                    p = pl.get_video_stream_profile(0, 0, fmt, self.fps_req)  # 0 = any size
                    if p is not None:
                        return p
                except Exception as e:  # noqa: BLE001 - this format is not offered: try the next
                    log.debug("Orbbec: no %s profile at %s fps (%s)", fmt, self.fps_req, e)
            with sdk_call("choosing a default stream profile", offered=lambda: describe_profiles(pl)):
                return pl.get_default_video_stream_profile()
        for fmt in formats:
            try:
                p = pl.get_video_stream_profile(size[0], size[1], fmt, self.fps_req)
                if p is not None:
                    return p
            except Exception as e:  # noqa: BLE001 - this format is not offered: try the next
                log.debug("Orbbec: no %s profile %dx%d at %s fps (%s)", fmt, size[0], size[1], self.fps_req, e)
        offers = describe_profiles(pl)
        raise DeviceError(f"the camera has no {size[0]}x{size[1]}@{self.fps_req} "
                          f"{'/'.join(getattr(f, 'name', str(f)) for f in formats)} profile; it offers "
                          + (", ".join(offers[:12]) or "none") + " (pick one with --size / --fps)")

    def _hw_depth_profile(self, pipe: Any, cp: Any) -> tuple[Any | None, str]:
        """The vendor flow for hardware D2C: a depth profile from the device's pairs for ``cp``.

        Returns (profile, "") or (None, why there is none).
        """
        ob = self._ob
        try:
            pl = pipe.get_d2c_depth_profile_list(cp, ob.OBAlignMode.HW_MODE)
            n = int(pl.get_count()) if pl is not None else 0
        except Exception as e:  # noqa: BLE001 - OBError on devices without hardware D2C
            return None, f"the SDK gave no hardware depth-to-colour profiles ({' '.join(str(e).split())})"
        cvp = cp.as_video_stream_profile()
        if n == 0:
            return None, (f"the camera offers no hardware depth-to-colour pair for colour "
                          f"{cvp.get_width()}x{cvp.get_height()}@{cvp.get_fps()}")
        cands = []
        for i in range(n):
            try:
                cands.append(pl.get_stream_profile_by_index(i).as_video_stream_profile())
            except Exception as e:  # noqa: BLE001 - not a video profile
                log.debug("Orbbec: profile %d skipped (%s)", i, e)
        y16 = [p for p in cands if p.get_format() == ob.OBFormat.Y16] or cands

        def rank(p: Any) -> tuple[bool, bool]:
            size_ok = self.depth_size is None or (p.get_width(), p.get_height()) == tuple(self.depth_size)
            return (not size_ok, p.get_fps() != cvp.get_fps())

        if not y16:
            return None, "the hardware depth-to-colour profile list was empty"
        return min(y16, key=rank), ""

    def _open(self) -> SourceMetadata:
        ob = self._ob = self._ob or import_sdk()
        ctx = self._ctx = shared_context(ob, self.net)
        with sdk_call("listing cameras"):
            dl = ctx.query_devices()
            n = int(dl.get_count())
        if n == 0:
            raise DeviceError("no Orbbec camera found (run `profusion devices` for USB and permission checks)")
        idx = 0
        if self.serial:
            with sdk_call("reading serial numbers"):
                serials = [str(dl.get_device_serial_number_by_index(i)) for i in range(n)]
            if self.serial not in serials:
                raise DeviceError(f"no Orbbec camera with serial {self.serial} (attached: {', '.join(serials)})")
            idx = serials.index(self.serial)
        with sdk_call("opening the camera"):
            dev = dl.get_device_by_index(idx)  # opens this one device only
            info = dev.get_device_info()
            pipe = self._pipe = ob.Pipeline(dev)
        self._dev = dev
        cp = self._profile(pipe, ob.OBSensorType.COLOR_SENSOR, self.color_size,
                           [ob.OBFormat.RGB, ob.OBFormat.MJPG])
        align, why = self.align, ""
        dp = None
        if align == "hw":
            dp, why = self._hw_depth_profile(pipe, cp)
            if dp is None:
                log.warning("--align hw: %s; aligning depth to colour in software instead", why)
                align = "sw"
        if dp is None:
            dp = self._profile(pipe, ob.OBSensorType.DEPTH_SENSOR, self.depth_size, [ob.OBFormat.Y16])
        self.align_used = align
        dvp, cvp = dp.as_video_stream_profile(), cp.as_video_stream_profile()
        self._sizes = {"depth": (int(dvp.get_width()), int(dvp.get_height())),
                       "color": (int(cvp.get_width()), int(cvp.get_height()))}
        d_intr = _intrinsics(dvp.get_intrinsic(), _call(dvp, "get_distortion", None), self._sizes["depth"])
        c_intr = _intrinsics(cvp.get_intrinsic(), _call(cvp, "get_distortion", None), self._sizes["color"])
        T = _extrinsic(dp.get_extrinsic_to(cp)) if hasattr(dp, "get_extrinsic_to") else None
        cfg = self._cfg = ob.Config()
        with sdk_call("configuring the streams"):
            cfg.enable_stream(dp)
            cfg.enable_stream(cp)
            cfg.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
            self._align_filter = None
            if align == "hw":
                cfg.set_align_mode(ob.OBAlignMode.HW_MODE)
            elif align == "sw":
                self._align_filter = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
        registered = align != "none"
        has_imu = False
        try:
            sl = dev.get_sensor_list()
            types = {sl.get_type_by_index(i) for i in range(int(sl.get_count()))}
            has_imu = ob.OBSensorType.ACCEL_SENSOR in types
        except Exception as e:  # noqa: BLE001 - no sensor list: no IMU
            log.debug("Orbbec: no sensor list, no IMU (%s)", e)
        self._registered = registered
        self._frame_intr = c_intr if registered else d_intr  # None: from get_camera_param() after start
        if has_imu and self.want_imu:
            self._imu_R = _imu_rotation(ob, pipe, cp if registered else dp)
        return SourceMetadata(
            backend="orbbec", model=str(info.get_name()), serial=str(info.get_serial_number()),
            firmware=str(_call(info, "get_firmware_version")), depth_intrinsics=self._frame_intr,
            color_intrinsics=c_intr, T_color_depth=np.eye(4) if registered else T, registered=registered,
            depth_scale=1000.0, fps=float(self.fps_req), has_color=registered, has_imu=has_imu and self.want_imu,
            extra={"pid": f"{int(_call(info, 'get_pid', 0) or 0):04x}", "align": align,
                   "align_requested": self.align, **({"align_fallback": why} if why else {}),
                   "depth_profile_intrinsics": None if d_intr is None else d_intr.__dict__,
                   "T_color_depth_raw": None if T is None else T.tolist(),
                   "imu_R_cam_imu": None if self._imu_R is None else self._imu_R.tolist()})

    def _params_after_start(self) -> None:
        """Intrinsics for the active stream configuration, read after ``start()`` as the vendor samples do.

        ``get_camera_param()`` fills whatever the profiles did not give (zero intrinsics were seen with
        hardware D2C); its values must fit the stream size. No valid intrinsics at all stops here.
        """
        import dataclasses

        m = self._metadata
        assert m is not None
        try:
            cam = self._pipe.get_camera_param()
        except Exception as e:  # noqa: BLE001
            cam = None
            log.debug("get_camera_param() after start failed: %s", e)
        c_intr = m.color_intrinsics
        d_prof = m.extra.get("depth_profile_intrinsics")
        d_intr = Intrinsics(**{**d_prof, "dist": tuple(d_prof.get("dist") or ())}) if d_prof else None
        if cam is not None:
            if c_intr is None:
                c_intr = _intrinsics(cam.rgb_intrinsic, getattr(cam, "rgb_distortion", None), self._sizes["color"])
            if d_intr is None:
                d_intr = _intrinsics(cam.depth_intrinsic, getattr(cam, "depth_distortion", None),
                                     self._sizes["depth"])
        frame_intr = c_intr if self._registered else d_intr
        if frame_intr is None:
            with contextlib.suppress(Exception):
                self._pipe.stop()
            which, (w, h) = ("colour", self._sizes["color"]) if self._registered else ("depth", self._sizes["depth"])
            raise DeviceError(f"the camera reports no valid {which} intrinsics for {w}x{h} (neither the stream "
                              "profile nor get_camera_param() after start)"
                              + ("; try --align none" if self._registered else ""))
        self._frame_intr = frame_intr
        if self._calibration is None and (frame_intr != m.depth_intrinsics or c_intr != m.color_intrinsics):
            # (with a calibration profile the profile's intrinsics stand: RGBDSource.use_calibration)
            self._metadata = dataclasses.replace(m, depth_intrinsics=frame_intr, color_intrinsics=c_intr)

    def _start(self) -> None:
        ob = self._ob
        try:
            self._pipe.enable_frame_sync()
        except Exception as e:  # noqa: BLE001
            log.debug("frame sync not available: %s", e)
        with sdk_call("starting the streams"):
            self._pipe.start(self._cfg)
        self._params_after_start()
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
                v = (float(f.get_x()), float(f.get_y()), float(f.get_z()))
                out.append(ImuSample(int(f.get_timestamp_us()) * 1000, gyro=v if kind == "gyro" else None,
                                     accel=v if kind == "accel" else None, frame="imu"))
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
        with sdk_call("waiting for frames"):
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
        depth = depth_to_metres(raw, 1000.0 / mm_per_unit)  # 65535 (out of range) is invalid too
        color = self._color_rgb(cf) if cf is not None else None
        intr = self._frame_intr
        if intr is None or (intr.width, intr.height) != (w, h):
            raise DeviceError(f"depth frame is {w}x{h} but the stream intrinsics are for "
                              f"{None if intr is None else (intr.width, intr.height)}")
        color_raw = color if not self._registered else None  # for software registration (capture/registration.py)
        if color is not None and (not self._registered or color.shape[:2] != (h, w)):
            color = None  # not registered to depth: colour stays out of the RGB-D frame (same rule as OpenNI2)
        meta: dict[str, Any] = {"system_ts_us": int(_call(df, "get_system_timestamp_us", 0) or 0)}
        if color_raw is not None:
            meta["color_raw"] = color_raw
        if self.metadata.has_imu:
            with self._imu_lock:
                meta["imu"], self._imu = self._imu, []
            if self._imu_R is not None:
                meta["imu_R_cam_imu"] = self._imu_R
        return make_frame(int(df.get_index()), depth, color, intr,
                          device_ts_ns=int(df.get_timestamp_us()) * 1000, host_ts_ns=host, **meta)

    def _stop(self) -> None:
        self._imu_stop.set()
        if self._imu_thread is not None:
            self._imu_thread.join(timeout=2.0)
            self._imu_thread = None
            with contextlib.suppress(Exception):  # stopping is best effort: the camera may be gone
                self._imu_pipe.stop()
        pipe = getattr(self, "_pipe", None)
        if pipe is not None and self._started:
            try:
                pipe.stop()
            except Exception as e:  # noqa: BLE001
                log.debug("pipeline stop: %s", e)


def list_orbbec(sdk: Any | None = None) -> list[dict[str, str]]:
    """Devices the Orbbec SDK sees (empty when it sees none), read without opening any of them."""
    ob = sdk or import_sdk()
    ctx = shared_context(ob, net=False)
    out = []
    with sdk_call("listing cameras"):
        dl = ctx.query_devices()
        for i in range(int(dl.get_count())):
            serial = str(dl.get_device_serial_number_by_index(i))
            out.append({"backend": "orbbec", "model": str(dl.get_device_name_by_index(i)), "serial": serial,
                        "pid": f"{int(dl.get_device_pid_by_index(i)):04x}", "uri": f"orbbec:{serial}"})
    return out
