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


def list_video_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"))


class V4L2Source(RGBDSource):
    """A V4L2 colour camera (``device`` = index or /dev/videoN)."""

    def __init__(self, device: int | str = 0, *, size: tuple[int, int] | None = (640, 480), fps: int = 30,
                 intrinsics: Intrinsics | None = None, cv2_module: Any | None = None) -> None:
        super().__init__()
        self.device, self.size, self.fps_req, self._intr_arg = device, size, int(fps), intrinsics
        self._cv2 = cv2_module
        self._cap = None
        self._seq = 0

    def _open(self) -> SourceMetadata:
        cv2 = self._cv2
        if cv2 is None:
            import cv2  # type: ignore[no-redef]
            self._cv2 = cv2
        dev = self.device
        if isinstance(dev, str) and dev.isdigit():
            dev = int(dev)
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DeviceError(f"V4L2: cannot open {dev} (no such device, or no permission: add yourself to the "
                              "'video' group)")
        if self.size:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        cap.set(cv2.CAP_PROP_FPS, self.fps_req)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or self.fps_req)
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
                              color_intrinsics=intr, registered=True, fps=fps, has_depth=False)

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
