"""``profusion calib ...``: boards, intrinsic / extrinsic / depth calibration, format conversion.

    profusion calib board --out board/                      # board.png, board.pdf (true size A4), board.yaml
    profusion calib intrinsics IMAGES_OR_RECORDING --out cal/ [--board board/board.yaml]
    profusion calib intrinsics --camera orbbec --out cal/   # live: show the board, Ctrl-C to finish
    profusion calib extrinsics --ir IR_DIR --color COLOR_DIR --out cal/camera_info.yaml
    profusion calib depth RECORDING --intrinsics cal/camera_info.yaml --out cal/camera_info.yaml
    profusion calib export --camera orbbec --out calib/my_bolt.yaml   # factory calibration -> profile
    profusion calib export calib/tum_fr1.yaml --out intr.json        # -> Open3D / COLMAP / nerfstudio
"""
from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.errors import CalibrationError

log = logging.getLogger(__name__)


def _board(a: argparse.Namespace):
    from profusion_live.calib.board import DEFAULT_BOARD, BoardSpec, load_board

    if getattr(a, "board", None):
        spec = load_board(a.board)
    else:
        spec = DEFAULT_BOARD
    kw: dict[str, Any] = {}
    if getattr(a, "checkerboard", False):
        kw["kind"] = "checkerboard"
    for k in ("squares_x", "squares_y", "square_mm", "marker_mm", "dictionary"):
        v = getattr(a, k, None)
        if v is not None:
            kw[k] = v
    if kw:
        from dataclasses import asdict

        spec = BoardSpec(**{**asdict(spec), **kw})
    return spec


def _add_board_args(p: argparse.ArgumentParser, with_file: bool = True) -> None:
    g = p.add_argument_group("board (default: ChArUco 7x10 squares of 25 mm, 18 mm DICT_5X5_100 markers)")
    if with_file:
        g.add_argument("--board", help="board description YAML written by `profusion calib board`")
    g.add_argument("--checkerboard", action="store_true", help="a plain checkerboard instead of ChArUco")
    g.add_argument("--squares-x", type=int, help="squares along the board's width")
    g.add_argument("--squares-y", type=int, help="squares along the board's height")
    g.add_argument("--square-mm", type=float, help="square side in mm, as printed (measure it)")
    g.add_argument("--marker-mm", type=float, help="ArUco marker side in mm (ChArUco)")
    g.add_argument("--dictionary", help="ArUco dictionary, e.g. DICT_5X5_100 (ChArUco)")


def cmd_board(a: argparse.Namespace) -> int:
    from profusion_live.calib.board import write_board

    spec = _board(a)
    paths = write_board(a.out, spec, paper=a.paper, dpi=a.dpi)
    print(f"{spec.describe()} on {a.paper}: {paths['png']} {paths['pdf']} {paths['yaml']}\n"
          f"print the PDF at 100 % (\"actual size\"), measure a square and pass --square-mm if it differs; "
          f"use --board {paths['yaml']} when calibrating")
    return 0


def _live_images(a: argparse.Namespace, board: Any) -> Iterator[tuple[str, np.ndarray]]:
    """Frames of a live camera: every frame where the board is seen and the view differs from the last kept."""
    from profusion_live.calib.detect import detect_board
    from profusion_live.capture.backends import open_source

    src = open_source(a.camera, fps=None, align="none" if a.stream == "ir" else "sw")
    kept, last_pts, t0 = 0, None, time.monotonic()
    print(f"live calibration from {a.camera}: move the board through the whole image and tilt it; "
          f"stops after {a.views} views or {a.duration:g} s (Ctrl-C finishes early)", flush=True)
    try:
        with src:
            for fr in src.frames():
                if kept >= a.views or time.monotonic() - t0 > a.duration:
                    break
                img = fr.color if fr.color is not None else fr.depth
                d = detect_board(img, board)
                if d is None:
                    continue
                c = d.image_points.mean(0)
                if last_pts is not None and np.linalg.norm(c - last_pts) < 0.05 * img.shape[1]:
                    continue
                last_pts = c
                kept += 1
                print(f"  view {kept}: {len(d)} corners", flush=True)
                yield f"live{kept:03d}", img
    except KeyboardInterrupt:
        print("finishing with the views so far", flush=True)


def cmd_intrinsics(a: argparse.Namespace) -> int:
    from profusion_live.calib.intrinsics import calibrate_from_images, iter_images, write_outputs

    board = _board(a)
    if bool(a.input) == bool(a.camera):
        raise CalibrationError("give either an image folder / recording or --camera SPEC")
    images = (_live_images(a, board) if a.camera else
              iter_images(a.input, max_frames=a.max_frames, stride=a.stride, stream="color"))
    res, first = calibrate_from_images(images, board, model=a.model, max_views=a.max_views, min_views=a.min_views)
    name = a.camera_name or (Path(a.input).stem if a.input else a.camera.replace(":", "_"))
    paths = write_outputs(res, a.out, camera_name=name, depth_scale=a.depth_scale, first_image=first, board=board)
    print(res.summary())
    worst = sorted(res.per_view, key=lambda x: -x[1])[:3]
    print("worst views: " + ", ".join(f"{n} {e:.3f} px" for n, e in worst))
    print("wrote " + " ".join(str(p) for p in paths.values()))
    print(f"use it: profusion reconstruct SEQ --intrinsics {paths['camera_info']}")
    return 0


def cmd_extrinsics(a: argparse.Namespace) -> int:
    from profusion_live.calib.extrinsics import calibrate_extrinsics_from_folders
    from profusion_live.calib.profiles import read_camera_info, write_camera_info

    board = _board(a)
    color_info = read_camera_info(a.color_intrinsics) if a.color_intrinsics else None
    depth_info = read_camera_info(a.ir_intrinsics) if a.ir_intrinsics else None
    res = calibrate_extrinsics_from_folders(a.ir, a.color, board,
                                            ir_intrinsics=None if depth_info is None else depth_info.intrinsics,
                                            color_intrinsics=None if color_info is None else color_info.intrinsics)
    print(res.summary())
    from profusion_live.calib.profiles import CameraInfo

    base = color_info
    if base is None and Path(a.out).is_file():  # keep what the existing profile holds (depth scale, name)
        base = read_camera_info(a.out)

    info = (base or CameraInfo(res.color_intrinsics, camera_name=a.camera_name or "camera")).with_(
        intrinsics=res.color_intrinsics, depth_intrinsics=res.ir_intrinsics, T_color_depth=res.T_color_depth)
    write_camera_info(a.out, info, note=f"T_color_depth from `profusion calib extrinsics` ({res.n_pairs} view pairs, "
                      f"stereo RMS {res.rms:.3f} px).")
    print(f"wrote {a.out}")
    return 0


def cmd_depth(a: argparse.Namespace) -> int:
    from profusion_live.calib.depth import calibrate_depth_from_source
    from profusion_live.calib.profiles import read_camera_info, write_camera_info

    board = _board(a)
    info = read_camera_info(a.intrinsics)
    res = calibrate_depth_from_source(a.input, board, info, max_frames=a.max_frames, depth_scale=a.depth_scale)
    print(res.summary())
    if a.out:
        write_camera_info(a.out, info.with_(depth_correction=(res.scale, res.offset)),
                          note=f"depth correction from `profusion calib depth` ({res.n_views} views, "
                               f"{res.n_points} points; residual {res.residual_mm:.2f} mm after, "
                               f"{res.residual_before_mm:.2f} mm before).")
        print(f"wrote {a.out}")
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from profusion_live.calib import formats

    if a.camera:
        info = formats.factory_calibration(a.camera, openni2_redist=a.openni2_redist, align=a.align)
    elif a.input:
        info = formats.read_any(a.input, size=tuple(a.size) if a.size else None)
    else:
        raise CalibrationError("give a profile / intrinsics file to convert, or --camera SPEC for factory values")
    if a.camera_name:
        info = info.with_(camera_name=a.camera_name)
    out = formats.write_any(a.out, info, fmt=a.format, allow_drop_distortion=a.drop_distortion)
    k = info.intrinsics
    print(f"{info.camera_name}: fx {k.fx:.3f} fy {k.fy:.3f} cx {k.cx:.3f} cy {k.cy:.3f} ({k.width}x{k.height})"
          f"{'' if info.registered else ', with depth sensor and T_color_depth'} -> {out}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("calib", help="calibrate a camera: board, intrinsics, extrinsics, depth, export",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cs = p.add_subparsers(dest="calib_cmd", metavar="{board,intrinsics,extrinsics,depth,export}")
    def no_subcommand(a: argparse.Namespace) -> int:
        import sys

        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=no_subcommand)

    b = cs.add_parser("board", help="write a printable ChArUco board (PNG + true-size PDF) and its YAML description")
    b.add_argument("--out", default="board", help="output folder (default ./board)")
    b.add_argument("--paper", default="A4", choices=["A4", "A3", "letter"])
    b.add_argument("--dpi", type=float, default=300.0)
    _add_board_args(b, with_file=False)
    b.set_defaults(func=cmd_board)

    i = cs.add_parser("intrinsics", help="calibrate K and distortion from board views")
    i.add_argument("input", nargs="?", help="image folder, dataset folder or .mcap recording")
    i.add_argument("--camera", help="live camera spec (orbbec, openni2, v4l2:/dev/video0, ...)")
    i.add_argument("--out", required=True, help="output folder: camera_info.yaml, coverage.png, undistortion.png")
    i.add_argument("--model", default="plumb_bob", choices=["plumb_bob", "plumb_bob_k3", "rational", "none"],
                   help="distortion model (plumb_bob: k1 k2 p1 p2, k3 = 0)")
    i.add_argument("--max-views", type=int, default=40, help="views kept after frame selection")
    i.add_argument("--min-views", type=int, default=5)
    i.add_argument("--max-frames", type=int, help="read at most N images")
    i.add_argument("--stride", type=int, default=1, help="read every Nth image")
    i.add_argument("--camera-name", help="camera_name in the profile (default: the input's name)")
    i.add_argument("--depth-scale", type=float, help="raw depth units per metre to store in the profile")
    i.add_argument("--stream", default="color", choices=["color", "ir"], help="live: which stream to calibrate")
    i.add_argument("--views", type=int, default=30, help="live: stop after this many views")
    i.add_argument("--duration", type=float, default=120.0, help="live: stop after this many seconds")
    _add_board_args(i)
    i.set_defaults(func=cmd_intrinsics)

    e = cs.add_parser("extrinsics", help="depth(IR)-to-colour extrinsics T_color_depth by stereo calibration")
    e.add_argument("--ir", required=True, help="folder of IR (or depth-camera) images of the board")
    e.add_argument("--color", required=True, help="folder of colour images taken at the same moments (same order)")
    e.add_argument("--ir-intrinsics", help="profile of the IR camera (else calibrated from the IR views)")
    e.add_argument("--color-intrinsics", help="profile of the colour camera (else calibrated from the colour views)")
    e.add_argument("--out", required=True, help="profile to write (colour intrinsics + depth sensor + T_color_depth)")
    e.add_argument("--camera-name")
    _add_board_args(e)
    e.set_defaults(func=cmd_extrinsics)

    d = cs.add_parser("depth", help="depth scale / offset against the board plane seen in colour")
    d.add_argument("input", help="recording or dataset folder with colour + registered depth of the board")
    d.add_argument("--intrinsics", required=True, help="the colour camera's profile")
    d.add_argument("--out", help="profile to write with the depth correction (may be the --intrinsics file)")
    d.add_argument("--max-frames", type=int)
    d.add_argument("--depth-scale", type=float, help="raw depth units per metre of the input")
    _add_board_args(d)
    d.set_defaults(func=cmd_depth)

    x = cs.add_parser("export", help="factory calibration to a profile; profiles to/from Open3D, COLMAP, nerfstudio")
    x.add_argument("input", nargs="?", help="a profile (YAML), Open3D JSON, COLMAP cameras.txt or nerfstudio "
                                            "transforms.json to convert")
    x.add_argument("--camera", help="read the factory calibration of this camera (orbbec[:SERIAL], openni2[:URI])")
    x.add_argument("--out", required=True, help="output file; format from the name (.yaml profile, .json Open3D, "
                                                "cameras.txt COLMAP, transforms.json nerfstudio) or --format")
    x.add_argument("--format", choices=["profile", "open3d", "colmap", "nerfstudio"])
    x.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size where the input has none")
    x.add_argument("--camera-name")
    x.add_argument("--drop-distortion", action="store_true",
                   help="Open3D: write the pinhole K of a camera with distortion (for undistorted images)")
    x.add_argument("--align", default="none", choices=["none", "sw", "hw"],
                   help="--camera: none = raw depth + colour streams with their extrinsics (default)")
    x.add_argument("--openni2-redist")
    x.set_defaults(func=cmd_export)

    from profusion_live.cli.main import _add_verbosity

    for sp in cs.choices.values():  # -v / -q after `calib <subcommand>` too
        _add_verbosity(sp, top=False)
