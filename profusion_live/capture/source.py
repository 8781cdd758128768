"""The one protocol every frame source follows: live cameras and replays alike.

A source is opened (``open``: find the device, read calibration), started (``start``: streams
running), read (``read(timeout) -> RGBDFrame | None``) and stopped (``stop``). It is a context
manager (``with source: ...`` opens, starts and stops). Units are converted once, here:

* ``frame.depth`` float32 metres (0 = invalid), ``frame.color`` uint8 RGB HxWx3 (or None);
* ``frame.meta["device_ts_ns"]`` (sensor clock) and ``frame.meta["host_ts_ns"]`` (host wall clock
  when the frame arrived), both int nanoseconds; ``frame.timestamp`` = device time in seconds
  (host time where the device gives none; the dataset's time for replays);
* ``frame.meta["seq"]`` the source's frame counter; ``frame.meta["imu"]`` the
  :class:`~profusion_live.frame.ImuSample` readings that arrived since the previous frame where the source has
  an IMU stream, and ``frame.meta["imu_R_cam_imu"]`` (3x3, IMU axes -> camera axes) where it knows it.

Replay sources set ``end_of_stream`` once every frame has been read; ``read`` then returns None.
Every source also answers, with defaults here: ``fps`` (frames per second it delivers), ``supports_reopen``
and ``reopen()`` (close and open the device again after a stall; replays cannot), ``groundtruth()`` (None, or
``(timestamps, T_world_cam poses)`` for replays of data with ground truth), ``skipped`` (the ``(index,
reason)`` of frames that could not be read) and ``describe()`` (one line naming the source for reports).
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from profusion_live.frame import Intrinsics, RGBDFrame, depth_to_metres  # noqa: F401 - re-exported for the sources

if TYPE_CHECKING:
    from typing_extensions import Self  # typing.Self is Python 3.11+; annotations only


@dataclass(frozen=True)
class SourceMetadata:
    """What a source knows about its device and streams (recorded into every MCAP file)."""

    backend: str
    """'orbbec', 'openni2', 'v4l2', 'replay-mcap', 'replay-folder'."""
    model: str = "unknown"
    serial: str = ""
    firmware: str = ""
    depth_intrinsics: Intrinsics | None = None
    """Intrinsics of the depth image as delivered (= colour intrinsics when ``registered``)."""
    color_intrinsics: Intrinsics | None = None
    T_color_depth: np.ndarray | None = None
    """4x4 extrinsics colour-from-depth (metres); identity when registered."""
    registered: bool = True
    """Depth is aligned to the colour image (same pixel grid, same intrinsics)."""
    depth_scale: float = 1000.0
    """Raw depth units per metre of the device's native depth (1000 = millimetres)."""
    fps: float = 30.0
    has_color: bool = True
    has_depth: bool = True
    has_imu: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def intrinsics(self) -> Intrinsics | None:
        """The intrinsics of the frames' depth image (what the engine uses)."""
        return self.depth_intrinsics or self.color_intrinsics

    def to_strings(self) -> dict[str, str]:
        """Flat string map for an MCAP metadata record."""
        import json

        out: dict[str, str] = {}
        for k, v in asdict(self).items():
            if k in ("depth_intrinsics", "color_intrinsics"):
                out[k] = json.dumps(v) if v is not None else ""
            elif k == "T_color_depth":
                out[k] = json.dumps(None if self.T_color_depth is None else np.asarray(self.T_color_depth).tolist())
            elif k == "extra":
                out[k] = json.dumps(v, default=str)
            else:
                out[k] = str(v)
        return out

    @staticmethod
    def from_strings(d: dict[str, str]) -> SourceMetadata:
        import json

        def intr(s: str | None) -> Intrinsics | None:
            if not s:
                return None
            v = json.loads(s)
            return None if v is None else Intrinsics(v["fx"], v["fy"], v["cx"], v["cy"], int(v["width"]),
                                                     int(v["height"]), tuple(v.get("dist") or ()))

        T = json.loads(d.get("T_color_depth") or "null")
        b = lambda k, dflt: d.get(k, str(dflt)) == "True"
        return SourceMetadata(
            backend=d.get("backend", "unknown"), model=d.get("model", "unknown"), serial=d.get("serial", ""),
            firmware=d.get("firmware", ""), depth_intrinsics=intr(d.get("depth_intrinsics")),
            color_intrinsics=intr(d.get("color_intrinsics")), T_color_depth=None if T is None else np.asarray(T),
            registered=b("registered", True), depth_scale=float(d.get("depth_scale", 1000.0)),
            fps=float(d.get("fps", 30.0)), has_color=b("has_color", True), has_depth=b("has_depth", True),
            has_imu=b("has_imu", False), extra=json.loads(d.get("extra") or "{}"))


def now_ns() -> int:
    """Host wall-clock time in ns (the ``host_ts_ns`` clock)."""
    return time.time_ns()


def make_frame(index: int, depth_m: np.ndarray, color: np.ndarray | None, intrinsics: Intrinsics, *,
               device_ts_ns: int | None, host_ts_ns: int | None = None, **meta: Any) -> RGBDFrame:
    """Build an :class:`RGBDFrame` with the timestamp conventions of this module."""
    host = now_ns() if host_ts_ns is None else int(host_ts_ns)
    dev = host if device_ts_ns is None else int(device_ts_ns)
    m = {"device_ts_ns": dev, "host_ts_ns": host, "seq": int(index), **meta}
    return RGBDFrame(index=int(index), timestamp=dev / 1_000_000_000, depth=depth_m, color=color,
                     intrinsics=intrinsics, meta=m)


class RGBDSource(ABC):
    """Base of every frame source. Subclasses implement ``_open``, ``_start``, ``_read``, ``_stop``."""

    #: replay sources: True once every frame was read.
    end_of_stream: bool = False
    #: a stalled source may be closed and opened again (:meth:`reopen`); replays set False.
    supports_reopen: bool = True
    #: a looped replay: the index of the last frame of its first lap once that lap ended (the ground truth
    #: fits the first lap only); None for everything else.
    first_lap_last_index: int | None = None

    def __init__(self) -> None:
        self._opened = False
        self._started = False
        self._metadata: SourceMetadata | None = None
        self._calibration: Any = None  # a profusion_live.calib.CameraInfo given by use_calibration()
        self._registrar: Any = None

    # -- public protocol ----------------------------------------------------------------------
    @property
    def metadata(self) -> SourceMetadata:
        if self._metadata is None:
            self.open()
        assert self._metadata is not None
        return self._metadata

    def open(self) -> Self:
        if not self._opened:
            self._metadata = self._open()
            self._opened = True
            if self._calibration is not None:
                self._apply_calibration()
        return self

    def use_calibration(self, info: Any) -> Self:
        """Use a profile (:class:`profusion_live.calib.CameraInfo`) instead of the device's own calibration.

        When the profile has the depth sensor and ``T_color_depth`` and the stream is not registered, depth
        is registered to colour in software (:mod:`profusion_live.capture.registration`); otherwise the
        profile's intrinsics replace the frames' (distortion is removed later, by the pipeline)."""
        self._calibration = info
        if self._opened:
            self._apply_calibration()
        return self

    def _apply_calibration(self) -> None:
        import dataclasses

        info, md = self._calibration, self._metadata
        assert md is not None
        if not md.registered and info.T_color_depth is not None and info.depth_intrinsics is not None:
            from profusion_live.capture.registration import Registrar

            self._registrar = Registrar(info.depth_intrinsics, info.intrinsics, info.T_color_depth)
            self._metadata = dataclasses.replace(
                md, depth_intrinsics=self._registrar.pinhole, color_intrinsics=info.intrinsics,
                T_color_depth=np.eye(4), registered=True,
                extra={**md.extra, "registration": "software", "T_color_depth_profile": info.T_color_depth.tolist()})
        else:
            self._registrar = None
            d = info.depth_intrinsics if (not md.registered and info.depth_intrinsics is not None) else info.intrinsics
            self._intr_override = d
            self._metadata = dataclasses.replace(md, depth_intrinsics=d,
                                                 color_intrinsics=info.intrinsics if md.registered else
                                                 md.color_intrinsics)
        if info.depth_scale is not None:
            self._metadata = dataclasses.replace(self._metadata, extra={**self._metadata.extra,
                                                                          "profile_depth_scale": info.depth_scale})

    def start(self) -> Self:
        self.open()
        if not self._started:
            self._start()
            self._started = True
        return self

    def read(self, timeout: float = 1.0) -> RGBDFrame | None:
        """The next frame, or None when none came within ``timeout`` seconds (or at end of stream)."""
        if self.end_of_stream:
            return None
        if not self._started:
            self.start()
        f = self._read(timeout)
        if f is None:
            return None
        corr = None if self._calibration is None else self._calibration.depth_correction
        if corr is not None:  # from `profusion calib depth`: true = scale * measured + offset
            import dataclasses

            d = f.depth
            f = dataclasses.replace(f, depth=np.where(d > 0, d * np.float32(corr[0]) + np.float32(corr[1]),
                                                      np.float32(0)).astype(np.float32))
        if self._registrar is not None:
            return self._registrar(f)
        intr = getattr(self, "_intr_override", None)
        if intr is not None and (intr.width, intr.height) == (f.depth.shape[1], f.depth.shape[0]):
            import dataclasses

            f = dataclasses.replace(f, intrinsics=intr)
        return f

    def stop(self) -> None:
        if self._started or self._opened:
            try:
                self._stop()
            finally:
                self._started = False
                self._opened = False

    @property
    def fps(self) -> float:
        """Frames per second the source delivers (its metadata's rate)."""
        return float(self.metadata.fps)

    def reopen(self) -> None:
        """Close the device and open it again (after a stall); the default is :meth:`stop` then :meth:`start`."""
        try:
            self.stop()
        finally:
            self.start()

    def groundtruth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(timestamps s, T_world_cam [N,4,4])`` where the source has ground truth (replays), else None."""
        return None

    @property
    def skipped(self) -> list[tuple[int, str]]:
        """``(index, reason)`` of the frames that could not be read (replays of damaged data); [] for cameras."""
        return []

    def describe(self) -> str:
        """One line naming the source in reports: backend, model and serial."""
        m = self.metadata
        return " ".join(x for x in (m.backend, m.model if m.model != "unknown" else "", m.serial) if x)

    def frames(self, timeout: float = 1.0, max_idle: float = 5.0) -> Iterator[RGBDFrame]:
        """Iterate frames until end of stream (replays) or ``max_idle`` seconds without a frame."""
        idle = 0.0
        while not self.end_of_stream:
            f = self.read(timeout)
            if f is None:
                idle += timeout
                if idle >= max_idle:
                    return
                continue
            idle = 0.0
            yield f

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- implementation hooks -----------------------------------------------------------------
    @abstractmethod
    def _open(self) -> SourceMetadata: ...

    def _start(self) -> None:
        pass

    @abstractmethod
    def _read(self, timeout: float) -> RGBDFrame | None: ...

    def _stop(self) -> None:
        pass
