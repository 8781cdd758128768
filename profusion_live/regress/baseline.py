"""The baseline: what a suite measured when it was last accepted (``--update-baseline``).

One JSON file: the software version (package version and ``git describe`` where the package sits in a
checkout), the machine, and per recording its metrics, the config hash, its trajectory (TUM rows) and
points sampled from its mesh (points, normals, colours; not the mesh itself). Writing is atomic and the
previous file is kept beside it as ``NAME.prev.json``.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.errors import ProfusionError
from profusion_live.util import atomic_write

__all__ = ["FORMAT", "Baseline", "BaselineError", "machine_info", "same_machine", "software_info"]

FORMAT = 1


class BaselineError(ProfusionError):
    """A baseline file cannot be read or is not a profusion regression baseline."""


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    return {"hostname": platform.node(), "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version()}


def same_machine(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Same kind of machine for timing purposes: CPU model and core count (host names differ between CI runs)."""
    if not a or not b:
        return False
    return a.get("cpu") == b.get("cpu") and a.get("cpu_count") == b.get("cpu_count")


def software_info() -> dict[str, Any]:
    from profusion_live import __version__

    info: dict[str, Any] = {"version": __version__, "git": None}
    here = Path(__file__).resolve().parents[2]
    if (here / ".git").exists():
        try:
            r = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty", "--tags"],
                               capture_output=True, text=True, timeout=10, check=False)
            if r.returncode == 0:
                info["git"] = r.stdout.strip()
        except (OSError, subprocess.SubprocessError):
            pass
    return info


def trajectory_rows(t: np.ndarray, poses: np.ndarray) -> list[list[float]]:
    from profusion_live.geometry.se3 import pose_to_tum

    return [[round(float(ti), 6), *[round(float(x), 7) for x in pose_to_tum(P)]] for ti, P in zip(t, poses)]


def trajectory_from_rows(rows: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    from profusion_live.geometry.se3 import tum_to_pose

    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.asarray(rows, dtype=np.float64)
    return a[:, 0], np.stack([tum_to_pose(r[1:8]) for r in a])


class Baseline:
    """A loaded (or new) baseline. ``recordings[name]`` holds ``metrics``, ``config_hash``, ``trajectory``
    (TUM rows), ``map`` (encoded sampled points), ``software``, ``machine`` and ``updated``."""

    def __init__(self, doc: dict[str, Any] | None = None, path: Path | None = None) -> None:
        self.doc: dict[str, Any] = doc or {"format": FORMAT, "recordings": {}}
        self.path = path

    @property
    def recordings(self) -> dict[str, Any]:
        return self.doc.setdefault("recordings", {})

    def entry(self, name: str) -> dict[str, Any] | None:
        return self.recordings.get(name)

    @staticmethod
    def load(path: str | Path) -> Baseline:
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
        except OSError as e:
            raise BaselineError(f"cannot read baseline {p}: {e.strerror or e}") from None
        except json.JSONDecodeError as e:
            raise BaselineError(f"baseline {p} is not valid JSON: {e}") from None
        if not isinstance(doc, dict) or "recordings" not in doc:
            raise BaselineError(f"{p} is not a profusion regression baseline (no 'recordings')")
        if doc.get("format", FORMAT) > FORMAT:
            raise BaselineError(f"baseline {p} has format {doc.get('format')}; this version reads up to {FORMAT}")
        return Baseline(doc, p)

    @staticmethod
    def load_or_empty(path: str | Path | None) -> Baseline:
        if path is None or not Path(path).exists():
            return Baseline(path=Path(path) if path else None)
        return Baseline.load(path)

    def save(self, path: str | Path) -> Path | None:
        """Write atomically; an existing file is kept as ``NAME.prev.json`` (returned)."""
        p = Path(path)
        prev = None
        if p.is_file():
            prev = p.with_name(p.stem + ".prev" + (p.suffix or ".json"))
            atomic_write(prev, p.read_bytes())
        atomic_write(p, json.dumps(self.doc, indent=1, sort_keys=False) + "\n")
        self.path = p
        return prev

    def update(self, suite: str, outcomes: list[dict[str, Any]], results: dict[str, dict[str, Any]]) -> list[str]:
        """Take the new measurements of every recording that ran; an errored recording keeps its old entry.
        Returns the names updated."""
        from profusion_live.regress.metrics import encode_points

        sw, mach = software_info(), machine_info()
        self.doc.update(format=FORMAT, suite=suite, software=sw, machine=mach,
                        updated=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        names = []
        for o in outcomes:
            res = results.get(o["name"])
            if o["status"] == "error" or res is None or res.get("status") != "ok":
                continue
            e: dict[str, Any] = {
                # the run's own measurements; drift and map quality are relative to a baseline, not stored
                "metrics": {k: v for k, v in o["metrics"].items()
                            if not k.startswith(("_", "drift", "completeness", "accuracy"))},
                "config_hash": o["config_hash"],
                "frames": int(res["report"].get("frames", 0)),
                "has_groundtruth": o["has_groundtruth"],
                "kernel_backend": res["report"].get("kernel_backend"),
                "trajectory": trajectory_rows(res["timestamps"], res["poses"]),
                "software": sw, "machine": mach, "updated": self.doc["updated"],
            }
            if res.get("map") is not None:
                e["map"] = encode_points(res["map"])
            self.recordings[o["name"]] = e
            names.append(o["name"])
        return names
