"""A fake ``pyorbbecsdk`` (Orbbec SDK v2) built from the real binding's manifest (see orbbec_manifest.py).

Behaviour is modelled on what the real binding does without a device (measured with pyorbbecsdk2
2.1.2): ``OBError`` carries the SDK's message text; ``Pipeline()`` with no device raises
``RuntimeError("No device found")``; ``DeviceList.get_device_by_index`` opens the device and raises
``OBError('Invalid index value for argument "index"')`` past the end; ``AlignFilter.process`` can
return ``None``; the IMU streams come through a second pipeline as accel/gyro frames.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from orbbec_manifest import build_fake_sdk

#: Real SDK messages (strings of libOrbbecSDK 2.9.3), for error injection.
ACCESS_DENIED = "Failed to open USB device: error=LIBUSB_ERROR_ACCESS. Access denied (insufficient permissions)"
BUSY = "Resource busy! You can try again later!"
NO_PROFILE = "Invalid input, No matched video stream profile found!"


def fake_pyorbbecsdk(tmp_path: Path, *, n_devices: int = 1, color_format: str = "MJPG", open_error: str = "",
                     start_error: str = "", hw_d2c: bool = True, profile_intrinsics: bool = True,
                     cam_param_size: tuple[int, int] | None = None, align_none: tuple[int, ...] = (),
                     imu: bool = True) -> Any:
    """The fake module; ``ob._log`` records what the driver called.

    ``profile_intrinsics=False`` models firmware whose stream profiles report zero intrinsics (seen with
    HW D2C); ``cam_param_size`` is the size ``get_camera_param()`` reports its colour intrinsics for
    (default: the active colour stream; before ``start()`` it returns zeros). ``align_none`` lists the
    frame numbers for which ``AlignFilter.process`` returns None.
    """
    pkg = tmp_path / "pyorbbecsdk"
    (pkg / "config").mkdir(parents=True, exist_ok=True)
    (pkg / "config" / "OrbbecSDKConfig.xml").write_text(
        "<Config><Log><FileLogLevel>1</FileLogLevel><!-- <OutputDir>./log</OutputDir> --></Log>"
        "<Device><EnumerateNetDevice>true</EnumerateNetDevice></Device></Config>")
    log: dict[str, Any] = {"context": [], "align": [], "started": [], "stopped": 0, "enabled": [], "sync": 0,
                           "opened": [], "logger_file": [], "logger_console": [], "d2c_queries": 0,
                           "cam_param_calls": [], "imu_enabled": []}
    ob: Any = None  # the built module (closures below refer to it)

    def intr(fx, fy, cx, cy, w, h):
        i = ob.OBCameraIntrinsic()
        i.fx, i.fy, i.cx, i.cy, i.width, i.height = fx, fy, cx, cy, w, h
        return i

    class OBCameraIntrinsic:
        def __init__(self):
            self.fx = self.fy = self.cx = self.cy = 0.0
            self.width = self.height = 0

    class OBCameraDistortion:
        def __init__(self):
            self.k1 = self.k2 = self.k3 = self.k4 = self.k5 = self.k6 = self.p1 = self.p2 = 0.0
            self.model = ob.OBCameraDistortionModel.NONE

    class OBExtrinsic:
        def __init__(self):
            self.rot = np.eye(3, dtype=np.float32)
            self.transform = np.array([-32.0, 0.5, 1.0], np.float32)  # mm

    class OBCameraParam:
        def __init__(self):
            self.depth_intrinsic, self.rgb_intrinsic = ob.OBCameraIntrinsic(), ob.OBCameraIntrinsic()
            self.depth_distortion, self.rgb_distortion = ob.OBCameraDistortion(), ob.OBCameraDistortion()
            self.transform, self.is_mirrored = ob.OBExtrinsic(), False

    class StreamProfile:
        def get_format(self):
            return self._fmt

        def get_type(self):
            return self._stream

        def as_video_stream_profile(self):
            return self

        def get_extrinsic_to(self, arg0):
            return ob.OBExtrinsic()

    class VideoStreamProfile:
        def __init__(self, sensor=None, w=0, h=0, fmt=None, fps=0):
            self._sensor, self._w, self._h, self._fmt, self._fps = sensor, w, h, fmt, fps
            color = sensor == ob.OBSensorType.COLOR_SENSOR
            self._stream = ob.OBStreamType.COLOR_STREAM if color else ob.OBStreamType.DEPTH_STREAM

        def get_width(self):
            return self._w

        def get_height(self):
            return self._h

        def get_fps(self):
            return self._fps

        def get_intrinsic(self):
            if not profile_intrinsics:
                return ob.OBCameraIntrinsic()  # zeros, as some firmware reports
            if self._sensor == ob.OBSensorType.COLOR_SENSOR:
                return intr(373.9, 373.6, 317.4, 186.3, self._w, self._h)
            return intr(252.6, 252.6, 160.3, 144.2, self._w, self._h)

        def get_distortion(self):
            d = ob.OBCameraDistortion()
            d.k1, d.k2, d.k3, d.p1, d.p2 = 0.1, -0.05, 0.01, 0.001, -0.002
            return d

    class StreamProfileList:
        def __init__(self, profiles=()):
            self._profiles = list(profiles)

        def get_count(self):
            return len(self._profiles)

        def get_stream_profile_by_index(self, arg0):
            return self._profiles[arg0]

        def get_video_stream_profile(self, width=0, height=0, format=None, fps=0):  # noqa: A002 - SDK name
            for p in self._profiles:
                if width in (0, p._w) and height in (0, p._h) and format in (None, p._fmt) and fps in (0, p._fps):
                    return p
            raise ob.OBError(NO_PROFILE)

        def get_default_video_stream_profile(self):
            return self._profiles[0]

    def depth_profiles():
        s = ob.OBSensorType.DEPTH_SENSOR
        return [ob.VideoStreamProfile(s, 320, 288, ob.OBFormat.Y16, 30),
                ob.VideoStreamProfile(s, 640, 576, ob.OBFormat.Y16, 30)]

    def color_profiles():
        s = ob.OBSensorType.COLOR_SENSOR
        return [ob.VideoStreamProfile(s, 640, 360, ob.OBFormat[color_format], 30),
                ob.VideoStreamProfile(s, 1280, 720, ob.OBFormat[color_format], 30)]

    class DeviceInfo:
        def __init__(self, i=0):
            self._i = i

        def get_name(self):
            return "Femto Bolt"

        def get_serial_number(self):
            return f"CL8F{self._i:04d}"

        def get_firmware_version(self):
            return "1.0.9"

        def get_pid(self):
            return 0x066B

        def get_vid(self):
            return 0x2BC5

    class SensorList:
        def __init__(self):
            t = ob.OBSensorType
            self._types = [t.DEPTH_SENSOR, t.COLOR_SENSOR] + ([t.ACCEL_SENSOR, t.GYRO_SENSOR] if imu else [])

        def get_count(self):
            return len(self._types)

        def get_type_by_index(self, arg0):
            return self._types[arg0]

    class Device:
        def __init__(self, i=0):
            self._i = i

        def get_device_info(self):
            return ob.DeviceInfo(self._i)

        def get_sensor_list(self):
            return ob.SensorList()

    class DeviceList:
        def get_count(self):
            return n_devices

        def get_device_by_index(self, index, access_mode=None):
            if not 0 <= index < n_devices:
                raise ob.OBError('Invalid index value for argument "index"')
            if open_error:
                raise ob.OBError(open_error)
            log["opened"].append(index)
            return ob.Device(index)

        def get_device_serial_number_by_index(self, arg0):
            if not 0 <= arg0 < n_devices:
                raise ob.OBError('Invalid index value for argument "index"')
            return f"CL8F{arg0:04d}"

        def get_device_name_by_index(self, arg0):
            return "Femto Bolt"

        def get_device_pid_by_index(self, arg0):
            return 0x066B

    class Context:
        def __init__(self, arg0=""):
            log["context"].append(arg0)

        def query_devices(self):
            return ob.DeviceList()

        def enable_net_device_enumeration(self, arg0):
            log["net_enum"] = arg0

        @staticmethod
        def set_logger_to_file(arg0, arg1):
            log["logger_file"].append((arg0, arg1))

        @staticmethod
        def set_logger_to_console(arg0):
            log["logger_console"].append(arg0)

    class Frame:
        def __init__(self, w=0, h=0, data=b"", fmt=None, ts_us=0, index=0, scale=1.0, xyz=(0.0, 0.0, 0.0)):
            self._w, self._h, self._data, self._fmt = w, h, data, fmt
            self._ts, self._index, self._scale, self._xyz = ts_us, index, scale, xyz

        def get_data(self):
            return np.frombuffer(self._data, np.uint8)

        def get_format(self):
            return self._fmt

        def get_timestamp_us(self):
            return self._ts

        def get_system_timestamp_us(self):
            return 1_700_000_000_000_000 + self._ts

        def get_index(self):
            return self._index

        def as_accel_frame(self):
            return ob.AccelFrame(ts_us=self._ts, index=self._index, xyz=self._xyz)

        def as_gyro_frame(self):
            return ob.GyroFrame(ts_us=self._ts, index=self._index, xyz=self._xyz)

        def as_frame_set(self):
            return self

    class VideoFrame:
        def get_width(self):
            return self._w

        def get_height(self):
            return self._h

    class DepthFrame:
        __init__ = Frame.__init__

        def get_depth_scale(self):
            return self._scale

    class ColorFrame:
        __init__ = Frame.__init__

    class AccelFrame:
        __init__ = Frame.__init__

        def get_x(self):
            return self._xyz[0]

        def get_y(self):
            return self._xyz[1]

        def get_z(self):
            return self._xyz[2]

    gyro_impl = {k: v for k, v in AccelFrame.__dict__.items() if k in ("__init__", "get_x", "get_y", "get_z")}

    class FrameSet:
        def __init__(self, depth=None, color=None, accel=None, gyro=None, aligned=False):
            self._depth, self._color, self._accel, self._gyro, self._aligned = depth, color, accel, gyro, aligned
            self._ts, self._index = (depth._ts, depth._index) if depth is not None else (0, 0)

        def get_depth_frame(self):
            return self._depth

        def get_color_frame(self):
            return self._color

        def get_frame(self, arg0):
            return {ob.OBFrameType.ACCEL_FRAME: self._accel, ob.OBFrameType.GYRO_FRAME: self._gyro}.get(arg0)

        def as_frame_set(self):
            return self

    class Config:
        def __init__(self):
            self._imu = False

        def enable_stream(self, arg0):
            log["enabled"].append(arg0)

        def set_frame_aggregate_output_mode(self, arg0):
            log["aggregate"] = arg0

        def set_align_mode(self, arg0):
            log["align_mode"] = arg0

        def enable_accel_stream(self, full_scale_range=None, sample_rate=None):
            self._imu = True
            log["imu_enabled"].append("accel")

        def enable_gyro_stream(self, full_scale_range=None, sample_rate=None):
            self._imu = True
            log["imu_enabled"].append("gyro")

    class Pipeline:
        def __init__(self, arg0=None):
            if arg0 is None:
                raise RuntimeError("No device found")  # what the real binding raises without a device
            self._device, self._n, self._started, self._config = arg0, 0, False, None

        def get_stream_profile_list(self, arg0):
            if arg0 == ob.OBSensorType.DEPTH_SENSOR:
                return ob.StreamProfileList(depth_profiles())
            return ob.StreamProfileList(color_profiles())

        def get_d2c_depth_profile_list(self, arg0, arg1):
            log["d2c_queries"] += 1
            if not hw_d2c:
                return ob.StreamProfileList([])
            # the hardware pair for 640x360 colour is the 640x576 NFOV depth mode (not the first profile)
            return ob.StreamProfileList([p for p in depth_profiles() if p._w == 640])

        def enable_frame_sync(self):
            log["sync"] += 1

        def start(self, arg0=None):
            if start_error:
                raise ob.OBError(start_error)
            self._started, self._config = True, arg0
            log["started"].append(arg0)

        def stop(self):
            log["stopped"] += 1

        def get_camera_param(self):
            log["cam_param_calls"].append(self._started)
            p = ob.OBCameraParam()
            if not self._started:
                return p  # zeros: the active configuration is known only after start
            color = [q for q in log["enabled"] if q._sensor == ob.OBSensorType.COLOR_SENSOR][-1]
            w, h = cam_param_size or (color._w, color._h)
            s = w / 640.0
            p.rgb_intrinsic = intr(370.0 * s, 370.0 * s, 319.5 * s, 179.5 * s, w, h)
            p.depth_intrinsic = intr(250.0, 250.0, 159.5, 143.5, 320, 288)
            return p

        def wait_for_frames(self, arg0):
            self._n += 1
            if self._config is not None and self._config._imu:
                t = 1_000_000 + 5_000 * self._n
                return ob.FrameSet(accel=ob.Frame(ts_us=t, index=self._n, xyz=(0.1, -9.8, 0.2)),
                                   gyro=ob.Frame(ts_us=t + 10, index=self._n, xyz=(0.01, 0.02, 0.03)))
            if self._n == 2:
                return None  # a timeout now and then
            dp = [q for q in log["enabled"] if q._sensor == ob.OBSensorType.DEPTH_SENSOR][-1]
            dw, dh = dp._w, dp._h
            depth = (np.arange(dh * dw, dtype=np.uint16).reshape(dh, dw) % 4000 + 500).astype(np.uint16)
            depth[0, 0] = 0
            color = np.zeros((360, 640, 3), np.uint8)
            color[..., 0] = 200  # red
            if color_format == "MJPG":
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
                cdata = buf.tobytes()
            else:
                cdata = color.tobytes()
            ts = 1_000_000 + 33_333 * self._n
            if log.get("align_mode") == ob.OBAlignMode.HW_MODE:  # the device aligns: depth on the colour grid
                depth = cv2.resize(depth, (640, 360), interpolation=cv2.INTER_NEAREST)
                dw, dh = 640, 360
            return ob.FrameSet(ob.DepthFrame(dw, dh, depth.tobytes(), ob.OBFormat.Y16, ts, self._n, 1.0),
                               ob.ColorFrame(640, 360, cdata, ob.OBFormat[color_format], ts + 100, self._n))

    class AlignFilter:
        def __init__(self, align_to_stream):
            log["align"].append(align_to_stream)

        def process(self, arg0):
            if arg0._index in align_none:
                return None  # the real filter returns None e.g. for frames without a stream profile
            d = np.frombuffer(arg0._depth._data, np.uint16).reshape(arg0._depth._h, arg0._depth._w)
            up = cv2.resize(d, (640, 360), interpolation=cv2.INTER_NEAREST)
            f = arg0._depth
            return ob.FrameSet(ob.DepthFrame(640, 360, up.tobytes(), ob.OBFormat.Y16, f._ts, f._index, 1.0),
                               arg0._color, aligned=True)

    impls = {c.__name__: c for c in (
        Context, DeviceList, Device, DeviceInfo, SensorList, Pipeline, Config, StreamProfileList, StreamProfile,
        VideoStreamProfile, Frame, VideoFrame, DepthFrame, ColorFrame, FrameSet, AccelFrame, AlignFilter,
        OBCameraParam, OBCameraIntrinsic, OBCameraDistortion, OBExtrinsic)}
    impls["GyroFrame"] = type("GyroFrame", (), gyro_impl)
    ob = build_fake_sdk(impls)
    ob.__file__ = str(pkg / "__init__.py")
    ob._log = log
    return ob
