"""OpenNI2 cameras (legacy Astra / Xtion / Kinect-1) through the ``openni`` ctypes binding.

The OpenNI2 library is looked up in, in order: the ``redist`` argument (``--openni2-redist``),
``$OPENNI2_REDIST64`` / ``$OPENNI2_REDIST`` (Orbbec's OpenNI SDK sets these; only it has the Orbbec
driver), then Debian's ``/usr/lib/x86_64-linux-gnu`` (``apt install libopenni2-0``: no Orbbec
support) and the usual library folders. ``uri="Dummy"`` opens OpenNI's synthetic device.

Intrinsics: Orbbec's camera-parameter property (id 14, values for 640x480, scaled to the stream)
where the device has it, else from the stream's field of view.
"""
from __future__ import annotations

import ctypes
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.source import RGBDSource, SourceMetadata, make_frame, now_ns
from profusion_live.errors import DeviceError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

OBEXTENSION_ID_CAM_PARAMS = 14
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/local/lib", "/usr/lib", "/lib")


class OBCameraParams(ctypes.Structure):
    """Orbbec's OpenNI extension: depth (l) and colour (r) pinholes, colour-from-depth extrinsics."""

    _fields_ = [("l_intr_p", ctypes.c_float * 4), ("r_intr_p", ctypes.c_float * 4), ("r2l_r", ctypes.c_float * 9),
                ("r2l_t", ctypes.c_float * 3), ("l_k", ctypes.c_float * 5), ("r_k", ctypes.c_float * 5),
                ("is_mirror", ctypes.c_int)]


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
            from openni import openni2 as binding  # type: ignore[import-not-found,no-redef]
        except ImportError as e:
            raise DeviceError(f"OpenNI2 binding not installed ({e}): `pip install openni`") from None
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
    from profusion_live.capture.devices import cache_dir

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


class OpenNI2Source(RGBDSource):
    """An OpenNI2 device: depth (mm) registered to colour where the device supports it."""

    def __init__(self, uri: str | None = None, *, redist: str | None = None, size: tuple[int, int] = (640, 480),
                 fps: int = 30, color: bool = True, register: bool = True, binding: Any | None = None) -> None:
        super().__init__()
        self.uri, self.redist, self.size, self.fps_req = uri, redist, size, int(fps)
        self.want_color, self.want_register = color, register
        self._binding = binding
        self._dev = self._ds = self._cs = None

    def _open(self) -> SourceMetadata:
        n2 = self._n2 = import_openni2(self.redist, self._binding)
        try:
            if self.uri:
                dev = n2.Device.open_file(self.uri.encode() if isinstance(self.uri, str) else self.uri)
            else:
                dev = n2.Device.open_any()
        except Exception as e:  # noqa: BLE001
            what = f"device {self.uri}" if self.uri else "any device"
            raise DeviceError(f"OpenNI2: cannot open {what}: {e}") from None
        self._dev = dev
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
        except Exception:  # noqa: BLE001
            pass
        cs = None
        if self.want_color:
            try:
                cs = dev.create_color_stream()
            except Exception:  # noqa: BLE001
                cs = None
            if cs is not None:
                try:
                    cs.configure_mode(w, h, self.fps_req, n2.PIXEL_FORMAT_RGB888)
                except Exception:  # noqa: BLE001
                    pass
                try:
                    cs.set_mirroring_enabled(False)
                except Exception:  # noqa: BLE001
                    pass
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
        except Exception:  # noqa: BLE001
            pass
        self._ds, self._cs = ds, cs
        vm = ds.get_video_mode()
        dw, dh = int(vm.resolutionX), int(vm.resolutionY)
        self._depth_units = 10000.0 if vm.pixelFormat == n2.PIXEL_FORMAT_DEPTH_100_UM else 1000.0
        intr, T = self._intrinsics(dev, ds, dw, dh, registered)
        info = dev.get_device_info()
        dec = lambda v: v.decode(errors="replace") if isinstance(v, bytes) else str(v)  # noqa: E731
        self._registered = registered
        self._intr = intr
        return SourceMetadata(
            backend="openni2", model=f"{dec(info.vendor)} {dec(info.name)}".strip(), serial=dec(info.uri),
            firmware="", depth_intrinsics=intr, color_intrinsics=intr if registered else None,
            T_color_depth=np.eye(4) if registered else T, registered=registered, depth_scale=self._depth_units,
            fps=float(vm.fps), has_color=cs is not None, has_imu=False,
            extra={"usb_vid": f"{int(info.usbVendorId):04x}", "usb_pid": f"{int(info.usbProductId):04x}",
                   "openni_version": str(self._version())})

    def _version(self) -> str:
        try:
            v = self._n2.get_version()
            return f"{v.major}.{v.minor}.{v.maintenance}.{v.build}"
        except Exception:  # noqa: BLE001
            return ""

    def _intrinsics(self, dev: Any, ds: Any, w: int, h: int, registered: bool) -> tuple[Intrinsics, np.ndarray | None]:
        T = None
        try:
            p = dev.get_property(OBEXTENSION_ID_CAM_PARAMS, OBCameraParams)
            vals = list(p.r_intr_p if registered else p.l_intr_p)
            if all(math.isfinite(v) for v in vals) and vals[0] > 0 and vals[1] > 0:
                s = w / 640.0  # the values are for 640x480
                dist = tuple(float(x) for x in (p.r_k if registered else p.l_k))
                k1, k2, k3, p1, p2 = dist  # Orbbec order -> OpenCV k1 k2 p1 p2 k3
                d = (k1, k2, p1, p2, k3) if any(dist) and all(math.isfinite(x) for x in dist) else ()
                T = np.eye(4)
                T[:3, :3] = np.asarray(list(p.r2l_r), dtype=np.float64).reshape(3, 3)
                T[:3, 3] = np.asarray(list(p.r2l_t), dtype=np.float64) / 1000.0
                return Intrinsics(vals[0] * s, vals[1] * s, vals[2] * s, vals[3] * s, w, h, d), T
        except Exception as e:  # noqa: BLE001 - only Orbbec's driver has this property
            log.debug("OpenNI2: no Orbbec camera params (%s); using the field of view", e)
        try:
            hfov, vfov = float(ds.get_horizontal_fov()), float(ds.get_vertical_fov())
        except Exception:  # noqa: BLE001 - not implemented by e.g. the Dummy device
            hfov = vfov = float("nan")
        if not (0 < hfov < math.pi) or not (0 < vfov < math.pi):
            log.warning("OpenNI2: no field of view reported; assuming fx = fy = 570 at 640 px")
            fx = fy = 570.0 * w / 640.0
        else:
            fx, fy = (w / 2) / math.tan(hfov / 2), (h / 2) / math.tan(vfov / 2)
        return Intrinsics(fx, fy, (w - 1) / 2, (h - 1) / 2, w, h), T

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
        depth = raw.astype(np.float32) / np.float32(self._depth_units)
        depth[raw == 0] = 0.0
        color = None
        extra: dict[str, Any] = {}
        cf = got.get(1)
        if cf is not None:
            cw, ch = int(cf.width), int(cf.height)
            buf = np.ctypeslib.as_array(cf.get_buffer_as_uint8())
            cstride = int(getattr(cf, "stride", 3 * cw) or 3 * cw)
            c = buf[: ch * cstride].reshape(ch, cstride)[:, : 3 * cw].reshape(ch, cw, 3).copy()
            color = c if (ch, cw) == (dh, dw) else None
            if not self._registered:  # for software registration (capture/registration.py)
                extra["color_raw"] = c
        intr = self._intr
        if (intr.width, intr.height) != (dw, dh):
            intr = intr.scaled(dw / intr.width)
        return make_frame(int(df.frameIndex), depth, color, intr, device_ts_ns=int(df.timestamp) * 1000,
                          host_ts_ns=host, color_ts_ns=None if cf is None else int(cf.timestamp) * 1000, **extra)

    def _stop(self) -> None:
        for s in (self._cs, self._ds):
            if s is not None:
                try:
                    s.stop()
                except Exception:  # noqa: BLE001
                    pass
        if self._dev is not None:
            try:
                self._dev.close()
            except Exception:  # noqa: BLE001
                pass
        self._dev = self._ds = self._cs = None


def list_openni2(redist: str | None = None, binding: Any | None = None) -> list[dict[str, str]]:
    n2 = import_openni2(redist, binding)
    uris = n2.Device.enumerate_uris()
    return [{"backend": "openni2", "model": "OpenNI2 device", "serial": "",
             "uri": u.decode() if isinstance(u, bytes) else str(u)}
            for u in uris]
