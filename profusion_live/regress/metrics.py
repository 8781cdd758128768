"""What a regression run measures per recording, and how a measurement is judged against the baseline.

Metrics (``METRICS``): trajectory error against ground truth (ATE, orientation, RPE) where the recording
has it, otherwise drift against the baseline's trajectory (SE(3)-aligned ATE between the two runs);
tracked / failed / LOST frame counts; FPS; and map quality against points sampled from the baseline's
mesh (completeness and accuracy at 2 and 5 cm, mean accuracy).

Verdicts: a metric regresses when it moves in its bad direction by more than its tolerance,
``max(abs, rel * |baseline|)`` (as ``pytest.approx`` combines them), or crosses a hard ``max`` / ``min``
limit. ``judge: false`` reports a metric without judging it. FPS is not judged when the baseline was
measured on another machine.
"""
from __future__ import annotations

import base64
import math
import zlib
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = [
    "METRICS",
    "TOLERANCE_KEYS",
    "Check",
    "Metric",
    "decode_points",
    "drift",
    "encode_points",
    "judge",
    "map_quality",
    "metrics_from_report",
    "sample_map",
    "tolerance_for",
]

TOLERANCE_KEYS = frozenset({"abs", "rel", "max", "min", "judge"})


@dataclass(frozen=True)
class Metric:
    name: str
    unit: str
    better: str
    """'lower' or 'higher'."""
    abs: float
    rel: float
    label: str
    judge: bool = True


METRICS: dict[str, Metric] = {m.name: m for m in (
    Metric("ate_cm", "cm", "lower", 0.5, 0.25, "ATE-RMSE vs ground truth"),
    Metric("rot_deg", "deg", "lower", 0.25, 0.25, "orientation RMSE vs ground truth"),
    Metric("rpe_trans_cm", "cm", "lower", 0.3, 0.25, "RPE translation, median"),
    Metric("rpe_rot_deg", "deg", "lower", 0.2, 0.25, "RPE rotation, median"),
    Metric("drift_cm", "cm", "lower", 1.0, 0.0, "drift vs baseline trajectory (SE(3)-aligned RMSE)"),
    Metric("drift_rot_deg", "deg", "lower", 0.5, 0.0, "orientation drift vs baseline trajectory"),
    Metric("tracked", "frames", "higher", 1, 0.05, "frames tracked"),
    Metric("failed", "frames", "lower", 1, 0.05, "frames RO failed on"),
    Metric("lost", "frames", "lower", 1, 0.05, "frames in LOST state"),
    Metric("fps", "FPS", "higher", 0.0, 0.5, "frames per second end to end"),
    Metric("completeness_2cm", "share", "higher", 0.05, 0.0, "baseline map within 2 cm of the new map"),
    Metric("completeness_5cm", "share", "higher", 0.03, 0.0, "baseline map within 5 cm of the new map"),
    Metric("accuracy_2cm", "share", "higher", 0.05, 0.0, "new map within 2 cm of the baseline map"),
    Metric("accuracy_5cm", "share", "higher", 0.03, 0.0, "new map within 5 cm of the baseline map"),
    Metric("accuracy_mean_cm", "cm", "lower", 0.5, 0.25, "mean distance of the new map to the baseline map"),
)}
GT_METRICS = ("ate_cm", "rot_deg", "rpe_trans_cm", "rpe_rot_deg")
DRIFT_METRICS = ("drift_cm", "drift_rot_deg")
MAP_METRICS = ("completeness_2cm", "completeness_5cm", "accuracy_2cm", "accuracy_5cm", "accuracy_mean_cm")
TIMING_METRICS = ("fps",)


@dataclass
class Check:
    """One metric of one recording, judged."""

    metric: str
    value: float | None
    baseline: float | None
    limit: float | None
    """The worst value still accepted (None: nothing to judge against)."""
    status: str
    """'pass', 'fail' (regression), 'info' (not judged) or 'new' (no baseline value)."""
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        m = METRICS[self.metric]
        s = f"{self.metric} {_fmt(self.value)} {m.unit}"
        if self.baseline is not None:
            s += f" (baseline {_fmt(self.baseline)}"
            if self.limit is not None:
                s += f", limit {'<=' if m.better == 'lower' else '>='} {_fmt(self.limit)}"
            s += ")"
        elif self.limit is not None:
            s += f" (limit {'<=' if m.better == 'lower' else '>='} {_fmt(self.limit)})"
        return s + (f" [{self.note}]" if self.note else "")


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) >= 10):
        return f"{int(v)}"
    return f"{v:.4g}"


def tolerance_for(metric: str, overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The tolerance of ``metric``: the defaults of :data:`METRICS` updated by ``overrides[metric]``."""
    m = METRICS[metric]
    t: dict[str, Any] = {"abs": m.abs, "rel": m.rel, "max": None, "min": None, "judge": m.judge}
    t.update((overrides or {}).get(metric, {}))
    return t


def judge(metric: str, value: float | None, baseline: float | None, tol: dict[str, Any], note: str = "") -> Check:
    """Judge one value; see the module docstring for the rule."""
    m = METRICS[metric]
    lower = m.better == "lower"
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        bad = baseline is not None and tol.get("judge", True)
        return Check(metric, value, baseline, None, "fail" if bad else "info",
                     note or ("no value (the baseline had one)" if bad else "no value"))
    limits = []
    if baseline is not None and math.isfinite(baseline):
        allowed = max(float(tol.get("abs") or 0.0), float(tol.get("rel") or 0.0) * abs(baseline))
        limits.append(baseline + allowed if lower else baseline - allowed)
    hard = tol.get("max") if lower else tol.get("min")
    if hard is not None:
        limits.append(float(hard))
    limit = (min(limits) if lower else max(limits)) if limits else None
    if not tol.get("judge", True):
        return Check(metric, value, baseline, limit, "info", note or "not judged")
    if limit is None:
        return Check(metric, value, baseline, None, "new", note or "no baseline value")
    ok = value <= limit + 1e-12 if lower else value >= limit - 1e-12
    return Check(metric, value, baseline, limit, "pass" if ok else "fail", note)


def metrics_from_report(rep: dict[str, Any]) -> dict[str, float]:
    """The run's own metrics from its ``report.json`` (ground-truth errors only where it has them)."""
    out: dict[str, float] = {
        "tracked": int(rep.get("tracked", 0)),
        "failed": int(rep.get("failed", 0)),
        "lost": int(rep.get("quality_counts", {}).get("LOST", rep.get("lost", 0))),
        "fps": float(rep.get("fps", 0.0)),
    }
    a, r = rep.get("ate") or {}, rep.get("rpe") or {}
    if "rmse_cm" in a:
        out["ate_cm"] = float(a["rmse_cm"])
        out["rot_deg"] = float(a["rot_rmse_deg"])
    if "trans_median_cm" in r:
        out["rpe_trans_cm"] = float(r["trans_median_cm"])
        out["rpe_rot_deg"] = float(r["rot_median_deg"])
    return out


def drift(t: np.ndarray, poses: np.ndarray, base_t: np.ndarray, base_poses: np.ndarray) -> dict[str, Any]:
    """The new trajectory against the baseline's one, SE(3)-aligned: ``drift_cm``, ``drift_rot_deg`` and the
    4x4 alignment (for the overlay plot). Frames are matched by timestamp (within 1 ms)."""
    from profusion_live.eval.trajectory import ate

    a = ate(t, poses, base_t, base_poses, max_diff=1e-3, align="se3")
    return {"drift_cm": round(a.rmse_m * 100, 4), "drift_rot_deg": round(a.rot_rmse_rotalign_deg, 4),
            "alignment": a.alignment, "matched": a.n_matched}


# --------------------------------------------------------------------------------------------- map quality

def sample_map(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, n_points: int = 10000,
               seed: int = 0) -> dict[str, Any]:
    """Area-uniform points of a mesh (as :func:`profusion_live.eval.reconstruction.sample_points` draws them)
    with the normal of the face each lies on, the colour interpolated there, and the mean spacing."""
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]) if len(F) else np.zeros((0, 3))
    area2 = np.linalg.norm(fn, axis=1)
    total = float(area2.sum())
    if len(V) == 0 or len(F) == 0 or not np.isfinite(total) or total <= 0:
        return {"points": np.zeros((0, 3), np.float32), "normals": np.zeros((0, 3), np.float32),
                "colors": np.zeros((0, 3), np.uint8), "spacing": 0.0, "area": 0.0}
    rng = np.random.default_rng(seed)
    n = int(n_points)
    fi = rng.choice(len(F), size=n, p=area2 / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], 1)
    tri = F[fi]
    P = np.einsum("nk,nkj->nj", w, V[tri])
    N = fn[fi] / np.maximum(area2[fi], 1e-30)[:, None]
    if colors is None:
        C = np.full((n, 3), 180, np.uint8)
    else:
        Cv = np.asarray(colors, np.float64).reshape(-1, 3)
        C = np.clip(np.rint(np.einsum("nk,nkj->nj", w, Cv[tri])), 0, 255).astype(np.uint8)
    area = 0.5 * total
    return {"points": P.astype(np.float32), "normals": N.astype(np.float32), "colors": C,
            "spacing": math.sqrt(area / max(1, n)), "area": area}


def encode_points(m: dict[str, Any]) -> dict[str, Any]:
    """JSON form of a :func:`sample_map` result: points in float32, normals in int8, colours uint8, zlib + base64."""
    def b64(a: np.ndarray) -> str:
        return base64.b64encode(zlib.compress(np.ascontiguousarray(a).tobytes(), 6)).decode("ascii")

    n8 = np.clip(np.rint(np.asarray(m["normals"]) * 127), -127, 127).astype(np.int8)
    return {"n": len(m["points"]), "spacing": float(m["spacing"]), "area": float(m["area"]),
            "points_f32": b64(np.asarray(m["points"], "<f4")), "normals_i8": b64(n8),
            "colors_u8": b64(np.asarray(m["colors"], np.uint8))}


def decode_points(d: dict[str, Any]) -> dict[str, Any]:
    def unb(s: str, dt: Any) -> np.ndarray:
        return np.frombuffer(zlib.decompress(base64.b64decode(s)), dtype=dt).reshape(-1, 3)

    n = unb(d["normals_i8"], np.int8).astype(np.float32) / 127.0
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
    return {"points": unb(d["points_f32"], "<f4"), "normals": n, "colors": unb(d["colors_u8"], np.uint8),
            "spacing": float(d["spacing"]), "area": float(d["area"])}


def _surface_distance(q: np.ndarray, ref: dict[str, Any], k: int = 8) -> np.ndarray:
    """Distance of points ``q`` to the surface that the sampled points of ``ref`` stand for: each sample is a
    disc of radius ``spacing`` in its tangent plane (so equal surfaces sampled differently are ~0 apart and a
    hole wider than the spacing is not bridged)."""
    from scipy.spatial import cKDTree

    P = np.asarray(ref["points"], np.float64)
    if len(P) == 0:
        return np.full(len(q), np.inf)
    N = np.asarray(ref["normals"], np.float64)
    r = float(ref["spacing"])
    kk = min(k, len(P))
    _, idx = cKDTree(P).query(q, k=kk)
    idx = idx.reshape(len(q), kk)
    d = q[:, None, :] - P[idx]
    dn = np.einsum("nkj,nkj->nk", d, N[idx])
    dt = np.sqrt(np.maximum(np.einsum("nkj,nkj->nk", d, d) - dn ** 2, 0.0))
    return np.sqrt(dn ** 2 + np.maximum(dt - r, 0.0) ** 2).min(axis=1)


def map_quality(now: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """Completeness (share of baseline points within 2 / 5 cm of the new map), accuracy (share of new points
    within 2 / 5 cm of the baseline map) and the mean accuracy in cm; plus the per-point distances of the new
    map (for the picture)."""
    if len(base["points"]) == 0:
        return {}
    qn = np.asarray(now["points"], np.float64)
    if len(qn) == 0:
        return {"completeness_2cm": 0.0, "completeness_5cm": 0.0, "accuracy_2cm": 0.0, "accuracy_5cm": 0.0,
                "accuracy_mean_cm": float("inf"), "_dist_now": np.zeros(0)}
    d_base = _surface_distance(np.asarray(base["points"], np.float64), now)
    d_now = _surface_distance(qn, base)
    return {"completeness_2cm": round(float(np.mean(d_base <= 0.02)), 4),
            "completeness_5cm": round(float(np.mean(d_base <= 0.05)), 4),
            "accuracy_2cm": round(float(np.mean(d_now <= 0.02)), 4),
            "accuracy_5cm": round(float(np.mean(d_now <= 0.05)), 4),
            "accuracy_mean_cm": round(float(np.mean(d_now) * 100), 4),
            "_dist_now": d_now}
