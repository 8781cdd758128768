"""Regression test on the project's own sample recording: replay it end to end through the CLI."""
from __future__ import annotations

import json
from pathlib import Path

from profusion_live.cli.main import main

REC = Path(__file__).resolve().parents[1] / "recordings" / "synth_fast_320x240.mcap"


def test_sample_recording_replays_with_bounded_ate(tmp_path):
    assert REC.is_file(), f"sample recording missing: {REC}"
    out = tmp_path / "sample"
    assert main(["replay", str(REC), "--out", str(out), "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 30
    assert rep["tracked"] == 29  # every frame after the first: fast motion (54 deg/s) but a perfect sensor
    assert rep["ate"]["rmse_cm"] < 1.5, rep["ate"]
    assert rep["ate"]["rot_rmse_deg"] < 0.5, rep["ate"]
    assert (out / "mesh.ply").stat().st_size > 100_000
