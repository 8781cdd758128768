"""TUM trajectories, timestamp association, ATE and RPE (TUM ``evaluate_ate`` / ``evaluate_rpe`` conventions).

Poses are 4x4 ``T_world_cam`` (camera-to-world), metres. ATE aligns the estimate onto the ground truth
with a rigid (SE(3), Umeyama/Horn) fit of the associated positions, as ``evo_ape tum -a`` does, and also
reports the orientation error of the aligned poses: on near-pure-rotation sequences (TUM fr1_rpy) the
translation ATE alone says little (METHOD.md §6).
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.errors import DatasetError
from profusion_live.geometry.se3 import inv_se3, pose_to_tum, rotation_angle, tum_to_pose, umeyama
from profusion_live.util import atomic_write

log = logging.getLogger(__name__)

__all__ = [
    "TrajectoryError", "AteResult", "RpeResult", "read_tum", "write_tum", "associate", "ate", "rpe",
    "evaluate_files", "format_report", "interpolate_poses", "time_offset_scan",
]


class TrajectoryError(DatasetError):
    """A trajectory file is malformed, or two trajectories cannot be evaluated against each other."""


# ----------------------------------------------------------------------------------------------- I/O

def read_tum(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory ``t tx ty tz qx qy qz qw`` per line.

    Lines starting with ``#`` and blank lines are skipped; fields may be separated by any whitespace
    (spaces, tabs) or commas. Returns timestamps ``[N]`` float64 and poses ``[N,4,4]`` float64.
    Raises :class:`TrajectoryError` with the file and line number on a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise TrajectoryError(f"cannot read trajectory {path}: {e.strerror or e}") from e
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise TrajectoryError(
                f"{path}:{lineno}: expected 8 values 't tx ty tz qx qy qz qw', got {len(fields)}: {line[:80]!r}")
        try:
            vals = np.array([float(f) for f in fields], dtype=np.float64)
        except ValueError:
            raise TrajectoryError(f"{path}:{lineno}: non-numeric value in {line[:80]!r}") from None
        if not np.all(np.isfinite(vals)):
            raise TrajectoryError(f"{path}:{lineno}: non-finite value in {line[:80]!r}")
        qn = float(np.linalg.norm(vals[4:8]))
        if qn < 1e-6:
            raise TrajectoryError(f"{path}:{lineno}: zero quaternion in {line[:80]!r}")
        stamps.append(vals[0])
        poses.append(tum_to_pose(vals[1:8]))
    if not stamps:
        return np.zeros(0), np.zeros((0, 4, 4))
    t = np.asarray(stamps)
    P = np.stack(poses)
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, P = t[order], P[order]
    return t, P


def write_tum(path: str | os.PathLike[str], timestamps: np.ndarray, poses: np.ndarray,
              header: str | None = None) -> None:
    """Write a TUM trajectory atomically (temp file in the same folder, then ``os.replace``).

    Timestamps get 6 decimals, translations and quaternions 7 (readable by evo and TUM's scripts).
    """
    path = Path(path)
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(t) != len(P):
        raise ValueError(f"write_tum: {len(t)} timestamps but {len(P)} poses")
    lines: list[str] = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    for ti, Ti in zip(t, P):
        v = pose_to_tum(Ti)
        lines.append(f"{ti:.6f} " + " ".join(f"{x:.7f}" for x in v))
    data = "\n".join(lines) + ("\n" if lines else "")
    atomic_write(path, data)


# --------------------------------------------------------------------------------------- association

def associate(t_est: np.ndarray, t_gt: np.ndarray, max_diff: float = 0.02,
              offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Associate two timestamp lists as TUM's ``associate.py`` does.

    Every pair with ``|t_est - (t_gt + offset)| < max_diff`` is a candidate; candidates are taken
    greedily by increasing difference, each stamp used at most once. Returns index arrays
    ``(idx_est, idx_gt)`` sorted by estimate time.
    """
    a = np.asarray(t_est, dtype=np.float64).reshape(-1)
    b = np.asarray(t_gt, dtype=np.float64).reshape(-1) + offset
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ob = np.argsort(b, kind="stable")
    bs = b[ob]
    lo = np.searchsorted(bs, a - max_diff, side="left")
    hi = np.searchsorted(bs, a + max_diff, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(a)), counts)
    rank = np.arange(len(ia)) - np.repeat(np.cumsum(counts) - counts, counts)  # position within a's window
    ib = ob[np.repeat(lo, counts) + rank]
    diff = np.abs(a[ia] - b[ib])
    keep = diff < max_diff
    ia, ib, diff = ia[keep], ib[keep], diff[keep]
    # same order as sorting (diff, a, b) tuples in associate.py
    order = np.lexsort((b[ib], a[ia], diff))
    used_a = np.zeros(len(a), dtype=bool)
    used_b = np.zeros(len(b), dtype=bool)
    out_a: list[int] = []
    out_b: list[int] = []
    for k in order:
        i, j = ia[k], ib[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            out_a.append(int(i))
            out_b.append(int(j))
    ra = np.asarray(out_a, dtype=np.int64)
    rb = np.asarray(out_b, dtype=np.int64)
    srt = np.lexsort((rb, a[ra])) if len(ra) else np.zeros(0, dtype=np.int64)
    return ra[srt], rb[srt]


# ---------------------------------------------------------------------------------------------- ATE

@dataclass
class AteResult:
    """Absolute trajectory error after aligning the estimate onto the ground truth."""

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    rot_rmse_deg: float
    """RMSE of the angle of ``R_gt^T R_aligned_est`` (degrees)."""
    n_matched: int
    alignment: np.ndarray
    """4x4 ``T_gtworld_estworld`` applied to the estimate (identity for ``align="none"``)."""
    scale: float = 1.0
    rot_rmse_rotalign_deg: float = float("nan")
    """Orientation RMSE after a rotation-only alignment fitted to the orientations themselves: well
    posed when the camera barely translates (the position fit then leaves the rotation ill-determined)."""
    trans_errors_m: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rot_errors_deg: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    idx_est: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    idx_gt: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)


def _check_traj(name: str, t: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) != len(t):
        raise ValueError(f"{name}: need N timestamps and Nx4x4 poses, got {t.shape} and {P.shape}")
    return t, P


def ate(est_t: np.ndarray, est_poses: np.ndarray, gt_t: np.ndarray, gt_poses: np.ndarray,
        max_diff: float = 0.02, align: str = "se3") -> AteResult:
    """ATE of ``est`` against ``gt``; ``align`` is ``"se3"`` (default), ``"sim3"`` or ``"none"``."""
    est_t, est_poses = _check_traj("estimate", est_t, est_poses)
    gt_t, gt_poses = _check_traj("ground truth", gt_t, gt_poses)
    ie, ig = associate(est_t, gt_t, max_diff)
    if len(ie) < 3:
        raise TrajectoryError(
            f"only {len(ie)} estimated poses match ground-truth timestamps within {max_diff} s "
            f"(estimate {len(est_t)} poses, ground truth {len(gt_t)}); need at least 3 for ATE")
    E = est_poses[ie]
    G = gt_poses[ig]
    if align == "none":
        T, s = np.eye(4), 1.0
    elif align in ("se3", "sim3"):
        T, s = umeyama(E[:, :3, 3], G[:, :3, 3], with_scale=(align == "sim3"))
    else:
        raise ValueError(f"align must be 'se3', 'sim3' or 'none', got {align!r}")
    R, t = T[:3, :3], T[:3, 3]
    p_al = s * (E[:, :3, 3] @ R.T) + t
    terr = np.linalg.norm(p_al - G[:, :3, 3], axis=1)
    R_al = np.einsum("ij,njk->nik", R, E[:, :3, :3])
    rerr = np.degrees(rotation_angle(np.einsum("nji,njk->nik", G[:, :3, :3], R_al)))
    A = T.copy()
    A[:3, :3] *= s
    # chordal L2 rotation fit R_o = argmin sum ||R_gt - R_o R_est||_F (SVD of sum R_gt R_est^T)
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", G[:, :3, :3], E[:, :3, :3]))
    Ro = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    rerr_o = np.degrees(rotation_angle(np.einsum("nji,jk,nkl->nil", G[:, :3, :3], Ro, E[:, :3, :3])))
    return AteResult(
        rmse_m=float(np.sqrt(np.mean(terr ** 2))), mean_m=float(terr.mean()),
        median_m=float(np.median(terr)), max_m=float(terr.max()),
        rot_rmse_deg=float(np.sqrt(np.mean(rerr ** 2))), n_matched=len(ie), alignment=A, scale=float(s),
        rot_rmse_rotalign_deg=float(np.sqrt(np.mean(rerr_o ** 2))),
        trans_errors_m=terr, rot_errors_deg=rerr, idx_est=ie, idx_gt=ig,
    )


# ---------------------------------------------------------------------------------------------- RPE

def _stats(x: np.ndarray) -> dict[str, float]:
    return {
        "rmse": float(np.sqrt(np.mean(x ** 2))), "mean": float(np.mean(x)), "median": float(np.median(x)),
        "min": float(np.min(x)), "max": float(np.max(x)),
    }


@dataclass
class RpeResult:
    """Relative pose error between matched frames ``delta`` apart (translation cm, rotation deg)."""

    trans_rmse_cm: float
    trans_mean_cm: float
    trans_median_cm: float
    trans_min_cm: float
    trans_max_cm: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_min_deg: float
    rot_max_deg: float
    n_pairs: int
    delta: int = 1
    trans_errors_cm: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    rot_errors_deg: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def rpe(est_t: np.ndarray, est_poses: np.ndarray, gt_t: np.ndarray, gt_poses: np.ndarray,
        max_diff: float = 0.02, delta: int = 1) -> RpeResult:
    """RPE over matched frames ``i`` and ``i + delta`` (in matched order).

    Error of each pair: ``inv(inv(gt_i) @ gt_j) @ (inv(est_i) @ est_j)``; its translation norm (cm)
    and rotation angle (deg). No alignment is needed: relative motions are frame-independent.
    """
    est_t, est_poses = _check_traj("estimate", est_t, est_poses)
    gt_t, gt_poses = _check_traj("ground truth", gt_t, gt_poses)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    ie, ig = associate(est_t, gt_t, max_diff)
    if len(ie) <= delta:
        raise TrajectoryError(
            f"only {len(ie)} estimated poses match ground-truth timestamps within {max_diff} s; "
            f"need more than {delta} for RPE")
    E = est_poses[ie]
    G = gt_poses[ig]
    dE = inv_se3(E[:-delta]) @ E[delta:]
    dG = inv_se3(G[:-delta]) @ G[delta:]
    err = inv_se3(dG) @ dE
    tr = np.linalg.norm(err[:, :3, 3], axis=1) * 100.0
    rot = np.degrees(rotation_angle(err[:, :3, :3]))
    ts, rs = _stats(tr), _stats(rot)
    return RpeResult(
        trans_rmse_cm=ts["rmse"], trans_mean_cm=ts["mean"], trans_median_cm=ts["median"],
        trans_min_cm=ts["min"], trans_max_cm=ts["max"],
        rot_rmse_deg=rs["rmse"], rot_mean_deg=rs["mean"], rot_median_deg=rs["median"],
        rot_min_deg=rs["min"], rot_max_deg=rs["max"],
        n_pairs=len(tr), delta=int(delta), trans_errors_cm=tr, rot_errors_deg=rot,
    )


# ------------------------------------------------------------------------------------- time offset

def interpolate_poses(t_query: np.ndarray, t: np.ndarray, poses: np.ndarray,
                      max_gap: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``t_query`` interpolated in a timed trajectory (positions linearly, rotations by SLERP).

    Returns ``(ok, P)``: ``ok`` marks the query times inside the trajectory whose bracketing samples are at
    most ``max_gap`` seconds apart (no interpolation across gaps); ``P`` holds their poses (``ok.sum()`` x 4x4).
    """
    from scipy.spatial.transform import Rotation

    tq = np.asarray(t_query, dtype=np.float64).reshape(-1)
    t, poses = _check_traj("trajectory", t, poses)
    order = np.argsort(t, kind="stable")
    t, poses = t[order], poses[order]
    if len(t) < 2:
        return np.zeros(len(tq), dtype=bool), np.zeros((0, 4, 4))
    j = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)  # t[j-1] <= tq < t[j]
    t0, t1 = t[j - 1], t[j]
    ok = (tq >= t[0]) & (tq <= t[-1]) & (t1 - t0 <= max_gap) & (t1 > t0)
    j, t0, t1, q = j[ok], t0[ok], t1[ok], tq[ok]
    a = ((q - t0) / (t1 - t0))[:, None]
    P = np.tile(np.eye(4), (len(q), 1, 1))
    P[:, :3, 3] = (1 - a) * poses[j - 1, :3, 3] + a * poses[j, :3, 3]
    r0 = Rotation.from_matrix(poses[j - 1, :3, :3])
    rel = (r0.inv() * Rotation.from_matrix(poses[j, :3, :3])).as_rotvec()
    P[:, :3, :3] = (r0 * Rotation.from_rotvec(rel * a)).as_matrix()
    return ok, P


def time_offset_scan(est_t: np.ndarray, est_poses: np.ndarray, gt_t: np.ndarray, gt_poses: np.ndarray,
                     max_offset: float = 0.05, step: float = 0.005) -> dict[str, Any]:
    """ATE and orientation error with the estimate's clock shifted by each offset in ``[-max_offset, max_offset]``.

    The ground truth is interpolated at ``t_est + offset`` (:func:`interpolate_poses`), so that the scan is not
    quantised by the ground-truth rate. On fast rotation a few tens of milliseconds between the depth and the
    motion-capture clocks change the orientation error noticeably; reporting offset 0 (the benchmark's
    convention) beside the best offset shows whether a gain is a timing artefact. The best offset minimises the
    orientation RMSE (orientation-aligned, as ``rot_rmse_rotalign_deg``). Returns a JSON-able dict with the
    offset-0 and best rows (``offset_ms``, ``rmse_cm``, ``rot_rmse_deg``, ``rpe_rot_median_deg``, ``n``) and
    the whole scan. Raises :class:`TrajectoryError` when the ground truth has no real clock (samples more than
    0.2 s apart, as the frame indices of 7-Scenes) or no overlap.
    """
    est_t, est_poses = _check_traj("estimate", est_t, est_poses)
    gt_t, gt_poses = _check_traj("ground truth", gt_t, gt_poses)
    spacing = float(np.median(np.diff(np.sort(gt_t)))) if len(gt_t) > 1 else math.inf
    if not spacing <= 0.2:
        raise TrajectoryError(f"ground-truth samples are {spacing:g} s apart: no real clock to shift by tens of ms "
                              "(e.g. 7-Scenes frame indices)")
    n_steps = round(max_offset / step)
    rows = []
    for k in range(-n_steps, n_steps + 1):
        off = k * step
        ok, G = interpolate_poses(est_t + off, gt_t, gt_poses, max_gap=max(0.05, 2.5 * spacing))
        if ok.sum() < 3:
            continue
        tt = est_t[ok]
        a = ate(tt, est_poses[ok], tt, G, max_diff=1e-6)
        r = rpe(tt, est_poses[ok], tt, G, max_diff=1e-6)
        rows.append({"offset_ms": round(off * 1e3, 3), "rmse_cm": a.rmse_m * 100,
                     "rot_rmse_deg": a.rot_rmse_rotalign_deg, "rpe_rot_median_deg": r.rot_median_deg,
                     "n": int(ok.sum())})
    if not rows:
        raise TrajectoryError("no estimated pose lies inside the ground-truth time range at any offset")
    zero = min(rows, key=lambda d: abs(d["offset_ms"]))
    best = min(rows, key=lambda d: d["rot_rmse_deg"])
    return {"offset0": zero, "best": best, "scan": rows}


# ------------------------------------------------------------------------------------------ reports

def evaluate(est_t: np.ndarray, est_poses: np.ndarray, gt_t: np.ndarray, gt_poses: np.ndarray,
             max_diff: float = 0.02) -> dict[str, Any]:
    """ATE (SE(3)-aligned) and RPE (delta 1) of in-memory trajectories as a JSON-able dict."""
    a = ate(est_t, est_poses, gt_t, gt_poses, max_diff=max_diff, align="se3")
    r = rpe(est_t, est_poses, gt_t, gt_poses, max_diff=max_diff, delta=1)
    span_gt = float(gt_t[-1] - gt_t[0]) if len(gt_t) > 1 else 0.0
    span_m = float(est_t[a.idx_est[-1]] - est_t[a.idx_est[0]])
    try:  # the same trajectory with its clock shifted by the best offset within +-50 ms (None: no real clock)
        best: dict[str, Any] | None = time_offset_scan(est_t, est_poses, gt_t, gt_poses)["best"]
    except TrajectoryError:
        best = None
    return {
        "best_offset": best,
        "n_est": len(est_t), "n_gt": len(gt_t), "n_matched": a.n_matched, "max_diff_s": float(max_diff),
        "gt_duration_s": span_gt, "matched_duration_s": span_m,
        "ate": {
            "align": "se3",
            "rmse_m": a.rmse_m, "mean_m": a.mean_m, "median_m": a.median_m, "max_m": a.max_m,
            "rmse_cm": a.rmse_m * 100, "mean_cm": a.mean_m * 100, "median_cm": a.median_m * 100,
            "max_cm": a.max_m * 100, "rot_rmse_deg": a.rot_rmse_deg,
            "rot_rmse_rotalign_deg": a.rot_rmse_rotalign_deg,
            "alignment": a.alignment.tolist(),
        },
        "rpe": {
            "delta_frames": r.delta, "n_pairs": r.n_pairs,
            "trans_rmse_cm": r.trans_rmse_cm, "trans_mean_cm": r.trans_mean_cm,
            "trans_median_cm": r.trans_median_cm, "trans_min_cm": r.trans_min_cm, "trans_max_cm": r.trans_max_cm,
            "rot_rmse_deg": r.rot_rmse_deg, "rot_mean_deg": r.rot_mean_deg, "rot_median_deg": r.rot_median_deg,
            "rot_min_deg": r.rot_min_deg, "rot_max_deg": r.rot_max_deg,
        },
    }


def evaluate_files(est_path: str | os.PathLike[str], gt_path: str | os.PathLike[str],
                   max_diff: float = 0.02) -> dict[str, Any]:
    """Evaluate a TUM estimate against a TUM ground truth (used by ``profusion eval``)."""
    est_t, est_P = read_tum(est_path)
    gt_t, gt_P = read_tum(gt_path)
    if len(est_t) == 0:
        raise TrajectoryError(f"estimated trajectory {est_path} has no poses")
    if len(gt_t) == 0:
        raise TrajectoryError(f"ground-truth trajectory {gt_path} has no poses")
    d = evaluate(est_t, est_P, gt_t, gt_P, max_diff=max_diff)
    d["est_path"] = str(est_path)
    d["gt_path"] = str(gt_path)
    return d


def format_report(d: dict[str, Any]) -> str:
    """Short human-readable summary of an :func:`evaluate_files` dict."""
    a, r = d["ate"], d["rpe"]
    lines = []
    if "est_path" in d:
        lines.append(f"estimate      {d['est_path']}")
        lines.append(f"ground truth  {d['gt_path']}")
    lines += [
        (f"matched       {d['n_matched']} of {d['n_est']} estimated poses (within {d['max_diff_s']:g} s), "
         f"{d['matched_duration_s']:.1f} s"),
        (f"ATE (SE3)     rmse {a['rmse_cm']:.2f} cm  mean {a['mean_cm']:.2f}  median {a['median_cm']:.2f}  "
         f"max {a['max_cm']:.2f} cm"),
        (f"ATE rot       rmse {a['rot_rmse_deg']:.2f} deg (SE3-aligned), "
         f"{a.get('rot_rmse_rotalign_deg', float('nan')):.2f} deg (orientation-aligned)"),
        (f"RPE (1 frame) trans rmse {r['trans_rmse_cm']:.2f} cm  median {r['trans_median_cm']:.2f}  "
         f"min {r['trans_min_cm']:.2f}  max {r['trans_max_cm']:.2f} cm"),
        (f"RPE rot       rmse {r['rot_rmse_deg']:.3f} deg  median {r['rot_median_deg']:.3f}  "
         f"min {r['rot_min_deg']:.3f}  max {r['rot_max_deg']:.3f} deg"),
    ]
    b = d.get("best_offset")
    if b:
        lines.append(f"best offset   {b['offset_ms']:+.0f} ms (within +-50 ms): ATE rmse {b['rmse_cm']:.2f} cm, "
                     f"rot {b['rot_rmse_deg']:.2f} deg (orientation-aligned)")
    if not math.isfinite(a["rmse_m"]):
        lines.append("warning: non-finite ATE")
    return "\n".join(lines)
