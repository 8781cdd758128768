"""V4L2 cameras through OpenCV: colour only (e.g. Astra Pro's UVC colour camera), or diagnostics.

Raw UVC depth from Orbbec cameras is often not millimetres (disparity, packed 14-bit, raw ToF), so
this backend never interprets depth: frames carry an all-zero depth image and ``has_depth=False``.
"""
from __future__ import annotations

import glob
import logging
from typing import Any

import numpy as np

from profusion_live.capture.source import RGBDSource, SourceMetadata, make_frame, now_ns
from profusion_live.errors import DeviceError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)


FORMATS = ("MJPG", "YUYV")


def list_video_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"))


def fourcc_code(s: str) -> int:
    """``"MJPG"`` -> the V4L2 / OpenCV fourcc integer."""
    return sum(ord(c) << (8 * i) for i, c in enumerate(s[:4].ljust(4)))


def fourcc_text(code: float) -> str:
    v = int(code)
    return "".join(chr((v >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ")


class V4L2Source(RGBDSource):
    """A V4L2 colour camera (``device`` = index or /dev/videoN).

    The pixel format is negotiated: ``fourcc`` first (MJPG by default: full size at full rate over
    USB 2), then the other of MJPG / YUYV; size and rate are requested and read back, and a camera
    that delivers something else is reported (a warning; an error when it takes neither format).
    """

    def __init__(self, device: int | str = 0, *, size: tuple[int, int] | None = (640, 480), fps: int = 30,
                 fourcc: str = "MJPG", intrinsics: Intrinsics | None = None, cv2_module: Any | None = None) -> None:
        super().__init__()
        if fourcc not in FORMATS:
            raise DeviceError(f"V4L2: pixel format must be one of {', '.join(FORMATS)}, got {fourcc!r}")
        self.device, self.size, self.fps_req, self._intr_arg = device, size, int(fps), intrinsics
        self.fourcc = fourcc
        self._cv2: Any = cv2_module  # the cv2 module (a stand-in in tests), imported at open when None
        self._cap: Any = None  # the cv2.VideoCapture while open
        self._seq = 0

    def _open(self) -> SourceMetadata:
        cv2 = self._cv2
        if cv2 is None:
            import cv2
            self._cv2 = cv2
        dev = self.device
        if isinstance(dev, str) and dev.isdigit():
            dev = int(dev)
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DeviceError(f"V4L2: cannot open {dev} (no such device, or no permission: add yourself to the "
                              "'video' group)")
        fmt = self._negotiate(cap, dev)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or self.fps_req)
        if self.size and (w, h) != tuple(self.size):
            log.warning("V4L2: %s refused %dx%d in %s; it delivers %dx%d", dev, self.size[0], self.size[1], fmt, w, h)
        if abs(fps - self.fps_req) > 0.5:
            log.warning("V4L2: %s refused %d fps at %dx%d %s; it delivers %.3g fps", dev, self.fps_req, w, h, fmt, fps)
        self._cap = cap
        intr = self._intr_arg
        if intr is None:
            log.warning("V4L2: no calibration given; assuming a ~60 degree horizontal field of view")
            f = 0.87 * w
            intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
        elif (intr.width, intr.height) != (w, h):
            intr = intr.scaled(w / intr.width)
        self._intr = intr
        return SourceMetadata(backend="v4l2", model=f"V4L2 {dev}", serial=str(dev), depth_intrinsics=intr,
                              color_intrinsics=intr, registered=True, fps=fps, has_depth=False,
                              extra={"fourcc": fmt, "requested": {"fourcc": self.fourcc, "fps": self.fps_req,
                                                                  "size": list(self.size) if self.size else None}})

    def _negotiate(self, cap: Any, dev: Any) -> str:
        """Set the pixel format (then size and rate, in that order, as V4L2 wants); the format it took."""
        cv2 = self._cv2
        tried = []
        for fmt in (self.fourcc, *(f for f in FORMATS if f != self.fourcc)):
            cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(fmt))
            if self.size:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
            cap.set(cv2.CAP_PROP_FPS, self.fps_req)
            got = fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
            if got == fmt:
                if fmt != self.fourcc:
                    log.warning("V4L2: %s refused %s; using %s", dev, self.fourcc, fmt)
                return fmt
            tried.append(f"{fmt} -> {got or 'nothing'}")
        cap.release()
        raise DeviceError(f"V4L2: {dev} takes neither MJPG nor YUYV ({'; '.join(tried)}); "
                          f"check its formats with `v4l2-ctl -d {dev} --list-formats-ext`")

    def _read(self, timeout: float) -> RGBDFrame | None:
        cv2 = self._cv2
        ok, bgr = self._cap.read()
        host = now_ns()
        if not ok or bgr is None:
            return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        intr = self._intr
        if (intr.width, intr.height) != (w, h):
            intr = intr.scaled(w / intr.width)
        pos = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        dev_ns = int(pos * 1e6) if pos and pos > 0 else None
        self._seq += 1
        return make_frame(self._seq - 1, np.zeros((h, w), np.float32), rgb, intr, device_ts_ns=dev_ns, host_ts_ns=host)

    def _stop(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
