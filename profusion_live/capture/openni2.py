"""OpenNI2 cameras (legacy Astra / Xtion / Kinect-1) through the ``openni`` ctypes binding.

The OpenNI2 library is looked up in, in order: the ``redist`` argument (``--openni2-redist``),
``$OPENNI2_REDIST64`` / ``$OPENNI2_REDIST`` (Orbbec's OpenNI SDK sets these; only it has the Orbbec
driver), then Debian's ``/usr/lib/x86_64-linux-gnu`` (``apt install libopenni2-0``: no Orbbec
support) and the usual library folders. ``uri="Dummy"`` opens OpenNI's synthetic device.

Intrinsics: Orbbec's camera-parameter property (id 14, values for 640x480, scaled to the stream)
where the device has it, else from the stream's field of view.
"""
from __future__ import annotations

import atexit
import ctypes
import gc
import logging
import math
import os
import threading
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.source import RGBDSource, SourceMetadata, depth_to_metres, make_frame, now_ns
from profusion_live.errors import DeviceError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

OBEXTENSION_ID_CAM_PARAMS = 14
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/local/lib", "/usr/lib", "/lib")


class OBCameraParams(ctypes.Structure):
    """Orbbec's OpenNI extension (property 14), as in the OpenNI SDK's ``OniCTypes.h``: 30 floats, 120 bytes.

    ``l`` = depth (IR) camera, ``r`` = colour camera; ``r2l_r``/``r2l_t`` map colour-camera points into
    the depth camera (mm). Older headers add ``int is_mirror`` (124 bytes): :data:`OB_CAMERA_PARAMS_LAYOUTS`.
    """

    _fields_ = [("l_intr_p", ctypes.c_float * 4), ("r_intr_p", ctypes.c_float * 4), ("r2l_r", ctypes.c_float * 9),
                ("r2l_t", ctypes.c_float * 3), ("l_k", ctypes.c_float * 5), ("r_k", ctypes.c_float * 5)]


class OBCameraParamsMirror(ctypes.Structure):
    """The 124-byte variant (``... r_k[5]; int is_mirror;``) of older Orbbec headers and drivers."""

    _fields_ = [*OBCameraParams._fields_, ("is_mirror", ctypes.c_int)]


#: Sizes tried in order: the driver checks the buffer size, so one of them is the one it knows.
OB_CAMERA_PARAMS_LAYOUTS = (OBCameraParams, OBCameraParamsMirror)
#: Distortion order of ``l_k``/``r_k``. Orbbec's headers disagree (``[k1,k2,k3,p1,p2]`` in the ROS
#: driver's and the extension header, ``[k1,k2,p1,p2,k3]`` in an OpenNI SDK comment); we follow the ROS
#: driver, which is what Orbbec's own camera_info publishing uses. Not checked against a device.
OB_DIST_ORDER = ("k1", "k2", "k3", "p1", "p2")

ONI_MAX_STR = 256


class OrbbecOniDeviceInfo(ctypes.Structure):
    """``OniDeviceInfo`` of Orbbec's OpenNI2 build (2.3.x): a ``serialNumber`` field, 1028 bytes.

    Upstream OpenNI2 (and the ``openni`` binding) declare 772 bytes without it, so with Orbbec's library
    the binding's buffer overruns and its vid/pid are read from inside the serial number.
    """

    _fields_ = [("uri", ctypes.c_char * ONI_MAX_STR), ("vendor", ctypes.c_char * ONI_MAX_STR),
                ("name", ctypes.c_char * ONI_MAX_STR), ("serialNumber", ctypes.c_char * ONI_MAX_STR),
                ("usbVendorId", ctypes.c_uint16), ("usbProductId", ctypes.c_uint16)]


def orbbec_abi(libdir: str | Path | None, version: tuple[int, ...] | None = None) -> bool:
    """Whether the OpenNI2 library in ``libdir`` is Orbbec's build (its ``OniDeviceInfo`` is 1028 bytes).

    ``PROFUSION_OPENNI2_ABI=orbbec|upstream`` overrides; else Orbbec's driver beside the library
    (``OpenNI2/Drivers/liborbbec*``) or a 2.3+ library version (upstream OpenNI2 ended at 2.2) says so.
    """
    env = os.environ.get("PROFUSION_OPENNI2_ABI", "").strip().lower()
    if env in ("orbbec", "upstream"):
        return env == "orbbec"
    if libdir is not None:
        drivers = Path(libdir) / "OpenNI2" / "Drivers"
        if drivers.is_dir() and any(drivers.glob("liborbbec*")):
            return True
    return version is not None and tuple(version[:2]) >= (2, 3)


def _orbbec_device_class(binding: Any) -> Any:
    """A subclass of the binding's ``Device`` that reads ``OniDeviceInfo`` with Orbbec's layout."""
    cached = getattr(binding, "_profusion_orbbec_device", None)
    if cached is not None:
        return cached
    c_api = binding.c_api

    class OrbbecDevice(binding.Device):
        def get_device_info(self) -> Any:
            if self._devinfo is None:  # type: ignore[has-type]
                info = OrbbecOniDeviceInfo()
                fn = c_api._the_dll["oniDeviceGetInfo"]  # a fresh function object: no argtypes of the binding's
                fn.restype = ctypes.c_int
                rc = fn(self._handle, ctypes.byref(info))
                if rc != 0:
                    raise DeviceError(f"OpenNI2: oniDeviceGetInfo failed (status {rc})")
                self._devinfo = info
                self.uri = info.uri
            return self._devinfo

        @classmethod
        def enumerate_uris(cls) -> list[bytes]:
            pdevs = ctypes.POINTER(OrbbecOniDeviceInfo)()
            count = ctypes.c_int()
            get, release = c_api._the_dll["oniGetDeviceList"], c_api._the_dll["oniReleaseDeviceList"]
            rc = get(ctypes.byref(pdevs), ctypes.byref(count))
            if rc != 0:
                raise DeviceError(f"OpenNI2: oniGetDeviceList failed (status {rc})")
            uris = [pdevs[i].uri for i in range(count.value)]
            release(pdevs)
            return uris

    binding._profusion_orbbec_device = OrbbecDevice
    return OrbbecDevice


def device_class(binding: Any) -> Any:
    """The ``Device`` class to use with the loaded library (the ABI shim for Orbbec's build)."""
    libdir = getattr(binding, "loaded_dll_directory", None)
    try:
        v = binding.get_version()
        version = (int(v.major), int(v.minor))
    except Exception:  # noqa: BLE001
        version = None
    if orbbec_abi(libdir, version) and hasattr(binding, "c_api"):
        log.debug("OpenNI2: Orbbec's build in %s (version %s): using its OniDeviceInfo layout", libdir, version)
        return _orbbec_device_class(binding)
    return binding.Device


def lib_dirs(redist: str | None = None) -> list[str]:
    out = []
    for d in (redist, os.environ.get("OPENNI2_REDIST64"), os.environ.get("OPENNI2_REDIST"), *LIB_DIRS):
        if d and d not in out:
            out.append(d)
    return out


def import_openni2(redist: str | None = None, binding: Any | None = None) -> Any:
    """The initialised ``openni.openni2`` module; DeviceError with an install hint when it can't load."""
    if binding is None:
        try:
            from openni import openni2
        except ImportError as e:
            raise DeviceError(f"OpenNI2 binding not installed ({e}): `pip install openni`") from None
        binding = openni2
    if binding.is_initialized():
        return binding
    dirs = [d for d in lib_dirs(redist)
            if (Path(d) / "libOpenNI2.so").is_file() or (Path(d) / "libOpenNI2.so.0").is_file()]
    if not dirs:
        raise DeviceError("libOpenNI2.so not found (looked in " + ", ".join(lib_dirs(redist)) + "); install Orbbec's "
                          "OpenNI SDK and set OPENNI2_REDIST, or `apt install libopenni2-0` (no Orbbec driver)")
    cwd = os.getcwd()
    errors = []
    for d in dirs:
        lib = Path(d) / "libOpenNI2.so"
        if not lib.is_file():  # Debian ships only the .so.0 unless -dev is installed: the binding wants .so
            shim = _shim_dir(Path(d))
            if shim is None:
                errors.append(f"{d}: only libOpenNI2.so.0 and no OpenNI2/Drivers folder beside it")
                continue
            d = str(shim)
        try:
            binding.initialize(d)
            return binding
        except Exception as e:  # noqa: BLE001
            errors.append(f"{d}: {e}")
        finally:
            os.chdir(cwd)  # initialize() chdirs into the library folder
    raise DeviceError("OpenNI2 could not be initialised: " + "; ".join(errors))


def _shim_dir(libdir: Path) -> Path | None:
    """A folder with ``libOpenNI2.so`` and ``OpenNI2/`` linked to Debian's ``.so.0`` and drivers.

    OpenNI2 loads its drivers from ``OpenNI2/Drivers`` beside the library it was loaded from, and the
    binding loads ``<dir>/libOpenNI2.so``, which only the -dev package provides.
    """
    from profusion_live.util import cache_dir

    so0, drivers = libdir / "libOpenNI2.so.0", libdir / "OpenNI2"
    if not so0.is_file() or not (drivers / "Drivers").is_dir():
        return None
    shim = cache_dir() / "openni2-shim"
    shim.mkdir(parents=True, exist_ok=True)
    for name, target in (("libOpenNI2.so", so0), ("OpenNI2", drivers)):
        link = shim / name
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target)
    return shim


_live: weakref.WeakSet[OpenNI2Source] = weakref.WeakSet()
_live_lock = threading.Lock()
_atexit_for: set[int] = set()


def _take_over_shutdown(binding: Any) -> None:
    """Replace the binding's atexit ``unload`` by an ordered one (stop sources first, then unload).

    The binding's own handler shuts OpenNI2 down while streams may still run, and OpenNI2's Dummy
    driver keeps a colour thread running shortly after ``stop()``: the process then dies with SIGSEGV
    (exit 139) after the work is done.
    """
    if id(binding) in _atexit_for:
        return
    _atexit_for.add(id(binding))
    unload = getattr(binding, "unload", None)
    if unload is not None:
        atexit.unregister(unload)
    atexit.register(_shutdown_at_exit, binding)


def _shutdown_at_exit(binding: Any) -> None:
    for src in list(_live):
        try:
            src.stop()
        except Exception as e:  # noqa: BLE001 - exiting anyway
            log.debug("OpenNI2: stopping a source at exit: %s", e)
    _unload(binding)


def _unload(binding: Any) -> None:
    """``oniShutdown`` once no source uses the library (frames released first)."""
    with _live_lock:
        if len(_live):
            return
        gc.collect()  # frames and streams the binding still tracks are released before the shutdown
        try:
            if binding.is_initialized() and hasattr(binding, "unload"):
                binding.unload()
        except Exception as e:  # noqa: BLE001
            log.debug("OpenNI2: unload: %s", e)


class OpenNI2Source(RGBDSource):
    """An OpenNI2 device: depth (mm) registered to colour where the device supports it.

    Colour is kept only when it is registered to depth: by the device, or in software when the
    device's calibration (Orbbec's camera parameters) gives both pinholes and ``T_color_depth``.
    Otherwise frames carry depth only (the same rule as the Orbbec backend).
    """

    #: Seconds to wait between stopping the streams and destroying them (at least two frame periods):
    #: OpenNI2's Dummy driver's colour thread runs on briefly after stop() and crashes the process if
    #: the stream is destroyed under it.
    stop_grace_s: float = 0.07

    def __init__(self, uri: str | None = None, *, redist: str | None = None, size: tuple[int, int] = (640, 480),
                 fps: int = 30, color: bool = True, register: bool = True, binding: Any | None = None) -> None:
        super().__init__()
        self.uri, self.redist, self.size, self.fps_req = uri, redist, size, int(fps)
        self.want_color, self.want_register = color, register
        self._binding = binding
        # the binding's Device and its depth / colour VideoStreams while open
        self._dev: Any = None
        self._ds: Any = None
        self._cs: Any = None

    def _open(self) -> SourceMetadata:
        n2 = self._n2 = import_openni2(self.redist, self._binding)
        _take_over_shutdown(n2)
        Device = device_class(n2)
        try:
            if self.uri:
                dev = Device.open_file(self.uri.encode() if isinstance(self.uri, str) else self.uri)
            else:
                dev = Device.open_any()
        except Exception as e:  # noqa: BLE001
            what = f"device {self.uri}" if self.uri else "any device"
            raise DeviceError(f"OpenNI2: cannot open {what}: {e}") from None
        self._dev = dev
        with _live_lock:
            _live.add(self)
        ds = dev.create_depth_stream()
        if ds is None:
            raise DeviceError("OpenNI2 device has no depth sensor")
        w, h = self.size
        try:
            ds.configure_mode(w, h, self.fps_req, n2.PIXEL_FORMAT_DEPTH_1_MM)
        except Exception as e:  # noqa: BLE001 - e.g. the Dummy device has fixed modes
            log.info("OpenNI2: keeping the default depth mode (%s)", e)
        try:
            ds.set_mirroring_enabled(False)  # OpenNI mirrors by default
        except Exception as e:  # noqa: BLE001
            log.debug("OpenNI2: depth mirroring stays on (%s)", e)
        cs = None
        if self.want_color:
            try:
                cs = dev.create_color_stream()
            except Exception:  # noqa: BLE001
                cs = None
            if cs is not None:
                try:
                    cs.configure_mode(w, h, self.fps_req, n2.PIXEL_FORMAT_RGB888)
                except Exception as e:  # noqa: BLE001
                    log.debug("OpenNI2: keeping the default colour mode (%s)", e)
                try:
                    cs.set_mirroring_enabled(False)
                except Exception as e:  # noqa: BLE001
                    log.debug("OpenNI2: colour mirroring stays on (%s)", e)
        registered = False
        if cs is not None and self.want_register:
            try:
                if dev.is_image_registration_mode_supported(n2.IMAGE_REGISTRATION_DEPTH_TO_COLOR):
                    dev.set_image_registration_mode(n2.IMAGE_REGISTRATION_DEPTH_TO_COLOR)
                    registered = True
            except Exception as e:  # noqa: BLE001
                log.info("OpenNI2: depth-to-colour registration unavailable (%s)", e)
        try:
            dev.set_depth_color_sync_enabled(True)
        except Exception as e:  # noqa: BLE001
            log.debug("OpenNI2: no depth-colour frame sync (%s)", e)
        self._ds, self._cs = ds, cs
        vm = ds.get_video_mode()
        dw, dh = int(vm.resolutionX), int(vm.resolutionY)
        self._depth_units = 10000.0 if vm.pixelFormat == n2.PIXEL_FORMAT_DEPTH_100_UM else 1000.0
        intr, T, c_intr = self._intrinsics(dev, ds, dw, dh, registered)
        info = dev.get_device_info()
        dec = lambda v: v.decode(errors="replace") if isinstance(v, bytes) else str(v)
        # colour rule: registered by the device, or registered here in software from a known calibration
        self._sw_reg = None
        prof = self._calibration  # a profile with T_color_depth: its Registrar registers instead (source.py)
        if cs is not None and not registered and getattr(prof, "T_color_depth", None) is None:
            if T is not None and c_intr is not None:
                self._sw_reg = (intr, c_intr, T)
                log.info("OpenNI2: the device does not register depth to colour; registering in software "
                         "from its camera parameters")
            else:
                log.warning("OpenNI2: colour is not registered to depth and no calibration links them; "
                            "recording depth only")
        self._registered = registered
        frame_intr: Intrinsics = c_intr if (self._sw_reg is not None and c_intr is not None) else intr
        self._intr = frame_intr
        reg = registered or self._sw_reg is not None
        serial = dec(getattr(info, "serialNumber", b"") or b"") or dec(info.uri)
        return SourceMetadata(
            backend="openni2", model=f"{dec(info.vendor)} {dec(info.name)}".strip(), serial=serial,
            firmware="", depth_intrinsics=frame_intr, color_intrinsics=frame_intr if reg else c_intr,
            T_color_depth=np.eye(4) if reg else T, registered=reg, depth_scale=self._depth_units,
            fps=float(vm.fps), has_color=cs is not None and reg, has_imu=False,
            extra={"usb_vid": f"{int(info.usbVendorId):04x}", "usb_pid": f"{int(info.usbProductId):04x}",
                   "uri": dec(info.uri), "openni_version": str(self._version()),
                   "registration": "device" if registered else ("software" if reg else "none"),
                   "abi": "orbbec" if isinstance(info, OrbbecOniDeviceInfo) else "upstream",
                   "T_color_depth_raw": None if T is None else np.asarray(T).tolist()})

    def _version(self) -> str:
        try:
            v = self._n2.get_version()
            return f"{v.major}.{v.minor}.{v.maintenance}.{v.build}"
        except Exception:  # noqa: BLE001
            return ""

    def _camera_params(self, dev: Any) -> Any | None:
        """Orbbec's property 14 with whichever struct size the driver accepts (None elsewhere)."""
        for layout in OB_CAMERA_PARAMS_LAYOUTS:
            try:
                p = dev.get_property(OBEXTENSION_ID_CAM_PARAMS, layout)
            except Exception as e:  # noqa: BLE001 - only Orbbec's driver has this property
                log.debug("OpenNI2: camera params as %d bytes: %s", ctypes.sizeof(layout), e)
                continue
            if p.l_intr_p[0] > 0 or p.r_intr_p[0] > 0:
                return p
        return None

    def _intrinsics(self, dev: Any, ds: Any, w: int, h: int,
                    registered: bool) -> tuple[Intrinsics, np.ndarray | None, Intrinsics | None]:
        """(depth-image intrinsics, T_color_depth or None, colour intrinsics or None) at ``w`` x ``h``."""
        p = self._camera_params(dev)
        if p is not None:
            s = w / 640.0  # the values are for 640x480

            def pinhole(vals: list[float], k: Any) -> Intrinsics | None:
                if not (all(math.isfinite(v) for v in vals) and vals[0] > 0 and vals[1] > 0):
                    return None
                dist = dict(zip(OB_DIST_ORDER, (float(x) for x in k)))
                d = tuple(dist[n] for n in ("k1", "k2", "p1", "p2", "k3"))  # -> OpenCV order
                d = d if any(d) and all(math.isfinite(x) for x in d) else ()
                return Intrinsics(vals[0] * s, vals[1] * s, vals[2] * s, vals[3] * s, w, h, d)

            d_intr, c_intr = pinhole(list(p.l_intr_p), p.l_k), pinhole(list(p.r_intr_p), p.r_k)
            T = None
            R, t = np.asarray(list(p.r2l_r), np.float64).reshape(3, 3), np.asarray(list(p.r2l_t), np.float64)
            if np.isfinite(R).all() and np.isfinite(t).all() and abs(np.linalg.det(R) - 1.0) < 1e-3:
                T_depth_color = np.eye(4)
                T_depth_color[:3, :3], T_depth_color[:3, 3] = R, t / 1000.0  # r2l: colour -> depth, mm
                T = np.linalg.inv(T_depth_color)
            frame = c_intr if registered else d_intr
            if frame is not None:
                return frame, T, c_intr
        try:
            hfov, vfov = float(ds.get_horizontal_fov()), float(ds.get_vertical_fov())
        except Exception:  # noqa: BLE001 - not implemented by e.g. the Dummy device
            hfov = vfov = float("nan")
        if not (0 < hfov < math.pi) or not (0 < vfov < math.pi):
            log.warning("OpenNI2: no field of view reported; assuming fx = fy = 570 at 640 px")
            fx = fy = 570.0 * w / 640.0
        else:
            fx, fy = (w / 2) / math.tan(hfov / 2), (h / 2) / math.tan(vfov / 2)
        return Intrinsics(fx, fy, (w - 1) / 2, (h - 1) / 2, w, h), None, None

    def _start(self) -> None:
        self._ds.start()
        if self._cs is not None:
            self._cs.start()

    def _read(self, timeout: float) -> RGBDFrame | None:
        n2 = self._n2
        streams = [self._ds] + ([self._cs] if self._cs is not None else [])
        got: dict[int, Any] = {}
        deadline = time.monotonic() + timeout
        while len(got) < len(streams):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            s = n2.wait_for_any_stream([x for i, x in enumerate(streams) if i not in got], timeout=left)
            if s is None:
                break
            got[streams.index(s)] = s.read_frame()
        host = now_ns()
        df = got.get(0)
        if df is None:
            return None
        dw, dh = int(df.width), int(df.height)
        raw = np.ctypeslib.as_array(df.get_buffer_as_uint16())
        stride = int(getattr(df, "stride", 2 * dw) or 2 * dw) // 2
        raw = raw[: dh * stride].reshape(dh, stride)[:, :dw].copy()  # the buffer is a view into the driver's
        depth = depth_to_metres(raw, self._depth_units)
        color = None
        extra: dict[str, Any] = {}
        cf = got.get(1)
        if cf is not None:
            cw, ch = int(cf.width), int(cf.height)
            buf = np.ctypeslib.as_array(cf.get_buffer_as_uint8())
            cstride = int(getattr(cf, "stride", 3 * cw) or 3 * cw)
            c = buf[: ch * cstride].reshape(ch, cstride)[:, : 3 * cw].reshape(ch, cw, 3).copy()
            if self._registered:
                color = c if (ch, cw) == (dh, dw) else None
            elif self._sw_reg is not None:  # the device's own calibration: register here (ops.register kernel)
                from profusion_live.ops.register import register_depth

                k_d, k_c, T = self._sw_reg
                if (k_c.width, k_c.height) != (cw, ch):
                    k_c = k_c.scaled(cw / k_c.width)
                if (k_d.width, k_d.height) != (dw, dh):
                    k_d = k_d.scaled(dw / k_d.width)
                depth, color = register_depth(depth, k_d, T, k_c), c
                dw, dh = cw, ch
            else:  # kept for software registration with a calibration profile (capture/registration.py)
                extra["color_raw"] = c
        elif self._sw_reg is not None:
            return None  # no colour with this depth frame: nothing to register onto
        intr = self._intr
        if (intr.width, intr.height) != (dw, dh):
            intr = intr.scaled(dw / intr.width)
        return make_frame(int(df.frameIndex), depth, color, intr, device_ts_ns=int(df.timestamp) * 1000,
                          host_ts_ns=host, color_ts_ns=None if cf is None else int(cf.timestamp) * 1000, **extra)

    def _stop(self) -> None:
        """Stop the streams, let the driver threads finish, destroy the streams, close, unload."""
        streams = [s for s in (self._cs, self._ds) if s is not None]
        for s in streams:
            try:
                s.stop()
            except Exception as e:  # noqa: BLE001
                log.debug("OpenNI2: stream stop: %s", e)
        if streams and self._started:
            time.sleep(max(self.stop_grace_s, 2.0 / max(1, self.fps_req)))
        for s in streams:
            close = getattr(s, "close", None)
            if close is not None:
                try:
                    close()  # oniStreamDestroy
                except Exception as e:  # noqa: BLE001
                    log.debug("OpenNI2: stream destroy: %s", e)
        if self._dev is not None:
            try:
                self._dev.close()
            except Exception as e:  # noqa: BLE001
                log.debug("OpenNI2: device close: %s", e)
        self._dev = self._ds = self._cs = None
        with _live_lock:
            _live.discard(self)
        n2 = getattr(self, "_n2", None)
        if n2 is not None:
            _unload(n2)


def list_openni2(redist: str | None = None, binding: Any | None = None) -> list[dict[str, str]]:
    n2 = import_openni2(redist, binding)
    _take_over_shutdown(n2)
    uris = device_class(n2).enumerate_uris()
    return [{"backend": "openni2", "model": "OpenNI2 device", "serial": "",
             "uri": u.decode() if isinstance(u, bytes) else str(u)}
            for u in uris]
