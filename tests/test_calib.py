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


# -- board -------------------------------------------------------------------------------------------

def test_board_command_writes_true_size_pdf_png_and_yaml(tmp_path):
    from profusion_live.calib.board import DEFAULT_BOARD, load_board
    from profusion_live.calib.detect import detect_board
    from profusion_live.cli.main import main

    assert main(["calib", "board", "--out", str(tmp_path), "--dpi", "150"]) == 0
    spec = load_board(tmp_path / "board.yaml")
    assert spec == DEFAULT_BOARD and spec.dictionary == "DICT_5X5_100"
    page = cv2.imread(str(tmp_path / "board.png"), cv2.IMREAD_GRAYSCALE)
    assert page.shape == (round(297 / 25.4 * 150), round(210 / 25.4 * 150))
    pdf = (tmp_path / "board.pdf").read_bytes()
    import re
    box = [float(x) for x in re.search(rb"MediaBox \[\s*([\d.\s]+)\]", pdf).group(1).split()]
    assert box[2] == pytest.approx(210 / 25.4 * 72, abs=0.5) and box[3] == pytest.approx(297 / 25.4 * 72, abs=0.5)
    d = detect_board(page, spec)  # every inner corner found on the page itself, a square = 25 mm
    assert d is not None and len(d) == 6 * 9
    px_per_mm = 150 / 25.4
    steps = np.linalg.norm(np.diff(d.image_points[:6], axis=0), axis=1)
    np.testing.assert_allclose(steps / px_per_mm, 25.0, atol=0.3)


def test_board_that_does_not_fit_the_paper_is_refused(tmp_path):
    from profusion_live.cli.main import main

    assert main(["calib", "board", "--out", str(tmp_path), "--square-mm", "40"]) == 1


# -- intrinsics on synthetic views --------------------------------------------------------------------

TRUE_K = Intrinsics(520.0, 515.0, 322.0, 236.0, 640, 480, (-0.15, 0.08, 0.001, -0.0005, 0.0))


@pytest.fixture(scope="module")
def board_views(tmp_path_factory):
    """18 distinct views of the default board by a camera with known K and distortion, plus 2 near-duplicates
    (same pose, other noise) and one motion-blurred copy, written as PNGs."""
    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.synthetic import board_poses, render_board_view

    d = tmp_path_factory.mktemp("views")
    poses = board_poses(DEFAULT_BOARD, TRUE_K, 18, seed=3, distance=(0.3, 0.55))
    for i, T in enumerate(poses):
        cv2.imwrite(str(d / f"v{i:02d}.png"), render_board_view(DEFAULT_BOARD, TRUE_K, T, seed=i))
    for j in (0, 1):
        cv2.imwrite(str(d / f"v{j:02d}_again.png"), render_board_view(DEFAULT_BOARD, TRUE_K, poses[j], seed=100 + j))
    img = cv2.imread(str(d / "v02.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(d / "v02_blur.png"), cv2.blur(img, (4, 1)))
    return d, poses


def test_intrinsics_recovered_from_synthetic_views(board_views, tmp_path):
    from profusion_live.calib import read_camera_info
    from profusion_live.cli.main import main

    folder, _ = board_views
    assert main(["calib", "intrinsics", str(folder), "--out", str(tmp_path / "cal")]) == 0
    info = read_camera_info(tmp_path / "cal" / "camera_info.yaml")
    k = info.intrinsics
    for got, want in zip(k.as_tuple(), TRUE_K.as_tuple()):
        assert abs(got - want) / want < 0.005, (k, TRUE_K)
    assert abs(k.dist[0] - TRUE_K.dist[0]) < 0.01 and (k.width, k.height) == (640, 480)
    import json
    rep = json.loads((tmp_path / "cal" / "report.json").read_text())
    assert rep["rms_px"] < 0.3 and info.extra["reprojection_rms_px"] < 0.3
    assert rep["views_used"] == 18 and len(rep["per_view_rms_px"]) == 18
    for j in (0, 1):  # of a view and its twin, one is kept
        why = [rep["not_used"].get(n, "") for n in (f"v{j:02d}.png", f"v{j:02d}_again.png")]
        assert sorted("near-duplicate" in w for w in why) == [False, True], why
    assert "blurred" in rep["not_used"]["v02_blur.png"]
    heat = cv2.imread(str(tmp_path / "cal" / "coverage.png"))
    prev = cv2.imread(str(tmp_path / "cal" / "undistortion.png"))
    assert heat.shape == (480, 640, 3) and prev.shape == (480, 1280, 3)


def test_checkerboard_option(tmp_path):
    from profusion_live.calib.board import BoardSpec
    from profusion_live.calib.intrinsics import calibrate_from_images
    from profusion_live.calib.synthetic import board_poses, render_board_view

    spec = BoardSpec(kind="checkerboard", squares_x=8, squares_y=6, square_mm=30.0)
    poses = board_poses(spec, TRUE_K, 12, seed=5, distance=(0.35, 0.6), max_tilt_deg=35)
    imgs = [(f"c{i}", render_board_view(spec, TRUE_K, T, seed=i)) for i, T in enumerate(poses)]
    res, _ = calibrate_from_images(imgs, spec)
    assert len(res.views) >= 10 and res.rms < 0.3
    for got, want in zip(res.intrinsics.as_tuple(), TRUE_K.as_tuple()):
        assert abs(got - want) / want < 0.01


def test_intrinsics_errors_are_clear(board_views, tmp_path):
    from profusion_live.cli.main import main

    folder, _ = board_views
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"b{i}.png"), np.full((480, 640), 128, np.uint8))
    with pytest.raises(CalibrationError, match="board not found in any of the 3 images"):
        _run_intrinsics(blank)
    few = tmp_path / "few"
    few.mkdir()
    for name in ("v00.png", "v01.png", "v03.png"):
        (few / name).write_bytes((folder / name).read_bytes())
    with pytest.raises(CalibrationError, match="too few detections: the board was found in 3 of 3 images"):
        _run_intrinsics(few)
    cv2.imwrite(str(few / "v99.png"), np.zeros((240, 320), np.uint8))
    with pytest.raises(CalibrationError, match="inconsistent image sizes"):
        _run_intrinsics(few)
    assert main(["calib", "intrinsics", str(blank), "--out", str(tmp_path / "o")]) == 1


def _run_intrinsics(folder: Path):
    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.intrinsics import calibrate_from_images, iter_images

    return calibrate_from_images(iter_images(folder), DEFAULT_BOARD)


# -- distortion applied on input -----------------------------------------------------------------------

def test_undistorted_input_matches_the_pinhole_render():
    import dataclasses

    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.synthetic import look_at_board, render_board_depth, render_board_view
    from profusion_live.calib.undistort import get_undistorter, undistort_frame
    from profusion_live.frame import RGBDFrame

    pin = dataclasses.replace(TRUE_K, dist=())
    T = look_at_board(DEFAULT_BOARD, 0.45, 20.0, -15.0, 10.0)
    distorted = render_board_view(DEFAULT_BOARD, TRUE_K, T, noise=0.0)
    ideal = render_board_view(DEFAULT_BOARD, pin, T, noise=0.0)
    # depth seen through the same lens: the pinhole depth resampled at the distorted pixels' ideal positions
    ext = (-0.02, -0.02, 0.195, 0.27)
    depth_ideal = render_board_depth(pin, T, ext)
    u = get_undistorter(TRUE_K)
    inv_x, inv_y = _distort_maps(TRUE_K)
    depth_distorted = cv2.remap(depth_ideal, inv_x, inv_y, cv2.INTER_NEAREST)
    rgb = np.repeat(distorted[..., None], 3, axis=2)
    f = undistort_frame(RGBDFrame(0, 0.0, depth_distorted, rgb, TRUE_K))
    assert f.intrinsics == pin and f.meta["undistorted"] and get_undistorter(TRUE_K) is u  # tables cached
    # compare on the board (the background texture is drawn in image space, not on a surface)
    inner = cv2.erode((depth_ideal > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    diff = np.abs(f.color[..., 0].astype(np.float32) - ideal.astype(np.float32))[inner]
    raw = np.abs(distorted.astype(np.float32) - ideal.astype(np.float32))[inner]
    assert diff.mean() < 0.4 * raw.mean()
    # the corners of the undistorted image sit where the pinhole camera projects them
    from profusion_live.calib.detect import detect_board

    for img, limit in ((f.color, 0.1), (distorted, None)):
        d = detect_board(img, DEFAULT_BOARD)
        p = d.object_points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uv = np.stack([pin.fx * p[:, 0] / p[:, 2] + pin.cx, pin.fy * p[:, 1] / p[:, 2] + pin.cy], 1)
        err = np.linalg.norm(uv - d.image_points, axis=1).mean()
        assert err < limit if limit else err > 0.3, err
    both = inner & (depth_ideal > 0) & (f.depth > 0)
    assert np.percentile(np.abs(f.depth - depth_ideal)[both], 95) < 0.002
    # a pinhole frame passes through untouched
    g = RGBDFrame(0, 0.0, depth_ideal, None, pin)
    assert undistort_frame(g) is g


def _distort_maps(intr):
    """Maps from distorted pixels to their pinhole positions (to make a distorted image by remap)."""
    from profusion_live.calib.synthetic import _rays

    x, y = _rays(intr, 1)
    return (x * intr.fx + intr.cx).astype(np.float32), (y * intr.fy + intr.cy).astype(np.float32)


# -- software depth -> colour registration ----------------------------------------------------------------

def _rect(p0, e1, e2):
    return np.asarray(p0, float), np.asarray(e1, float), np.asarray(e2, float)


#: A room seen by the depth camera (its frame = world, metres): back wall, floor, a slanted panel and a box
#: face in front of the wall (occlusions in the colour camera's view).
SCENE = [
    _rect([-2.0, -1.5, 3.0], [4.0, 0, 0], [0, 3.0, 0]),                      # back wall
    _rect([-2.0, 0.8, 0.3], [4.0, 0, 0], [0, 0.15, 2.7]),                    # floor, tilted
    _rect([-0.9, -0.6, 1.4], [0.6, 0, 0.6], [0, 0.9, 0]),                    # slanted panel (45 deg)
    _rect([0.25, -0.35, 1.1], [0.45, 0, 0], [0, 0.5, 0]),                    # box face
]


def _raycast(intr, T_world_cam):
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(float)
    dirs = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    best = np.full(u.shape, np.inf)
    for p0, e1, e2 in SCENE:
        n = np.cross(e1, e2)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((p0 - o) @ n) / (dirs @ n)
        hit = o + dirs * s[..., None]
        a = (hit - p0) @ e1 / (e1 @ e1)
        b = (hit - p0) @ e2 / (e2 @ e2)
        ok = (s > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        best = np.where(ok & (s < best), s, best)
    return np.where(np.isfinite(best), best, 0.0).astype(np.float32)


def _pair():
    depth_intr = Intrinsics(570.0, 570.0, 319.5, 239.5, 640, 480)
    color_intr = Intrinsics(905.0, 903.0, 641.0, 362.0, 1280, 720)
    T = np.eye(4)
    a = np.radians(1.5)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [-0.032, 0.002, 0.001]            # colour camera 3.2 cm to the right of the depth camera
    depth = _raycast(depth_intr, np.eye(4))
    gt = _raycast(color_intr, np.linalg.inv(T))  # the ground-truth registered depth
    # colour pixels whose surface point the depth camera sees (the rest cannot be registered)
    v, u = np.mgrid[0:720, 0:1280].astype(float)
    P = np.stack([(u - color_intr.cx) / color_intr.fx * gt, (v - color_intr.cy) / color_intr.fy * gt, gt], -1)
    Pd = (P - T[:3, 3]) @ T[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        ud = np.rint(depth_intr.fx * Pd[..., 0] / Pd[..., 2] + depth_intr.cx).astype(int)
        vd = np.rint(depth_intr.fy * Pd[..., 1] / Pd[..., 2] + depth_intr.cy).astype(int)
    inside = (gt > 0) & (ud >= 0) & (ud < 640) & (vd >= 0) & (vd < 480)
    seen = np.zeros_like(inside)
    seen[inside] = np.abs(depth[vd[inside], ud[inside]] - Pd[..., 2][inside]) < 0.01
    return depth, depth_intr, T, color_intr, gt, seen


def test_registration_matches_ground_truth_registered_depth():
    from profusion_live.ops import has_kernel
    from profusion_live.ops.register import register_depth

    depth, di, T, ci, gt, seen = _pair()
    for use_kernel in ([False, True] if has_kernel("register_depth") else [False]):
        reg = register_depth(depth, di, T, ci, use_kernel=use_kernel)
        err = np.abs(reg - gt)[seen]
        assert (err < 0.001).mean() >= 0.98, (use_kernel, (err < 0.001).mean())
        # occluded (disoccluded) colour pixels are left empty, not bridged by a wrong surface
        hidden = (gt > 0) & ~seen
        assert hidden.sum() > 1000 and ((reg[hidden] > 0) & (np.abs(reg[hidden] - gt[hidden]) > 0.05)).mean() < 0.05
        # naive nearest-pixel forward projection leaves holes when the colour image is larger
        assert (reg[seen] > 0).mean() > 0.99


@pytest.mark.usefixtures("kernels")
def test_registration_kernel_matches_reference():
    from profusion_live.ops import has_kernel
    from profusion_live.ops.register import register_depth

    assert has_kernel("register_depth"), "profusion_live._C is stale: rebuild it (setup.py build_ext --inplace)"
    depth, di, T, ci, _gt, _seen = _pair()
    depth = depth.copy()
    depth[::7, ::5] = 0.0       # holes and isolated samples exercise the splat path
    depth[200:203, 300:303] = 0.9
    a = register_depth(depth, di, T, ci, use_kernel=False)
    b = register_depth(depth, di, T, ci, use_kernel=True)
    same = np.isclose(a, b, rtol=1e-5, atol=1e-6)
    assert same.mean() > 0.999, same.mean()
    assert ((a > 0) == (b > 0)).mean() > 0.999


def test_capture_source_registers_unaligned_stream_with_a_profile(tmp_path, monkeypatch):
    """A camera opened with a profile that has T_color_depth streams raw (align none) and is registered by us."""
    import sys

    from fake_orbbec import fake_pyorbbecsdk as _fake_pyorbbecsdk  # the fake SDK at the binding boundary

    from profusion_live.capture.backends import open_source
    from profusion_live.ops.register import register_depth

    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(tmp_path / "cache"))
    ob = _fake_pyorbbecsdk(tmp_path / "site")
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", ob)
    color = Intrinsics(373.9, 373.6, 317.4, 186.3, 640, 360, (0.05, -0.02, 0.0, 0.0, 0.0))
    depth_i = Intrinsics(252.6, 252.5, 160.2, 144.1, 320, 288)
    T = np.eye(4)
    T[:3, 3] = [-0.032, 0.0, 0.002]
    prof = write_camera_info(tmp_path / "cam.yaml", CameraInfo(color, camera_name="bolt", depth_intrinsics=depth_i,
                                                               T_color_depth=T))
    with open_source("orbbec", calibration=str(prof)) as src:
        m = src.metadata
        f = next(x for x in (src.read(0.1) for _ in range(4)) if x is not None)
    with open_source("orbbec", align="none") as raw_src:
        raw = next(x for x in (raw_src.read(0.1) for _ in range(4)) if x is not None)
    assert ob._log["align"] == []  # no SDK alignment: raw streams
    assert m.registered and m.extra["registration"] == "software" and m.intrinsics == Intrinsics(
        373.9, 373.6, 317.4, 186.3, 640, 360)
    assert f.depth.shape == (360, 640) and f.color.shape == (360, 640, 3) and f.intrinsics.dist == ()
    assert "color_raw" not in f.meta and raw.meta["color_raw"].shape == (360, 640, 3)
    want = register_depth(raw.depth, depth_i, T, m.intrinsics)
    np.testing.assert_allclose(f.depth, want)
    assert (f.depth > 0).mean() > 0.2


# -- depth-to-colour extrinsics -------------------------------------------------------------------------

def test_stereo_extrinsics_recovered_from_synthetic_pairs(tmp_path):
    from profusion_live.calib import read_camera_info
    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.extrinsics import rotation_angle_deg
    from profusion_live.calib.synthetic import board_poses, render_board_view
    from profusion_live.cli.main import main

    ir_k = Intrinsics(575.0, 574.0, 318.0, 243.0, 640, 480, (-0.05, 0.02, 0.0, 0.0, 0.0))
    T = np.eye(4)
    a, b = np.radians(0.8), np.radians(-0.5)
    T[:3, :3] = (np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
                 @ np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]]))
    T[:3, 3] = [-0.0252, 0.0011, 0.0023]
    (tmp_path / "ir").mkdir()
    (tmp_path / "color").mkdir()
    poses = board_poses(DEFAULT_BOARD, TRUE_K, 14, seed=11, distance=(0.35, 0.6), max_tilt_deg=35)
    for i, Tc in enumerate(poses):
        cv2.imwrite(str(tmp_path / "color" / f"{i:02d}.png"), render_board_view(DEFAULT_BOARD, TRUE_K, Tc, seed=i))
        Ti = np.linalg.inv(T) @ Tc
        cv2.imwrite(str(tmp_path / "ir" / f"{i:02d}.png"),
                    render_board_view(DEFAULT_BOARD, ir_k, Ti, seed=50 + i, background=40, brightness=0.7))
    out = tmp_path / "cam.yaml"
    assert main(["calib", "extrinsics", "--ir", str(tmp_path / "ir"), "--color", str(tmp_path / "color"),
                 "--out", str(out), "--camera-name", "rig"]) == 0
    info = read_camera_info(out)
    est = info.T_color_depth
    assert np.linalg.norm(est[:3, 3] - T[:3, 3]) < 0.002
    assert rotation_angle_deg(est[:3, :3].T @ T[:3, :3]) < 0.2
    assert info.camera_name == "rig" and not info.registered
    assert abs(info.depth_intrinsics.fx - 575.0) / 575.0 < 0.005 and abs(info.intrinsics.fx - 520.0) / 520 < 0.005


# -- depth scale / offset ------------------------------------------------------------------------------

def test_depth_scale_and_offset_recovered_against_the_board_plane(tmp_path):
    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.depth import calibrate_depth
    from profusion_live.calib.synthetic import look_at_board, render_board_depth, render_board_view
    from profusion_live.cli.main import main

    scale, offset = 1.015, -0.008   # true = scale * measured + offset
    rng = np.random.default_rng(0)
    frames = []
    ext = (-0.025, -0.025, 0.2, 0.275)  # the page around the squares
    for i, (d, tx, ty) in enumerate([(0.35, 10, -5), (0.45, -15, 10), (0.55, 5, 20), (0.65, -10, -10), (0.75, 0, 15)]):
        T = look_at_board(DEFAULT_BOARD, d, tx, ty, 5.0 * i)
        color = np.repeat(render_board_view(DEFAULT_BOARD, TRUE_K, T, seed=i)[..., None], 3, axis=2)
        z = render_board_depth(TRUE_K, T, ext).astype(np.float64)
        meas = np.where(z > 0, (z - offset) / scale + rng.normal(0, 0.0015, z.shape), 0.0).astype(np.float32)
        frames.append((f"f{i}", color, meas))
    res = calibrate_depth(frames, DEFAULT_BOARD, TRUE_K)
    assert res.n_views == 5
    assert abs(res.scale - scale) < 0.003 and abs(res.offset - offset) < 0.002
    assert res.residual_after_mm < 2.0 < res.residual_before_mm
    # the CLI stores the correction in the profile, and the profile round-trips
    from profusion_live.calib import CameraInfo, read_camera_info

    seq = tmp_path / "seq"
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i, (_, c, dm) in enumerate(frames):
        cv2.imwrite(str(seq / "color" / f"{i:06d}.png"), c)
        cv2.imwrite(str(seq / "depth" / f"{i:06d}.png"), np.round(dm * 1000).astype(np.uint16))
    prof = write_camera_info(tmp_path / "cam.yaml", CameraInfo(TRUE_K, camera_name="cam", depth_scale=1000.0))
    assert main(["calib", "depth", str(seq), "--intrinsics", str(prof), "--out", str(prof)]) == 0
    a, b = read_camera_info(prof).depth_correction
    assert abs(a - scale) < 0.005 and abs(b - offset) < 0.003


# -- formats and factory calibration -------------------------------------------------------------------

def test_formats_round_trip_both_directions(tmp_path):
    import json

    from profusion_live.calib import formats
    from profusion_live.cli.main import main

    pin = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    info = CameraInfo(TRUE_K, camera_name="cam")
    for name in ("cameras.txt", "transforms.json"):
        p = formats.write_any(tmp_path / name, info)
        back = formats.read_any(p).intrinsics
        np.testing.assert_allclose(back.as_tuple(), TRUE_K.as_tuple(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(back.dist[:4], TRUE_K.dist[:4], atol=1e-12)
    # COLMAP / nerfstudio put the image origin at the pixel corner
    assert (tmp_path / "cameras.txt").read_text().splitlines()[-1].split()[:8] == [
        "1", "OPENCV", "640", "480", "520.0", "515.0", "322.5", "236.5"]
    ns = json.loads((tmp_path / "transforms.json").read_text())
    assert ns["camera_model"] == "OPENCV" and ns["cx"] == 322.5 and ns["k1"] == -0.15
    # an existing transforms.json keeps its frames
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 1.0, "frames": [{"file_path": "a.png"}]}))
    formats.write_any(tmp_path / "transforms.json", CameraInfo(pin))
    ns = json.loads((tmp_path / "transforms.json").read_text())
    assert ns["frames"] == [{"file_path": "a.png"}] and ns["fl_x"] == 517.3
    # Open3D: K column-major, read by Open3D itself; distortion is not dropped silently
    with pytest.raises(CalibrationError, match="distortion"):
        formats.write_any(tmp_path / "o3d.json", info)
    p = formats.write_any(tmp_path / "o3d.json", CameraInfo(pin))
    from profusion_live.util import import_open3d

    o3d = import_open3d()
    oi = o3d.io.read_pinhole_camera_intrinsic(str(p))
    assert (oi.width, oi.height) == (640, 480)
    np.testing.assert_allclose(oi.intrinsic_matrix, pin.K)
    o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "from_o3d.json"), oi)
    assert formats.read_any(tmp_path / "from_o3d.json").intrinsics == pin
    # the CLI converts in both directions
    assert main(["calib", "export", str(p), "--out", str(tmp_path / "prof.yaml")]) == 0
    assert read_camera_info(tmp_path / "prof.yaml").intrinsics == pin
    assert main(["calib", "export", "tum_fr1", "--out", str(tmp_path / "c2" / "cameras.txt")]) == 0
    fr1 = formats.read_any(tmp_path / "c2" / "cameras.txt").intrinsics
    np.testing.assert_allclose(fr1.as_tuple(), (517.3, 516.5, 318.6, 255.3))
    assert fr1.dist == pytest.approx((0.2624, -0.9531, -0.0054, 0.0026, 1.1633, 0, 0, 0))  # FULL_OPENCV keeps k3
    assert main(["calib", "export", "tum_fr1", "--out", str(tmp_path / "x.json")]) == 1  # distortion: refused
    assert main(["calib", "export", "tum_fr1", "--out", str(tmp_path / "x.json"), "--drop-distortion"]) == 0


def test_factory_calibration_export_from_the_sdk(tmp_path, monkeypatch):
    import sys

    from fake_orbbec import fake_pyorbbecsdk as _fake_pyorbbecsdk

    from profusion_live.cli.main import main

    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setitem(sys.modules, "pyorbbecsdk", _fake_pyorbbecsdk(tmp_path / "site"))
    out = tmp_path / "bolt.yaml"
    assert main(["calib", "export", "--camera", "orbbec", "--out", str(out)]) == 0
    info = read_camera_info(out)
    assert info.camera_name == "Femto Bolt CL8F0000" and not info.registered
    assert (info.intrinsics.fx, info.intrinsics.width) == (373.9, 640)
    assert info.intrinsics.dist == (0.1, -0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0)
    assert (info.depth_intrinsics.fx, info.depth_intrinsics.width) == (252.6, 320)
    assert info.T_color_depth[0, 3] == pytest.approx(-0.032) and info.depth_scale == 1000.0
    _check_opencv_reads(out, info)


# -- a calibrated profile reconstructs as well as the exact intrinsics -------------------------------------

@pytest.mark.slow
def test_profile_from_calib_intrinsics_reconstructs_the_demo_like_the_exact_intrinsics(tmp_path):
    """Board views rendered by the demo's camera -> `calib intrinsics` -> `profusion demo --intrinsics`.

    RO's early stop makes the ATE of 15 fast frames jump by +-0.15 cm under any 0.1 % change of K (the exact
    intrinsics themselves land at one end of that spread), so both runs use the full 30 iterations, where
    the ATE moves by < 0.02 cm under such changes."""
    import json

    from profusion_live.calib.board import DEFAULT_BOARD
    from profusion_live.calib.synthetic import board_poses, render_board_view
    from profusion_live.cli.main import main
    from profusion_live.synth import default_intrinsics

    K = default_intrinsics(320, 240)
    views = tmp_path / "views"
    views.mkdir()
    for i, T in enumerate(board_poses(DEFAULT_BOARD, K, 16, seed=7, distance=(0.2, 0.35), max_tilt_deg=35)):
        cv2.imwrite(str(views / f"v{i:02d}.png"), render_board_view(DEFAULT_BOARD, K, T, seed=i))
    assert main(["calib", "intrinsics", str(views), "--out", str(tmp_path / "cal")]) == 0
    prof = tmp_path / "cal" / "camera_info.yaml"
    cal = read_camera_info(prof).intrinsics
    assert cal != K and cal.dist  # a real estimate, distortion included (undistorted on input)
    ate = {}
    for name, extra in (("exact", []), ("calibrated", ["--intrinsics", str(prof)])):
        out = tmp_path / name
        assert main(["demo", "--out", str(out), "--frames", "15", "--width", "320", "--height", "240", "-q",
                     "--no-early-stop", "--iterations", "30", *extra]) == 0
        rep = json.loads((out / "report.json").read_text())
        assert rep["tracked"] >= 14
        ate[name] = rep["ate"]["rmse_cm"]
    assert abs(ate["calibrated"] - ate["exact"]) < 0.1, ate


def test_intrinsics_from_a_dataset_folder_and_a_replayed_camera(board_views, tmp_path):
    from profusion_live.cli.main import main

    folder, _ = board_views
    seq = tmp_path / "seq"  # a FastCaMo-layout folder (color/, depth/) of the board views
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i, f in enumerate(sorted(folder.glob("v??.png"))[:10]):
        img = cv2.imread(str(f))
        cv2.imwrite(str(seq / "color" / f"{i:06d}.png"), img)
        cv2.imwrite(str(seq / "depth" / f"{i:06d}.png"), np.full(img.shape[:2], 1000, np.uint16))
    for args in ([str(seq)], ["--camera", f"replay:{seq}", "--views", "8"]):
        out = tmp_path / ("live" if "--camera" in args else "folder")
        assert main(["calib", "intrinsics", *args, "--out", str(out), "--camera-name", "cam"]) == 0
        k = read_camera_info(out / "camera_info.yaml").intrinsics
        assert abs(k.fx - TRUE_K.fx) / TRUE_K.fx < 0.01 and (k.width, k.height) == (640, 480)
