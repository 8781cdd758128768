"""Smoke test of benchmarks/robustness.py: 2 scenes x 1 motion x 10 frames at 160x120, one run of the suite."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _suite():
    spec = importlib.util.spec_from_file_location("robustness_suite", ROOT / "benchmarks" / "robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    from profusion_live.util import import_open3d

    import_open3d()
    rb = _suite()
    out = tmp_path_factory.mktemp("robustness")
    args = rb.parse_args(["--out", str(out), "--scenes", "2", "--motions", "smooth", "--sensors", "raw",
                          "--frames", "10", "--width", "160", "--height", "120", "--drops", "0", "0.5",
                          "--no-real", "--modes", "zero", "--plots", "1", "--no-progress"])
    return rb, out, args, rb.run_suite(args)


def test_runs_and_metrics(suite_run):
    rb, _, _, res = suite_run
    runs = res["runs"]
    methods = ["ours:zero", "reference:zero", rb.START_ONLY, rb.OPEN3D]
    assert res["methods"] == methods
    assert len(runs) == 2 * 2 * len(methods)  # scenes x drops x methods
    assert {(r.scene, r.drop) for r in runs} == {(0, 0.0), (0, 0.5), (1, 0.0), (1, 0.5)}
    for r in runs:
        assert not r.error, r.error
        assert r.frames == (10 if r.drop == 0 else 5)
        assert 0 < r.fps < 1e4
        assert math.isfinite(r.ate_cm) and r.ate_cm >= 0
        assert 0 <= r.tracked <= r.frames
    ours0 = [r for r in runs if r.method.startswith(("ours:", "reference:")) and r.drop == 0]
    for r in ours0:
        # Smooth motion, raw depth, first pose given: tracking works and the map covers what was seen.
        assert r.ate_cm < 5.0 and not r.failed
        assert r.tracked == r.frames
        assert 0.5 < r.completeness_10cm <= 1.0 and r.completeness_5cm <= r.completeness_10cm
        # the reference fuses every depth > 0 (no --depth-max): its mesh holds walls beyond the 3 m the
        # visible reference keeps, so only ours is held to the accuracy bound
        assert 0 < r.accuracy_cm < (5.0 if r.method.startswith("ours:") else 50.0)
        assert r.rpe_min_cm <= r.rpe_median_cm <= r.rpe_max_cm
    # Reconstruction metrics only where asked (drop 0), not for the peer.
    assert all(math.isnan(r.completeness_10cm) for r in runs
               if r.drop > 0 or not r.method.startswith(("ours:", "reference:")))


def test_tables_and_files(suite_run):
    rb, out, _, res = suite_run
    md = (out / "results.md").read_text()
    for section in ("## Summary", "## Ablation", "## Real sequences", "## Synthetic details"):
        assert section in md
    summary = rb.summary_table(res["runs"], [0.0, 0.5]).splitlines()
    assert summary[0].startswith("| method | runs | failures | mean ATE cm")
    assert "fail @50%" in summary[0] and "compl. 10 cm" in summary[0]
    assert [ln.split("|")[1].strip() for ln in summary[2:]] == ["ours:zero", "reference:zero", rb.START_ONLY,
                                                                rb.OPEN3D]
    details = rb.details_table(res["runs"]).splitlines()
    assert len(details) == 2 + 2 * 4  # header + (drop 0, drop 50%) x 4 methods
    abl = rb.ablation_table(res["runs"], [0.0, 0.5])
    assert "PR only" in abl and "RO only" in abl
    for f in ("runs.csv", "runs.json", "ate_vs_drop.png", "failures_vs_drop.png"):
        assert (out / f).is_file(), f
    assert list((out / "trajectories").glob("*.png"))
    # Sequences are cached and reused.
    assert len(list((out / "sequences").glob("*/visible_ref.npy"))) == 2
