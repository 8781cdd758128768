from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_seq(name: str) -> Path:
    """Path of a shared real sequence, or skip the test with a clear reason."""
    p = SHARED / name
    if not p.is_dir():
        pytest.skip(f"shared data {p} not found (tests on real data need ../shared/data beside the checkout)")
    return p


@pytest.fixture(autouse=True)
def _cache_dir(tmp_path_factory, monkeypatch):
    # One particle cache per test session, so tests never depend on (or pollute) ~/.cache.
    d = tmp_path_factory.getbasetemp() / "profusion-cache"
    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(d))
