"""Calibration: camera_info profiles, boards, intrinsic / extrinsic / depth calibration on synthetic views."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from profusion_live.calib import CameraInfo, list_profiles, profile_path, read_camera_info, write_camera_info
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

REPO = Path(__file__).resolve().parents[1]


def _fs_matrix(fs: cv2.FileStorage, key: str) -> np.ndarray:
    n = fs.getNode(key)
    assert not n.empty(), key
    d = n.getNode("data")
    return np.array([d.at(i).real() for i in range(d.size())]).reshape(int(n.getNode("rows").real()),
                                                                         int(n.getNode("cols").real()))


def _check_opencv_reads(path: Path, info: CameraInfo) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("camera_name").string() == info.camera_name
        assert int(fs.getNode("image_width").real()) == info.intrinsics.width
        assert int(fs.getNode("image_height").real()) == info.intrinsics.height
        np.testing.assert_allclose(_fs_matrix(fs, "camera_matrix"), info.intrinsics.K)
        P = _fs_matrix(fs, "projection_matrix")
        np.testing.assert_allclose(P[:, :3], info.intrinsics.K)
        np.testing.assert_allclose(_fs_matrix(fs, "rectification_matrix"), np.eye(3))
        D = _fs_matrix(fs, "distortion_coefficients").ravel()
        np.testing.assert_allclose(D[: len(info.intrinsics.dist)], info.intrinsics.dist)
        assert fs.getNode("distortion_model").string() in ("plumb_bob", "rational_polynomial")
        if info.depth_scale is not None:
            assert fs.getNode("depth_scale").real() == pytest.approx(info.depth_scale)
        if info.T_color_depth is not None:
            np.testing.assert_allclose(_fs_matrix(fs, "T_color_depth"), info.T_color_depth)
    finally:
        fs.release()


@pytest.mark.parametrize("name", sorted(p.stem for p in (REPO / "calib").glob("*.yaml")))
def test_every_shipped_profile_loads_in_opencv_and_round_trips(name, tmp_path):
    path = REPO / "calib" / f"{name}.yaml"
    info = read_camera_info(path)
    assert info.camera_name == name  # also '7scenes', which OpenCV refused unquoted
    _check_opencv_reads(path, info)
    again = read_camera_info(write_camera_info(tmp_path / "x.yaml", info, note="round trip"))
    assert again.intrinsics == info.intrinsics and again.depth_scale == info.depth_scale
    assert again.camera_name == info.camera_name and again.extra == info.extra
    assert name in list_profiles() and profile_path(name) == path


def test_full_profile_round_trip_with_depth_sensor(tmp_path):
    T = np.eye(4)
    c, s = np.cos(0.1), np.sin(0.1)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [-0.025, 0.001, 0.002]
    info = CameraInfo(Intrinsics(600.5, 601.25, 322.0, 241.0, 640, 480, (0.1, -0.2, 0.001, -0.002, 0.05)),
                      camera_name='12 "odd" name', depth_scale=1000.0,
                      depth_intrinsics=Intrinsics(570.0, 570.0, 319.5, 239.5, 640, 480,
                                                  (0.01, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0)),
                      T_color_depth=T, depth_correction=(1.01, -0.004), extra={"rms_px": 0.123})
    p = write_camera_info(tmp_path / "cam.yaml", info)
    back = read_camera_info(p)
    assert back.intrinsics == info.intrinsics and back.depth_intrinsics == info.depth_intrinsics
    np.testing.assert_allclose(back.T_color_depth, T)
    assert back.depth_correction == (1.01, -0.004) and back.camera_name == info.camera_name
    assert back.extra["rms_px"] == 0.123 and not back.registered
    _check_opencv_reads(p, info)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.getNode("depth_distortion_model").string() == "rational_polynomial"
    fs.release()


def test_profile_with_broken_extrinsics_is_a_calibration_error(tmp_path):
    p = write_camera_info(tmp_path / "cam.yaml", CameraInfo(Intrinsics(500, 500, 320, 240, 640, 480),
                                                           T_color_depth=np.eye(4)))
    p.write_text(p.read_text().replace("data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, "
                                       "0.0, 0.0, 1.0]", "data: [2.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, "
                                       "0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]"))
    with pytest.raises(CalibrationError, match="rigid"):
        read_camera_info(p)
