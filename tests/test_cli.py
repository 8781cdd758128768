"""Command-line conventions: --version, -v/-q after the subcommand, help without a command, REF EST order,
no progress bars in logs, and the commands that must run without Open3D."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

from conftest import REPO, shared_seq

from profusion_live import __version__

# Makes `import open3d` fail in a child process, as on a machine where it cannot load.
NO_OPEN3D = """
import sys, importlib.abc
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError("open3d blocked by the test")
sys.meta_path.insert(0, _Block())
from profusion_live.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def _cli(args: list[str], *, code: str | None = None, cwd: Path | None = None,
         umask: int | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "profusion_live.cli.main", *args]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run(cmd, capture_output=True, text=True, cwd=str(cwd or REPO), env=env, timeout=300,
                          preexec_fn=pre)


def test_version_and_bare_command() -> None:
    r = _cli(["--version"])
    assert r.returncode == 0 and r.stdout.strip() == f"profusion {__version__}"
    r = _cli([])
    assert r.returncode == 2 and "usage: profusion" in r.stderr and "reconstruct" in r.stderr


def test_verbosity_flags_after_the_subcommand(tmp_path: Path) -> None:
    gt = shared_seq("tum_fr1_desk_first9") / "groundtruth.txt"
    for flags in (["-v"], ["-q"], ["--verbose"], ["--quiet"]):
        r = _cli(["eval", str(gt), str(gt), "--json", *flags])
        assert r.returncode == 0, (flags, r.stderr)
        assert json.loads(r.stdout)["ate"]["rmse_m"] < 1e-9
    r = _cli(["-v", "eval", str(gt), str(gt), "--json"])  # before the subcommand still works
    assert r.returncode == 0


def test_eval_takes_the_reference_first(tmp_path: Path) -> None:
    """`profusion eval REF EST` (as evo_ape): a sparse estimate against dense ground truth matches its own poses."""
    from profusion_live.eval.trajectory import read_tum, write_tum

    gt = shared_seq("tum_fr1_desk_first9") / "groundtruth.txt"
    t, T = read_tum(gt)
    est = tmp_path / "est.txt"
    write_tum(est, t[100:130:10], T[100:130:10])  # 3 poses
    r = _cli(["eval", str(gt), str(est), "--json"])
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_matched"] == 3
    usage = _cli(["eval", "--help"]).stdout
    assert usage.index("groundtruth") < usage.index("estimate") and "evo_ape tum REF EST" in " ".join(usage.split())


def test_reconstruct_without_open3d_no_progress_bar_in_logs_and_umask(tmp_path: Path) -> None:
    """reconstruct and eval run where Open3D cannot be imported; with stderr not a terminal there is no
    progress bar; the outputs get the umask's permissions (0644 under 022), not mkstemp's 0600."""
    seq = shared_seq("tum_fr1_desk_first9")
    out = tmp_path / "desk"
    r = _cli(["reconstruct", str(seq), "--out", str(out), "--max-frames", "4"], code=NO_OPEN3D, umask=0o022)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "\r" not in r.stderr and "frame/s" not in r.stderr and "it/s" not in r.stderr
    files = [p for p in out.iterdir() if p.is_file()]
    assert {"trajectory.txt", "mesh.ply", "report.json", "config.yaml"} <= {p.name for p in files}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, (p.name, oct(p.stat().st_mode))
    r = _cli(["eval", str(seq / "groundtruth.txt"), str(out / "trajectory.txt")], code=NO_OPEN3D)
    assert r.returncode == 0 and "ATE" in r.stdout, r.stderr
    # and the blocker is real: a command that needs Open3D fails without it
    r = _cli(["synth", str(tmp_path / "s"), "--frames", "2", "--width", "64", "--height", "48"], code=NO_OPEN3D)
    assert r.returncode != 0 and "open3d blocked" in r.stderr
