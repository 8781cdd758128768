"""End to end: real sequences reconstructed through the CLI, outputs, ATE bounds, bad input."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_seq
from profusion_live.cli.main import main
from profusion_live.eval.trajectory import read_tum


def _run(args: list[str]) -> int:
    return main(args)


@pytest.mark.slow
@pytest.mark.parametrize("start", ["zero", "mix"])
def test_reconstruct_fr1_rpy_first40(tmp_path, start):
    seq = shared_seq("tum_fr1_rpy_first40")
    out = tmp_path / "rpy"
    assert _run(["reconstruct", str(seq), "--out", str(out), "--start", start, "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 40
    assert rep["tracked"] >= 36
    # Against a still camera, computed here (3.7 cm / 25.5 deg ATE, RPE 0.32 cm / 2.15 deg median; Open3D's
    # dense SLAM 4.2 cm / 2.2 deg): on this near-pure rotation the translation ATE barely tells (we score
    # 3.9-4.0 cm), the orientation error and the frame-to-frame rotation do.
    from profusion_live.datasets import open_dataset
    from profusion_live.eval.trajectory import ate, rpe

    gt_t, gt_p = open_dataset(seq).groundtruth()
    t_est, _ = read_tum(out / "trajectory.txt")
    still = np.repeat(np.eye(4)[None], len(t_est), 0)
    a0, r0 = ate(t_est, still, gt_t, gt_p), rpe(t_est, still, gt_t, gt_p)
    assert rep["ate"]["rot_rmse_deg"] < min(2.5, a0.rot_rmse_rotalign_deg / 10), (rep["ate"], a0)
    assert rep["rpe"]["rot_median_deg"] < min(1.0, r0.rot_median_deg / 4), (rep["rpe"], r0)
    assert rep["ate"]["rmse_cm"] < a0.rmse_m * 100 + 0.5, (rep["ate"], a0)  # no worse than standing still
    assert rep["rpe"]["trans_max_cm"] < 3.0, rep["rpe"]
    t, p = read_tum(out / "trajectory.txt")
    assert len(t) == 40 and np.allclose(t[0], 1305031229.528748)
    from profusion_live.util import import_open3d

    o3d = import_open3d()
    m = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(m.triangles) > 10000 and m.has_vertex_colors()
    for k in ("frames", "failed", "unfused_frames", "stage_ms", "fps", "ate"):
        assert k in rep
    assert (out / "config.yaml").is_file()
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow
def test_reconstruct_fr1_desk_first9_and_eval(tmp_path, capsys):
    seq = shared_seq("tum_fr1_desk_first9")
    out = tmp_path / "desk"
    assert _run(["reconstruct", str(seq), "--out", str(out), "-q", "--save-volume"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 9 and rep["tracked"] == 8
    assert rep["ate"]["rmse_cm"] < 2.0, rep["ate"]
    assert rep["ate"]["rot_rmse_deg"] < 1.5, rep["ate"]
    capsys.readouterr()
    assert _run(["eval", str(seq / "groundtruth.txt"), str(out / "trajectory.txt"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["ate"]["rmse_m"] == pytest.approx(rep["ate"]["rmse_cm"] / 100, abs=1e-4)
    # Re-extract the mesh from the saved volume: same mesh as the run wrote.
    assert _run(["mesh", str(out / "volume.npz"), "--out", str(tmp_path / "again.ply")]) == 0
    from profusion_live.util import import_open3d

    o3d = import_open3d()
    a = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    b = o3d.io.read_triangle_mesh(str(tmp_path / "again.ply"))
    assert len(a.triangles) == len(b.triangles) > 1000


def _cli(args, cwd=None):
    return subprocess.run([sys.executable, "-m", "profusion_live.cli.main", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def _copy_frames(src: Path, dst: Path, n: int) -> Path:
    """A small TUM folder with the first n frames of src."""
    dst.mkdir()
    (dst / "rgb").mkdir()
    (dst / "depth").mkdir()
    for name in ("rgb.txt", "depth.txt"):
        lines = [l for l in (src / name).read_text().splitlines() if l.startswith("#")]
        rows = [l for l in (src / name).read_text().splitlines() if l and not l.startswith("#")][:n]
        for r in rows:
            f = r.split()[1]
            shutil.copy(src / f, dst / f)
        (dst / name).write_text("\n".join(lines + rows) + "\n")
    shutil.copy(src / "groundtruth.txt", dst / "groundtruth.txt")
    return dst


def test_bad_inputs_give_one_clear_line_and_exit_1(tmp_path):
    r = _cli(["reconstruct", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("profusion: error:") and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "hello.txt").write_text("hi")
    r = _cli(["reconstruct", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert r.returncode == 1 and "layout" in r.stderr.lower() and "Traceback" not in r.stderr
    seq = _copy_frames(shared_seq("tum_fr1_desk_first9"), tmp_path / "desk", 4)
    r = _cli(["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--depth-scale", "1"])
    assert r.returncode == 1 and "depth scale" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "nan.yaml"
    bad.write_text("camera_name: bad\nimage_width: 640\nimage_height: 480\nfx: .nan\nfy: 500\ncx: 320\ncy: 240\n")
    r = _cli(["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--intrinsics", str(bad)])
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    zero = tmp_path / "zero.yaml"
    zero.write_text("camera_name: bad\nimage_width: 640\nimage_height: 480\nfx: 0\nfy: 500\ncx: 320\ncy: 240\n")
    r = _cli(["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--intrinsics", str(zero)])
    assert r.returncode == 1 and "focal" in r.stderr.lower(), r.stderr
    for storage in (["--storage", "dense"], ["--storage", "sparse", "--max-memory", "1"]):  # a dense grid / a sparse window over its cap
        r = _cli(["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--dims", "8000", "8000", "8000", *storage])
        assert r.returncode == 1 and "GiB" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o" / "report.json").exists()


def test_default_volume_has_no_fixed_extent_and_dense_keeps_its_grid(tmp_path, capsys):
    """By default the world starts at the first camera and grows (sparse bricks): from a first window of 0.64 m
    the desk beyond it is fused and the frames are tracked against it; --storage dense keeps the fixed grid,
    fuses only what lies inside it, and there the same frames cannot be tracked (one clear line, exit 1)."""
    seq = shared_seq("tum_fr1_desk_first9")
    rcs, reps = {}, {}
    for name, extra in (("default", []), ("dense", ["--storage", "dense"])):
        out = tmp_path / name
        rcs[name] = _run(["reconstruct", str(seq), "--out", str(out), "--max-frames", "4", "--dims", "64", "64", "64",
                          "--no-mesh", "-q", *extra])
        reps[name] = json.loads((out / "report.json").read_text())
    sp, de = reps["default"]["volume"], reps["dense"]["volume"]
    assert sp["storage"] == "sparse" and de["storage"] == "dense"
    assert de["dims"] == [64, 64, 64] and max(sp["dims"]) > 64, (sp, de)
    assert sp["bricks_allocated"] > max(100, 10 * de["bricks_touched"]), (sp, de)  # the desk lies outside the grid
    assert rcs["default"] == 0 and reps["default"]["tracked"] == 3, reps["default"]
    assert reps["default"]["ate"]["rmse_cm"] < 1.0, reps["default"]["ate"]
    assert rcs["dense"] == 1 and reps["dense"]["tracked"] == 0, reps["dense"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "were tracked" in err[0], err


def test_corrupt_frame_is_skipped_and_counted(tmp_path):
    seq = _copy_frames(shared_seq("tum_fr1_desk_first9"), tmp_path / "desk", 5)
    victim = sorted((seq / "depth").iterdir())[2]
    victim.write_bytes(b"\x89PNG\r\n\x1a\n garbage, not an image")
    out = tmp_path / "o"
    # Existing outputs are replaced whole, never half-written.
    out.mkdir()
    (out / "report.json").write_text("old")
    r = _cli(["reconstruct", str(seq), "--out", str(out), "-q"])
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 4 and len(rep["skipped_unreadable"]) == 1
    assert len(read_tum(out / "trajectory.txt")[0]) == 4


def test_help_lists_commands():
    r = _cli(["--help"])
    assert r.returncode == 0
    for c in ("reconstruct", "eval", "mesh", "demo"):
        assert c in r.stdout
