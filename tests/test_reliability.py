"""Nothing lost, nothing mixed (issue 17): output sets as one transaction, signals, recordings, bad input.

The signal tests run the real CLI in a subprocess and send a real signal at a chosen moment: the
test hook ``PROFUSION_TEST_PAUSE_WRITE`` makes the writer wait (after processing, before writing
the set) until the test has sent its signal(s) and created the "go" file.
"""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from profusion_live.outputs import MARKER, PAUSE_ENV, OutputSet

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--voxel-size", "0.04", "--iterations", "4", "-q"]  # 128^3 voxels, few RO iterations: fast on 2 cores


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    """A tiny synthetic TUM-layout sequence (8 frames, 160x120) with ground truth."""
    from profusion_live.synth import generate_sequence

    d = tmp_path_factory.mktemp("synth") / "seq"
    generate_sequence(d, motion="smooth", n_frames=8, width=160, height=120, write_reference_mesh=False)
    return d


def _env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", **extra)


def cli(*args: str, env: dict[str, str] | None = None, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "profusion_live.cli.main", *args], cwd=str(REPO), env=env or _env(),
                          capture_output=True, text=True, timeout=timeout, check=False, **kw)


def popen(*args: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "profusion_live.cli.main", *args], cwd=str(REPO), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def one_error_line(r: subprocess.CompletedProcess | tuple[int, str, str], *needles: str) -> str:
    rc, out, err = (r.returncode, r.stdout, r.stderr) if isinstance(r, subprocess.CompletedProcess) else r
    assert rc == 1, (rc, out, err)
    assert "Traceback" not in out + err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("profusion: error:")]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 90) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"exited early ({proc.returncode}): {proc.stderr.read()}")
        assert time.monotonic() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def first_set(seq, tmp_path_factory) -> Path:
    """A complete output set (with mesh) to copy as 'the previous run' (also fills the particle cache)."""
    out = tmp_path_factory.mktemp("first") / "out"
    r = cli("reconstruct", str(seq), "--out", str(out), *SMALL, "--save-volume")
    assert r.returncode == 0, r.stderr
    return out


def copy_set(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------ 1. one transaction per output set
def test_set_is_swapped_whole_and_a_killed_writer_leaves_the_previous_set(seq, first_set, tmp_path):
    out = copy_set(first_set, tmp_path / "out")
    before = snapshot(out)
    go = tmp_path / "go"
    p = popen("reconstruct", str(seq), "--out", str(out), *SMALL, "--max-frames", "5", env=_env(**{PAUSE_ENV: str(go)}))
    wait_for(Path(str(go) + ".paused"), p)
    p.send_signal(signal.SIGKILL)  # dies while writing: nothing of it may show in OUT
    p.wait(30)
    assert snapshot(out) == before
    # the next run cleans the dead run's staging folder and swaps its own set in, whole
    r = cli("reconstruct", str(seq), "--out", str(out), *SMALL, "--max-frames", "5")
    assert r.returncode == 0, r.stderr
    assert len((out / "trajectory.txt").read_text().splitlines()) == 5
    assert json.loads((out / "report.json").read_text())["frames"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["go.paused", "out"]  # no .partial, .prev, .lock


def test_crash_between_the_renames_is_repaired(tmp_path):
    out = tmp_path / "out"
    prev = tmp_path / "out.prev"
    prev.mkdir()
    (prev / "report.json").write_text("{}")  # the swap moved OUT away, then the process died
    with OutputSet(out) as s:
        assert (out / "report.json").is_file()  # put back before anything else
        (s.dir / "trajectory.txt").write_text("")
        s.commit()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "trajectory.txt"] and not prev.exists()


def test_second_run_into_a_locked_folder_fails_at_once_naming_the_holder(seq, tmp_path):
    out = tmp_path / "out"
    with OutputSet(out):
        t0 = time.monotonic()
        r = cli("reconstruct", str(seq), "--out", str(out), *SMALL)
        line = one_error_line(r, f"pid {os.getpid()}", str(out))
        assert "another profusion run" in line
        assert time.monotonic() - t0 < 60
    assert not out.exists()  # nothing committed, nothing left


def test_no_mesh_into_a_reused_folder_keeps_no_old_mesh(seq, first_set, tmp_path):
    out = copy_set(first_set, tmp_path / "out")
    assert (out / "mesh.ply").is_file()
    r = cli("reconstruct", str(seq), "--out", str(out), *SMALL, "--no-mesh")
    assert r.returncode == 0, r.stderr
    assert not (out / "mesh.ply").exists()
    listed = [ln for ln in r.stdout.splitlines() if ln.startswith("outputs in")][0]
    assert "mesh.ply" not in listed and "trajectory.txt" in listed and "report.json" in listed


@pytest.mark.parametrize("kind", ["file", "proc", "foreign"])
def test_unwritable_out_fails_before_processing_with_one_line(seq, tmp_path, kind):
    if kind == "file":
        out = tmp_path / "taken"
        out.write_text("mine")
        needle = "not a folder"
    elif kind == "proc":
        out = Path("/proc/self/profusion-out")
        needle = "cannot"
    else:  # a folder of other files must never be swapped away (e.g. --out ~)
        out = tmp_path / "home"
        out.mkdir()
        (out / "thesis.tex").write_text("years of work")
        needle = "not profusion outputs"
    r = cli("reconstruct", str(seq), "--out", str(out), *SMALL, "--max-frames", "2")
    one_error_line(r, needle)
    assert "frames" not in r.stdout  # nothing was processed
    if kind == "foreign":
        assert (out / "thesis.tex").read_text() == "years of work"


def test_write_failure_mid_set_is_one_line_and_keeps_the_previous_set(seq, first_set, tmp_path):
    """A full disk mid-write (here: the file-size limit, EFBIG, on the same write path as ENOSPC)."""
    out = copy_set(first_set, tmp_path / "out")
    before = snapshot(out)

    def limit() -> None:  # runs in the child: files above 20 kB cannot be written (mesh.ply is larger)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    r = cli("reconstruct", str(seq), "--out", str(out), *SMALL, preexec_fn=limit)
    one_error_line(r, "could not write the outputs", "unchanged")
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.fixture
def tiny_fs(tmp_path):
    """A 300 kB tmpfs (a real full disk); skipped where mounting is not permitted (not root, no CAP_SYS_ADMIN)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)], capture_output=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode(errors='replace').strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_full_disk_and_read_only_fs_are_one_line_and_keep_the_previous_set(seq, tiny_fs):
    out = tiny_fs / "out"
    assert cli("reconstruct", str(seq), "--out", str(out), *SMALL, "--no-mesh").returncode == 0  # fits
    before = snapshot(out)
    one_error_line(cli("reconstruct", str(seq), "--out", str(out), *SMALL), "No space left on device", "unchanged")
    assert snapshot(out) == before and sorted(p.name for p in tiny_fs.iterdir()) == ["out"]
    subprocess.run(["mount", "-o", "remount,ro", str(tiny_fs)], check=True)
    t0 = time.monotonic()
    one_error_line(cli("reconstruct", str(seq), "--out", str(out), *SMALL), "Read-only file system")
    assert snapshot(out) == before and time.monotonic() - t0 < 60


# ------------------------------------------------------------------ 2. signals
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_first_signal_while_writing_lets_the_set_finish(seq, first_set, tmp_path, sig):
    out = copy_set(first_set, tmp_path / "out")
    go = tmp_path / "go"
    p = popen("reconstruct", str(seq), "--out", str(out), *SMALL, "--max-frames", "6", env=_env(**{PAUSE_ENV: str(go)}))
    wait_for(Path(str(go) + ".paused"), p)
    p.send_signal(sig)
    time.sleep(0.3)
    go.write_text("")
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, stderr
    assert "finishing them first" in stderr and "Traceback" not in stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 6 and (out / "mesh.ply").stat().st_size > 1000
    assert len((out / "trajectory.txt").read_text().splitlines()) == 6


def test_second_signal_while_writing_aborts_and_keeps_the_previous_set(seq, first_set, tmp_path):
    out = copy_set(first_set, tmp_path / "out")
    before = snapshot(out)
    go = tmp_path / "go"
    p = popen("reconstruct", str(seq), "--out", str(out), *SMALL, "--max-frames", "6", env=_env(**{PAUSE_ENV: str(go)}))
    wait_for(Path(str(go) + ".paused"), p)
    p.send_signal(signal.SIGINT)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and "previous contents" in stderr
    assert snapshot(out) == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["go.paused", "out"]


def test_sigterm_while_processing_writes_the_frames_so_far_like_ctrl_c(tmp_path):
    """SIGTERM = SIGINT: `reconstruct` stops after the current frame and writes a complete set of what it did."""
    from profusion_live.synth import generate_sequence

    seq = tmp_path / "long"
    generate_sequence(seq, motion="smooth", n_frames=60, width=160, height=120, write_reference_mesh=False)
    out = tmp_path / "out"
    p = popen("reconstruct", str(seq), "--out", str(out), "--voxel-size", "0.04", "--iterations", "20",
              "--no-early-stop", env=_env())
    t0 = time.monotonic()
    for line in p.stderr:  # the line logged right before the first frame is read
        if "60 frames (tum)" in line:
            break
        assert time.monotonic() - t0 < 90
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] is True and 1 <= rep["frames"] < 60
    assert len((out / "trajectory.txt").read_text().splitlines()) == rep["frames"]


def test_sigterm_in_a_command_without_outputs_is_an_interrupt(tmp_path):
    """SIGTERM = SIGINT in every command: here `synth` (no handler of its own) stops with exit 130."""
    p = popen("synth", str(tmp_path / "s"), "--frames", "2000", "--width", "160", "--height", "120", env=_env())
    t0 = time.monotonic()
    while not list(tmp_path.glob("s.tmp-*/depth/*.png")):  # rendering has begun
        assert p.poll() is None and time.monotonic() - t0 < 90, p.stderr.read() if p.poll() is not None else "slow"
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr


# ------------------------------------------------------------------ 3. recordings are never replaced
@pytest.fixture(scope="module")
def mcap(seq, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "seq.mcap"
    r = cli("convert", str(seq), "--out", str(out), "-q", "--chunk-mib", "0.02")  # several chunks
    assert r.returncode == 0, r.stderr
    return out


def test_convert_into_an_existing_folder_fails_before_converting(seq, tmp_path):
    r = cli("convert", str(seq), "--out", str(tmp_path), "-q")
    one_error_line(r, "is a folder")
    assert list(tmp_path.iterdir()) == []  # no .partial left behind


def test_convert_never_replaces_a_recording_unless_forced(seq, mcap, tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"precious")
    one_error_line(cli("convert", str(seq), "--out", str(out), "-q"), "never replaced", "--force")
    assert out.read_bytes() == b"precious"
    assert cli("convert", str(seq), "--out", str(out), "-q", "--force").returncode == 0
    assert out.read_bytes()[:8] == mcap.read_bytes()[:8] and sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


@pytest.mark.parametrize("existing", ["final", "partial"])
def test_record_refuses_an_existing_recording_or_crash_data(seq, tmp_path, existing):
    out = tmp_path / "s.mcap"
    victim = out if existing == "final" else tmp_path / "s.mcap.partial"
    victim.write_bytes(b"crash data")
    r = cli("record", "--camera", f"replay:{seq}", "--fast", "--max-frames", "2", "--out", str(out))
    one_error_line(r, str(victim))
    assert victim.read_bytes() == b"crash data" and len(list(tmp_path.iterdir())) == 1
    r = cli("record", "--camera", f"replay:{seq}", "--fast", "--max-frames", "2", "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 1000 and not (tmp_path / "s.mcap.partial").exists()


def test_scan_record_refuses_an_existing_recording_before_the_camera_opens(seq, tmp_path):
    rec = tmp_path / "s.mcap"
    rec.write_bytes(b"old")
    r = cli("scan", "--camera", f"replay:{seq}", "--record", str(rec), "--no-viewer", "--out", str(tmp_path / "o"))
    one_error_line(r, "never replaced")
    assert rec.read_bytes() == b"old" and not (tmp_path / "o").exists()


def test_recover_never_replaces_a_complete_recording(mcap, tmp_path):
    partial = tmp_path / "s.mcap.partial"
    data = mcap.read_bytes()
    partial.write_bytes(data[: len(data) * 2 // 3])  # crashed: no footer, last chunk cut
    final = tmp_path / "s.mcap"
    final.write_bytes(data)
    one_error_line(cli("recover", str(partial)), "never replaced")
    assert final.read_bytes() == data
    r = cli("recover", str(partial), "--force")
    assert r.returncode == 0, r.stderr
    assert 0 < final.stat().st_size < len(data)


def test_failed_recover_leaves_no_file(mcap, tmp_path):
    junk = tmp_path / "junk.mcap.partial"
    junk.write_bytes(mcap.read_bytes()[:8] + b"\x00" * 5000)  # MCAP magic, then nothing readable
    one_error_line(cli("recover", str(junk)), "nothing could be salvaged")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.mcap.partial"]


# ------------------------------------------------------------------ 4. bad input: one clear line each
@pytest.mark.parametrize(("text", "needle"), [
    ("tracking: {start: mixx}", "tracking.start must be one of 'zero'"),
    ('volume: {voxel_size: "two centimetres"}', "volume.voxel_size must be a number"),
    ("- volume\n- tracking\n", "must be a mapping of sections"),
    ("volume: 5", "section 'volume' must be a mapping"),
    ("tracking: {iterationz: 5}", "did you mean 'iterations'"),
    ("tracking: {iterations: 0}", "tracking.iterations must be >= 1"),
    ("tracking: {features: surf}", "tracking.features must be one of 'orb', 'sift'"),
    ("volume: {dims: [64, 64]}", "volume.dims must be a list of 3"),
    ("tracking: {early_stop: 3}", "tracking.early_stop must be true/false"),
    ("data: {drop: 1.5}", "data.drop must be in [0, 1)"),
])
def test_config_file_mistakes_are_one_line(tmp_path, text, needle):
    from profusion_live.config import load_config
    from profusion_live.errors import ConfigError

    p = tmp_path / "c.yaml"
    p.write_text(text + "\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert needle in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_config_types_come_from_the_dataclass_hints(tmp_path):
    from profusion_live.config import load_config

    p = tmp_path / "c.yaml"
    p.write_text("volume: {voxel_size: 2, dims: [64, 64, 64]}\ntracking: {levels: [[1024, 8]]}\n")
    cfg = load_config(p)
    assert cfg.volume.voxel_size == 2.0 and isinstance(cfg.volume.voxel_size, float)
    assert cfg.volume.dims == (64, 64, 64) and cfg.tracking.levels == ((1024, 8),)


@pytest.mark.parametrize("flag", [["--iterations", "0"], ["--iterations", "-2"], ["--stride", "0"],
                                  ["--voxel-size", "-0.01"]])
def test_bad_numbers_on_the_command_line_are_one_line(seq, tmp_path, flag):
    one_error_line(cli("reconstruct", str(seq), "--out", str(tmp_path / "o"), "-q", *flag), "must be")
    assert not (tmp_path / "o").exists()


def test_bad_config_file_on_the_command_line_is_one_line(seq, tmp_path):
    c = tmp_path / "c.yaml"
    c.write_text("tracking:\n  start: mixx\n")
    one_error_line(cli("reconstruct", str(seq), "--out", str(tmp_path / "o"), "--config", str(c)), "tracking.start")


def _copy_seq(seq: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(seq, dst)
    return dst


@pytest.mark.parametrize(("calib", "needle"), [
    ("131.25 131.25 2000 -500", "principal point (2000, -500) lies outside the 160x120 image"),
    ("1e-6 1e-6 79.5 59.5", "field of view"),
    ("1e9 1e9 79.5 59.5", "field of view"),
])
def test_implausible_intrinsics_are_refused(seq, tmp_path, calib, needle):
    from profusion_live.datasets import open_dataset
    from profusion_live.errors import CalibrationError

    d = _copy_seq(seq, tmp_path / "bad")
    (d / "calibration.txt").write_text(calib + "\n")
    with pytest.raises(CalibrationError, match="intrinsics of") as e:
        open_dataset(d)
    assert needle in str(e.value)


def test_a_run_that_tracked_almost_nothing_exits_1_with_its_outputs(seq, tmp_path):
    import cv2
    import numpy as np

    d = _copy_seq(seq, tmp_path / "noise")
    rng = np.random.default_rng(0)
    for f in sorted((d / "depth").glob("*.png"))[1:]:  # every frame after the first: unrelated noise
        assert cv2.imwrite(str(f), rng.integers(2500, 20000, (120, 160)).astype(np.uint16))
    out = tmp_path / "out"
    r = cli("reconstruct", str(d), "--out", str(out), *SMALL)
    one_error_line(r, "were tracked", "outputs in")
    rep = json.loads((out / "report.json").read_text())
    assert rep["tracked"] < 0.1 * (rep["frames"] - 1) and (out / "trajectory.txt").is_file()


def test_non_utf8_dataset_path_is_read(seq, tmp_path):
    """cv2.imread segfaulted on such paths; images are read as bytes and decoded with cv2.imdecode."""
    weird = tmp_path / os.fsdecode(b"caf\xe9-\xff")
    _copy_seq(seq, weird)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "profusion_live.cli.main", "reconstruct", os.fsencode(weird),
                        "--out", str(out), *SMALL, "--max-frames", "3"], cwd=str(REPO), env=_env(),
                       capture_output=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr.decode(errors="replace")
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3


def test_truncated_volume_is_one_line(first_set, tmp_path):
    data = (first_set / "volume.npz").read_bytes()
    vol = tmp_path / "volume.npz"
    vol.write_bytes(data[: len(data) // 2])
    one_error_line(cli("mesh", str(vol)), "not a readable profusion volume")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["volume.npz"]


def test_duplicated_list_lines_are_dropped_with_a_warning(seq, tmp_path, caplog):
    from profusion_live.datasets import open_dataset

    d = _copy_seq(seq, tmp_path / "dup")
    for name in ("rgb.txt", "depth.txt"):
        lines = (d / name).read_text().splitlines(keepends=True)
        data = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
        lines.insert(data[3] + 1, lines[data[3]])  # the 4th frame listed twice
        (d / name).write_text("".join(lines))
    with caplog.at_level("WARNING"):
        ds = open_dataset(d)
    assert len(ds) == 8 and len(set(ds.timestamps.tolist())) == 8
    assert "repeats the timestamp" in caplog.text


def test_looped_replay_reports_ground_truth_metrics_of_the_first_lap_only(seq, tmp_path):
    from profusion_live.capture.replay import DatasetSource
    from profusion_live.config import load_config
    from profusion_live.pipeline.live import LiveOptions, run_live

    cfg = load_config().with_overrides(volume={"voxel_size": 0.04}, tracking={"iterations": 4})
    src = DatasetSource(seq, loop=True)
    rep = run_live(src, tmp_path / "out", cfg, options=LiveOptions(mode="replay", max_frames=20), layout="tum",
                   progress=False)
    assert rep["frames"] == 20
    assert "first lap" in rep["ate"]["scope"] and rep["ate"]["n_matched"] <= 8
    assert rep["ate"]["rmse_cm"] < 10


def test_replay_of_a_folder_says_which_command_takes_a_folder(seq, tmp_path):
    one_error_line(cli("replay", str(seq), "--out", str(tmp_path / "o")), "profusion reconstruct", "is a folder")


def test_intrinsics_of_another_size_name_the_cli_options(seq, tmp_path):
    d = _copy_seq(seq, tmp_path / "nocal")
    (d / "calibration.txt").unlink()  # then the 640x480 TUM profile is the user's choice
    r = cli("reconstruct", str(d), "--out", str(tmp_path / "o"), "--intrinsics", "tum_fr1", *SMALL)
    line = one_error_line(r, "--intrinsics-scale 0.25", "--intrinsics FILE")
    assert "scaled(" not in line
    r = cli("reconstruct", str(d), "--out", str(tmp_path / "o"), "--intrinsics", "tum_fr1", "--intrinsics-scale",
            "0.25", *SMALL, "--max-frames", "3")
    assert r.returncode == 0, r.stderr
