"""Camera calibration: profiles (ROS ``camera_info`` YAML), boards, intrinsic / extrinsic / depth
calibration, undistortion on input and conversion to the formats other tools use.

The profile functions (``load_profile``, ``save_profile``, ``read_camera_info`` ...) live in
:mod:`profusion_live.calib.profiles` and are re-exported here; the heavier parts (OpenCV board
detection and calibration) are imported from their modules on use:

* :mod:`~profusion_live.calib.board` - ChArUco / checkerboard descriptions, printable PNG + PDF;
* :mod:`~profusion_live.calib.detect` - corner detection in images;
* :mod:`~profusion_live.calib.intrinsics` - frame selection and ``cv2.calibrateCamera``, reports;
* :mod:`~profusion_live.calib.extrinsics` - depth(IR)-to-colour stereo calibration;
* :mod:`~profusion_live.calib.depth` - depth scale / offset against the board plane;
* :mod:`~profusion_live.calib.undistort` - cached remap tables, pinhole frames for the engine;
* :mod:`~profusion_live.calib.formats` - Open3D / COLMAP / nerfstudio intrinsics, factory parameters;
* :mod:`~profusion_live.calib.synthetic` - board views rendered with known intrinsics (tests, docs).
"""
from __future__ import annotations

from profusion_live.calib.profiles import (
    CALIB_DIR_ENV,
    CameraInfo,
    calib_dirs,
    check_size,
    distortion_model_for,
    find_folder_calibration,
    list_profiles,
    load_profile,
    parse_camera_info,
    parse_profile,
    profile_path,
    read_calibration_txt,
    read_camera_info,
    read_matrix_txt,
    save_profile,
    write_camera_info,
)

__all__ = [
    "CALIB_DIR_ENV", "CameraInfo", "calib_dirs", "check_size", "distortion_model_for", "find_folder_calibration",
    "list_profiles", "load_profile", "parse_camera_info", "parse_profile", "profile_path", "read_calibration_txt",
    "read_camera_info", "read_matrix_txt", "save_profile", "write_camera_info",
]
