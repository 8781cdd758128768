"""`profusion demo` end to end at a reduced size: synthetic input, reconstruction, pictures."""
from __future__ import annotations

import json

import cv2
import numpy as np

from profusion_live.cli.main import main


def test_demo_runs_end_to_end_small(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--frames", "20", "--width", "320", "--height", "240", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "ATE-RMSE" in printed and "FPS" in printed
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 20 and rep["tracked"] >= 18
    assert rep["ate"]["rmse_cm"] < 2.0, rep["ate"]
    # The reconstruction covers what the camera saw of the reference room.
    assert rep["reconstruction"]["completeness"]["10cm"] > 0.8, rep["reconstruction"]
    for name in ("mesh.png", "trajectory.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200
        assert np.std(img) > 10, f"{name} looks blank"
    assert (out / "mesh.ply").is_file() and (out / "trajectory.txt").is_file()
