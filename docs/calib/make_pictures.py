"""Regenerate the README pictures of "Calibrating a camera" (synthetic views, no camera needed).

    PYTHONPATH=. python docs/calib/make_pictures.py
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from profusion_live.calib.board import DEFAULT_BOARD, page_image
from profusion_live.calib.intrinsics import calibrate_from_images, coverage_heatmap
from profusion_live.calib.synthetic import board_poses, render_board_view
from profusion_live.frame import Intrinsics

HERE = Path(__file__).resolve().parent


def main() -> None:
    page = page_image(DEFAULT_BOARD, paper="A4", dpi=150)
    small = cv2.resize(page, (300, round(300 * page.shape[0] / page.shape[1])), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(HERE / "board.png"), small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    K = Intrinsics(520.0, 515.0, 322.0, 236.0, 640, 480, (-0.15, 0.08, 0.001, -0.0005, 0.0))
    poses = board_poses(DEFAULT_BOARD, K, 20, seed=1, distance=(0.3, 0.55))
    imgs = [(f"v{i:02d}", render_board_view(DEFAULT_BOARD, K, T, seed=i)) for i, T in enumerate(poses)]
    res, first = calibrate_from_images(imgs, DEFAULT_BOARD)
    tmp = HERE / ".coverage_full.png"
    coverage_heatmap(res, tmp, background=first)
    heat = cv2.imread(str(tmp))
    tmp.unlink()
    cv2.imwrite(str(HERE / "coverage.png"), cv2.resize(heat, (480, 360), interpolation=cv2.INTER_AREA),
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(res.summary())


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
