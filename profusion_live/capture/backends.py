"""``--camera`` specs -> sources.

``auto``, ``orbbec[:SERIAL]``, ``openni2[:URI]``, ``v4l2[:DEVICE]``, ``replay:PATH``.
"""
from __future__ import annotations

import logging
from typing import Any

from profusion_live.capture.source import RGBDSource
from profusion_live.errors import DeviceError

log = logging.getLogger(__name__)

BACKENDS = ("auto", "orbbec", "openni2", "v4l2", "replay")


def open_source(spec: str, *, fps: float | None = None, loop: bool = False, realtime: bool = True,
                openni2_redist: str | None = None, align: str = "sw", imu: bool = False,
                size: tuple[int, int] | None = None, calibration: Any = None, **replay_kw: Any) -> RGBDSource:
    """A (not yet started) source for ``spec``; DeviceError with advice when nothing fits.

    ``calibration``: a profile (name, path or :class:`profusion_live.calib.CameraInfo`) used instead of the
    device's calibration; with the depth sensor and ``T_color_depth`` in it, an unregistered stream is
    registered to colour in software (:meth:`RGBDSource.use_calibration`)."""
    if calibration is not None:
        from profusion_live.calib import CameraInfo, read_camera_info

        info = calibration if isinstance(calibration, CameraInfo) else read_camera_info(calibration)
        if info.depth_intrinsics is not None and info.T_color_depth is not None and spec.split(":")[0] == "orbbec":
            align = "none"  # raw streams, registered by us with the profile's extrinsics
        src = open_source(spec, fps=fps, loop=loop, realtime=realtime, openni2_redist=openni2_redist, align=align,
                          imu=imu, size=size, **replay_kw)
        if info.depth_intrinsics is not None and info.T_color_depth is not None and hasattr(src, "want_register"):
            src.want_register = False  # OpenNI2: raw streams, registered by us
        return src.use_calibration(info)
    kind, _, arg = spec.partition(":")
    kind = kind.strip().lower()
    if kind == "replay":
        from profusion_live.capture.replay import DatasetSource

        if not arg:
            raise DeviceError("replay needs a path: --camera replay:PATH (a dataset folder or an .mcap recording)")
        return DatasetSource(arg, realtime=realtime, fps=fps, loop=loop, host_clock=False, **replay_kw)
    if kind == "orbbec":
        from profusion_live.capture.orbbec import OrbbecSource

        return OrbbecSource(arg or None, fps=int(fps or 30), align=align, imu=imu, color_size=size)
    if kind == "openni2":
        from profusion_live.capture.openni2 import OpenNI2Source

        return OpenNI2Source(arg or None, redist=openni2_redist, fps=int(fps or 30), size=size or (640, 480))
    if kind == "v4l2":
        from profusion_live.capture.v4l2 import V4L2Source

        return V4L2Source(arg or 0, fps=int(fps or 30), size=size or (640, 480))
    if kind == "auto":
        from profusion_live.capture.openni2 import list_openni2
        from profusion_live.capture.orbbec import list_orbbec

        why = []
        try:
            devs = list_orbbec()
            if devs:
                log.info("auto: using Orbbec SDK device %s %s", devs[0]["model"], devs[0]["serial"])
                return open_source("orbbec:" + devs[0]["serial"], fps=fps, align=align, imu=imu, size=size)
            why.append("the Orbbec SDK sees no camera")
        except DeviceError as e:
            why.append(str(e))
        try:
            uris = list_openni2(openni2_redist)
            if uris:
                return open_source("openni2:" + uris[0]["uri"], fps=fps, openni2_redist=openni2_redist, size=size)
            why.append("OpenNI2 sees no device")
        except DeviceError as e:
            why.append(str(e))
        raise DeviceError("no depth camera found (" + "; ".join(why) + "); run `profusion devices`, or record a "
                          "replay with --camera replay:PATH")
    raise DeviceError(f"unknown camera {spec!r}; use one of auto, orbbec[:SERIAL], openni2[:URI], v4l2[:DEVICE], "
                      "replay:PATH")
