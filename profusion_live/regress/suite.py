"""Regression suites: a folder of recordings, or a YAML manifest listing them with per-recording options.

A **folder suite** is every MCAP recording (``*.mcap``), ROS 2 bag folder and dataset folder (layout detected
as ``profusion reconstruct`` does) directly inside the folder, in name order, with default options.

A **manifest** (``suite.yaml``)::

    name: scans-2026                # default: the file's stem
    defaults:                       # applied to every recording (each key can be overridden per recording)
      config:                       # config sections over the packaged defaults (or a path to a YAML file)
        volume: {voxel_size: 0.02}
      tolerances:                   # per metric: abs / rel (allowed change vs the baseline), max / min (hard limits)
        ate_cm: {abs: 0.5, rel: 0.25}
        fps: {judge: false}
    recordings:
      - path: office.mcap           # relative to the manifest
        stride: 2                   # data options: stride, drop, seed, max_frames, depth_scale, intrinsics(_scale)
        drop: 0.2
        live: true                  # through the threaded live pipeline (``profusion replay --live``)
      - path: lab_folder
        name: lab                   # default: the file / folder name without extension
        groundtruth: lab_gt.txt     # TUM file; default: the recording's own ground truth; false: ignore it
        config: {tracking: {iterations: 10}}
        tolerances: {drift_cm: {abs: 2.0}}

Unknown keys are errors (one clear line), so a typo never silently drops an option.
"""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from profusion_live.errors import ProfusionError

__all__ = ["DATA_KEYS", "RecordingSpec", "Suite", "SuiteError", "load_suite"]

DATA_KEYS = ("stride", "drop", "seed", "max_frames", "depth_scale", "intrinsics", "intrinsics_scale")
_ENTRY_KEYS = {"path", "name", "config", "tolerances", "groundtruth", "live", *DATA_KEYS}
_TOP_KEYS = {"name", "defaults", "recordings"}


class SuiteError(ProfusionError):
    """A regression suite (folder or manifest) is missing, malformed or lists a missing recording."""


@dataclass(frozen=True)
class RecordingSpec:
    """One recording of a suite and how to replay it."""

    name: str
    path: Path
    kind: str
    """'mcap' (a recording), 'rosbag' (a ROS 2 bag folder) or 'folder' (a dataset folder)."""
    data: dict[str, Any] = field(default_factory=dict)
    """Data options (stride, drop, seed, max_frames, depth_scale, intrinsics); unset ones are absent."""
    config: dict[str, Any] = field(default_factory=dict)
    """Config sections (volume / tracking / data) applied over the defaults (and over ``config_file``)."""
    config_file: Path | None = None
    tolerances: dict[str, dict[str, Any]] = field(default_factory=dict)
    groundtruth: Path | Literal[False] | None = None
    """None: the recording's own ground truth (if any); a path: a TUM file; False: ignore ground truth."""
    live: bool = False


@dataclass(frozen=True)
class Suite:
    name: str
    source: Path
    recordings: tuple[RecordingSpec, ...]

    def select(self, names: list[str] | None) -> Suite:
        """The suite restricted to ``names`` (error on an unknown name)."""
        if not names:
            return self
        known = {r.name for r in self.recordings}
        bad = [n for n in names if n not in known]
        if bad:
            raise SuiteError(f"no recording named {', '.join(bad)} in suite {self.name} "
                             f"(have: {', '.join(sorted(known))})")
        return Suite(self.name, self.source, tuple(r for r in self.recordings if r.name in names))


def _kind(path: Path) -> str | None:
    """'mcap', 'rosbag' (a ROS 2 bag folder), 'folder' (a dataset folder) or None (not a recording)."""
    from profusion_live.capture.replay import is_recording
    from profusion_live.capture.rosbag import is_rosbag

    if path.is_file():
        return "mcap" if (path.suffix == ".mcap" or is_recording(path)) else None
    if is_rosbag(path):
        return "rosbag"
    if path.is_dir():
        from profusion_live.datasets.registry import detect_layout
        from profusion_live.errors import DatasetError

        try:
            detect_layout(path)
        except DatasetError:
            return None
        return "folder"
    return None


def _safe_name(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("._") or "recording"


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of two dicts (``b`` wins)."""
    out = copy.deepcopy(a)
    for k, v in (b or {}).items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _folder_suite(folder: Path) -> Suite:
    recs = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        k = _kind(p)
        if k is None:
            continue
        recs.append(RecordingSpec(name=_safe_name(p.stem if k == "mcap" else p.name), path=p.resolve(), kind=k))
    if not recs:
        raise SuiteError(f"suite folder {folder} holds no recording (*.mcap) and no dataset folder")
    return Suite(_safe_name(folder.name), folder.resolve(), tuple(_unique(recs, folder)))


def _unique(recs: list[RecordingSpec], where: Path) -> list[RecordingSpec]:
    seen: dict[str, Path] = {}
    for r in recs:
        if r.name in seen:
            raise SuiteError(f"{where}: two recordings are named {r.name!r} ({seen[r.name]} and {r.path}); "
                             f"give one a 'name:'")
        seen[r.name] = r.path
    return recs


def _check_tolerances(tol: Any, where: str) -> dict[str, dict[str, Any]]:
    from profusion_live.regress.metrics import METRICS, TOLERANCE_KEYS

    if tol is None:
        return {}
    if not isinstance(tol, dict):
        raise SuiteError(f"{where}: tolerances must be a mapping metric -> {{abs, rel, max, min, judge}}")
    for m, spec in tol.items():
        if m not in METRICS:
            raise SuiteError(f"{where}: unknown metric {m!r} in tolerances (known: {', '.join(METRICS)})")
        if not isinstance(spec, dict) or set(spec) - TOLERANCE_KEYS:
            raise SuiteError(f"{where}: tolerance of {m} must be a mapping with keys among "
                             f"{', '.join(sorted(TOLERANCE_KEYS))}, got {spec!r}")
        for k, v in spec.items():
            if k == "judge":
                if not isinstance(v, bool):
                    raise SuiteError(f"{where}: {m}.judge must be true or false, got {v!r}")
            elif v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v)):
                raise SuiteError(f"{where}: {m}.{k} must be a number, got {v!r}")
            elif k in ("abs", "rel") and v is not None and v < 0:
                raise SuiteError(f"{where}: {m}.{k} must be >= 0, got {v}")
    return tol


def _entry(raw: Any, defaults: dict[str, Any], base: Path, i: int) -> RecordingSpec:
    where = f"recording #{i + 1}"
    if isinstance(raw, str):
        raw = {"path": raw}
    if not isinstance(raw, dict):
        raise SuiteError(f"{where}: expected a path or a mapping, got {raw!r}")
    bad = set(raw) - _ENTRY_KEYS
    if bad:
        raise SuiteError(f"{where}: unknown key(s) {sorted(bad)} (known: {', '.join(sorted(_ENTRY_KEYS))})")
    if "path" not in raw:
        raise SuiteError(f"{where}: missing 'path'")
    e = _merge(defaults, raw)
    path = (base / str(e["path"])).expanduser()
    kind = _kind(path)
    if kind is None:
        what = "does not exist" if not path.exists() else "is neither an MCAP recording nor a dataset folder"
        raise SuiteError(f"{where}: {path} {what}")
    name = _safe_name(str(e.get("name") or (path.stem if kind == "mcap" else path.name)))
    where = f"recording {name}"
    cfg = e.get("config") or {}
    cfg_file = None
    if isinstance(cfg, str):
        cfg_file = (base / cfg).expanduser()
        if not cfg_file.is_file():
            raise SuiteError(f"{where}: config file {cfg_file} not found")
        cfg = {}
    elif not isinstance(cfg, dict):
        raise SuiteError(f"{where}: config must be a mapping of sections or a YAML file path")
    data = {k: e[k] for k in DATA_KEYS if e.get(k) is not None}
    if "intrinsics" in data:  # a profile path relative to the manifest, or a profile name from calib/
        cand = base / str(data["intrinsics"])
        if cand.is_file():
            data["intrinsics"] = str(cand.resolve())
    gt = e.get("groundtruth")
    if gt is True:
        gt = None
    elif gt is not None and gt is not False:
        gt = (base / str(gt)).expanduser()
        if not gt.is_file():
            raise SuiteError(f"{where}: ground-truth file {gt} not found")
    live = e.get("live", False)
    if not isinstance(live, bool):
        raise SuiteError(f"{where}: live must be true or false, got {live!r}")
    return RecordingSpec(name=name, path=path.resolve(), kind=kind, data=data, config=cfg, config_file=cfg_file,
                         tolerances=_check_tolerances(e.get("tolerances"), where), groundtruth=gt, live=live)


def _manifest_suite(path: Path) -> Suite:
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SuiteError(f"suite manifest {path} is not valid YAML: {e}") from None
    except OSError as e:
        raise SuiteError(f"cannot read suite manifest {path}: {e.strerror or e}") from None
    if not isinstance(doc, dict):
        raise SuiteError(f"suite manifest {path}: expected a mapping with 'recordings:'")
    bad = set(doc) - _TOP_KEYS
    if bad:
        raise SuiteError(f"suite manifest {path}: unknown key(s) {sorted(bad)} (known: {', '.join(sorted(_TOP_KEYS))})")
    defaults = doc.get("defaults") or {}
    if not isinstance(defaults, dict) or set(defaults) - (_ENTRY_KEYS - {"path", "name"}):
        raise SuiteError(f"suite manifest {path}: 'defaults' takes the per-recording keys except path and name")
    _check_tolerances(defaults.get("tolerances"), f"{path}: defaults")
    entries = doc.get("recordings")
    if not isinstance(entries, list) or not entries:
        raise SuiteError(f"suite manifest {path}: 'recordings' must be a non-empty list")
    base = path.parent
    recs = [_entry(raw, defaults, base, i) for i, raw in enumerate(entries)]
    return Suite(_safe_name(str(doc.get("name") or path.stem)), path.resolve(), tuple(_unique(recs, path)))


def load_suite(path: str | Path) -> Suite:
    """A suite from a folder of recordings or a YAML manifest (see the module docstring)."""
    p = Path(path).expanduser()
    if not p.exists():
        raise SuiteError(f"suite {p} does not exist (a folder of recordings or a YAML manifest)")
    if p.is_dir():
        if _kind(p) == "folder":  # a single dataset folder is a suite of one
            return Suite(_safe_name(p.name), p.resolve(), (RecordingSpec(_safe_name(p.name), p.resolve(), "folder"),))
        return _folder_suite(p)
    if p.suffix.lower() in (".yaml", ".yml"):
        return _manifest_suite(p)
    if _kind(p) == "mcap":
        return Suite(_safe_name(p.stem), p.resolve(), (RecordingSpec(_safe_name(p.stem), p.resolve(), "mcap"),))
    raise SuiteError(f"suite {p} is neither a folder, a YAML manifest nor an MCAP recording")
