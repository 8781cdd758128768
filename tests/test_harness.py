"""The test harness's own contract: missing data skips locally and fails under CI=true."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def _run(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess:
    """Run a probe suite laid out like the repository (tmp/tests/ with the real conftest and shipped data)."""
    tests = tmp_path / "tests"
    if not tests.is_dir():
        tests.mkdir()
        (tests / "data").symlink_to(TESTS / "data")
        (tests / "conftest.py").write_text((TESTS / "conftest.py").read_text())
    (tests / "test_probe.py").write_text(
        "from conftest import shared_seq\n\n"
        "def test_needs_missing():\n    shared_seq('no_such_sequence_anywhere')\n\n"
        "def test_shipped():\n    assert (shared_seq('tum_fr1_desk_first9') / 'rgb.txt').is_file()\n")
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PROFUSION_TEST_DATA"] = str(tmp_path / "nothing-here")
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tests)],
                          capture_output=True, text=True, timeout=120, env=env, cwd=str(tmp_path))


def test_missing_data_skips_locally_and_fails_under_ci(tmp_path: Path) -> None:
    local = _run(tmp_path, None)
    assert local.returncode == 0 and "1 passed, 1 skipped" in local.stdout, local.stdout
    assert "no_such_sequence_anywhere" in local.stdout and "PROFUSION_TEST_DATA" in local.stdout
    ci = _run(tmp_path, "true")
    assert ci.returncode == 1 and "1 failed, 1 passed" in ci.stdout, ci.stdout
    assert "CI=true and test sequence 'no_such_sequence_anywhere'" in ci.stdout
