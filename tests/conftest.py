"""Shared test settings: where test data comes from, and what a missing piece means.

Real data comes from two places (see ``tests/data/README.md``):

- ``tests/data/`` ships with the repository (small TUM RGB-D slices, CC BY 4.0) and is always there;
- the *extended set* (longer sequences, 7-Scenes) is found through ``PROFUSION_TEST_DATA``
  (default ``../shared/data`` beside the checkout).

``shared_seq(name)`` is the one way a test asks for a sequence. A missing sequence skips the test
with its reason — but with ``CI=true`` it fails it, so CI can never pass with real-data tests skipped.
The same rule holds for the compiled kernels: ``need_kernels()``.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "tests" / "data"


def extended_root() -> Path:
    """Folder of the extended test set: ``$PROFUSION_TEST_DATA``, else ``../shared/data`` beside the checkout."""
    env = os.environ.get("PROFUSION_TEST_DATA", "").strip()
    return Path(env).expanduser() if env else REPO.parent / "shared" / "data"


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def missing(reason: str) -> None:
    """Skip the calling test with ``reason`` — or fail it under ``CI=true``."""
    if in_ci():
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)


def shared_seq(name: str) -> Path:
    """Path of a real test sequence: shipped in ``tests/data/`` or from the extended set.

    Skips the test with a clear reason when the sequence is in neither (fails with ``CI=true``).
    """
    for p in (BUNDLED / name, extended_root() / name):
        if p.is_dir():
            return p
    missing(f"test sequence {name!r} is not in tests/data/ nor in the extended set {extended_root()} "
            "(set PROFUSION_TEST_DATA to the folder holding it)")
    raise AssertionError("unreachable")  # pragma: no cover


def need_kernels() -> None:
    """Skip (fail with ``CI=true``) when the compiled kernels ``profusion_live._C`` are not in use."""
    import profusion_live.ops as ops

    if ops.backend().startswith("torch"):
        missing("the compiled kernels profusion_live._C are not built (pip install --no-build-isolation -e .)")


@pytest.fixture
def kernels() -> None:
    """Use as ``@pytest.mark.usefixtures("kernels")`` on tests of the compiled kernels."""
    need_kernels()


@pytest.fixture(autouse=True)
def _cache_dir(tmp_path_factory, monkeypatch):
    # One particle cache per test session, so tests never depend on (or pollute) ~/.cache.
    d = tmp_path_factory.getbasetemp() / "profusion-cache"
    monkeypatch.setenv("PROFUSION_CACHE_DIR", str(d))


def seven_scenes_folder(dst: Path, n: int) -> Path:
    """A 7-Scenes-layout folder (``frame-NNNNNN.color.jpg/.depth.png/.pose.txt``) of ``n`` real frames.

    From the extended set's 7-Scenes kitchen when present; otherwise made from the shipped TUM desk frames
    (depth converted to millimetres, ground-truth poses written as 4x4 files), cycled when ``n`` exceeds them.
    Up to 20 frames are copies (a test may corrupt them); more are symlinks into one converted copy, so even
    200 frames cost no disk. For tests of the reader's logic (layout, selection, corrupt files), not of
    tracking accuracy.
    """
    import cv2
    import numpy as np

    kitchen = extended_root() / "7scenes_redkitchen_0000-0199"
    if kitchen.is_dir():
        src, m = kitchen, 200
    else:
        src = dst.parent / f".{dst.name}-7scenes-src"
        from profusion_live.datasets import open_dataset

        desk = open_dataset(shared_seq("tum_fr1_desk_first9"))
        src.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(desk):
            cv2.imwrite(str(src / f"frame-{i:06d}.depth.png"), np.round(f.depth * 1000.0).astype(np.uint16))
            cv2.imwrite(str(src / f"frame-{i:06d}.color.jpg"), f.color[..., ::-1])
            T = f.T_world_cam_gt if f.T_world_cam_gt is not None else np.eye(4)
            np.savetxt(src / f"frame-{i:06d}.pose.txt", T)
        m = len(desk)
    dst.mkdir(parents=True)
    for i in range(n):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            target, link = src / f"frame-{i % m:06d}.{suffix}", dst / f"frame-{i:06d}.{suffix}"
            if n <= 20:
                shutil.copyfile(target, link)
            else:
                link.symlink_to(target)
    return dst
