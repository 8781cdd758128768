"""Well-spread particle sets in the unit 6-D ball (METHOD.md §3), generated deterministically.

Each set of size K: particle 0 is zero motion; half of the rest lie in the shell 0.95 <= |p| <= 1,
the others inside |p| < 0.95 with density uniform in volume; positions are then relaxed by a few
rounds of nearest-neighbour repulsion (a cheap blue-noise) so no two particles crowd together.
Sets are cached in ``$PROFUSION_CACHE_DIR`` (default ``~/.cache/profusion_live``) as .npy files.
"""
from __future__ import annotations

import hashlib
import io
import logging
from functools import cache

import numpy as np
from scipy.spatial import cKDTree

from profusion_live.util import atomic_write, cache_dir

log = logging.getLogger(__name__)

N_SETS = 20
SHELL_MIN = 0.95
GENERATOR_VERSION = 1


def generate_set(k: int, seed: int, relax_iters: int = 4) -> np.ndarray:
    """One set of ``k`` particles (float32 [k, 6]); deterministic in (k, seed)."""
    rng = np.random.default_rng([seed, k, GENERATOR_VERSION])
    n = k - 1
    n_shell = n // 2
    n_in = n - n_shell
    dirs = rng.standard_normal((n, 6))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = np.empty(n)
    r[:n_shell] = SHELL_MIN + (1 - SHELL_MIN) * rng.random(n_shell)
    r[n_shell:] = SHELL_MIN * rng.random(n_in) ** (1 / 6)
    pts = dirs * r[:, None]
    shell = np.zeros(n, dtype=bool)
    shell[:n_shell] = True
    # Mean spacing in 6-D for n points in the unit ball (volume pi^3/6) sets the repulsion scale.
    spacing = (np.pi ** 3 / 6 / n) ** (1 / 6)
    for _ in range(relax_iters):
        tree = cKDTree(pts)
        dq, iq = tree.query(pts, k=7)
        d, idx = np.asarray(dq)[:, 1:], np.asarray(iq)[:, 1:]
        diff = pts[:, None, :] - pts[idx]
        w = np.clip(spacing - d, 0, None) / np.maximum(d, 1e-9)
        pts = pts + 0.25 * (diff * w[..., None]).sum(1)
        nr = np.linalg.norm(pts, axis=1)
        lo = np.where(shell, SHELL_MIN, 0.0)
        hi = np.where(shell, 1.0, SHELL_MIN)
        pts *= (np.clip(nr, lo, hi) / np.maximum(nr, 1e-12))[:, None]
    # Shuffle shell and inner particles together so any prefix of the set is spread too.
    order = rng.permutation(n)
    out = np.zeros((k, 6), dtype=np.float32)
    out[1:] = pts[order]
    return out


@cache
def particle_sets(k: int, seed: int = 2026) -> np.ndarray:
    """``N_SETS`` sets of ``k`` particles, float32 [N_SETS, k, 6], loaded from cache or generated."""
    key = hashlib.sha1(f"v{GENERATOR_VERSION}-{k}-{seed}-{N_SETS}".encode()).hexdigest()[:12]
    path = cache_dir() / f"particles-{k}-{key}.npy"
    if path.is_file():
        try:
            arr = np.load(path)
            if arr.shape == (N_SETS, k, 6) and arr.dtype == np.float32:
                return arr
        except (OSError, ValueError):
            pass
    log.info("generating %d particle sets of %d (cached in %s)", N_SETS, k, path.parent)
    arr = np.stack([generate_set(k, seed * 1000 + i) for i in range(N_SETS)])
    try:
        buf = io.BytesIO()
        np.save(buf, arr)
        atomic_write(path, buf.getvalue())
    except OSError as e:  # read-only home: fine, just not cached
        log.warning("could not cache particle sets in %s: %s", path.parent, e)
    return arr
