"""Weight-free start-pose initialisers for RO: image features (ORB/SIFT + depth + RANSAC) and IMU gyro.

Every initialiser returns a relative pose ``T_prev_cur`` (maps points of the current camera into the
previous camera, METHOD §1) or nothing; the tracker turns it into a start pose
``T_world_cam[t-1] @ T_prev_cur`` and lets one RO sweep score all candidates.

IMU format (``frame.meta["imu"]``): a list of :class:`profusion_live.frame.ImuSample` (timestamp ns, gyro
rad/s, accel m/s^2, axes) covering the interval from the previous frame to this one. Only samples with a
gyro reading are integrated (accelerometer readings are never taken for rates). Samples in ``"imu"`` axes
are rotated into the camera's by ``frame.meta["imu_R_cam_imu"]`` (3x3, IMU axes -> camera axes; identity,
with a warning, when a source gives none). Frame times for the integration window come from
``frame.meta["t_ns"]``, ``frame.meta["device_ts_ns"]`` or the frame timestamp (s).
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from profusion_live.frame import ImuSample, RGBDFrame
from profusion_live.geometry import make_se3, umeyama

log = logging.getLogger(__name__)

__all__ = ["FeatureFrame", "RelPose", "estimate_relative_pose", "extract_features", "feature_relative_pose",
           "imu_relative_rotation", "integrate_gyro", "match_features"]


@dataclass
class FeatureFrame:
    """Keypoints of one frame with their camera-frame 3D points (only keypoints with valid depth kept)."""

    uv: np.ndarray
    """N x 2 float32 pixel coordinates (full resolution)."""
    desc: np.ndarray
    """N x D descriptors (uint8 for ORB, float32 for SIFT)."""
    pts: np.ndarray
    """N x 3 float64 camera-frame points (metres)."""
    kind: str
    ms: float = 0.0

    def __len__(self) -> int:
        return len(self.pts)


@dataclass
class RelPose:
    T: np.ndarray
    """T_a_b: maps points of frame b into frame a (for tracking a = previous, b = current)."""
    inliers: int
    matches: int
    rmse: float
    """RMS 3D residual of the inliers (metres)."""
    confidence: float
    """In [0, 1]: inlier ratio times a saturation on the inlier count."""
    ok: bool
    ms: float = 0.0


def _detector(kind: str, n: int):
    if kind == "sift":
        return cv2.SIFT.create(nfeatures=n)
    if kind == "orb":
        return cv2.ORB.create(nfeatures=n, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    raise ValueError(f"feature type must be 'orb' or 'sift', got {kind!r}")


_LOCAL = threading.local()
"""Per-thread OpenCV objects (``detectors``, ``matchers``): the tracking thread and the keyframe worker
each use their own (an ORB or BFMatcher object is not safe to share between threads)."""


def _thread_cache(name: str) -> dict[Any, Any]:
    d = getattr(_LOCAL, name, None)
    if d is None:
        d = {}
        setattr(_LOCAL, name, d)
    return d


def extract_features(frame: RGBDFrame, kind: str = "orb", n_features: int = 1000, scale: float = 1.0,
                     depth_min: float = 0.1, depth_max: float = 8.0) -> FeatureFrame | None:
    """Detect keypoints on the (optionally downscaled) grey image and lift them with the depth map."""
    import time

    if frame.color is None:
        return None
    t0 = time.perf_counter()
    key = (kind, int(n_features))
    dets = _thread_cache("detectors")
    det = dets.get(key)
    if det is None:
        det = dets[key] = _detector(kind, n_features)
    grey = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2GRAY)
    if scale != 1.0:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    kps, desc = det.detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return FeatureFrame(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros((0, 3)), kind,
                            (time.perf_counter() - t0) * 1e3)
    uv: np.ndarray = np.array([k.pt for k in kps], dtype=np.float32)
    if scale != 1.0:
        uv = (uv + 0.5) / scale - 0.5
    d = frame.depth
    h, w = d.shape
    ui = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    z = d[vi, ui].astype(np.float64)
    m = np.isfinite(z) & (z > depth_min) & (z <= depth_max)
    K = frame.intrinsics
    z = z[m]
    x = (uv[m, 0] - K.cx) / K.fx * z
    y = (uv[m, 1] - K.cy) / K.fy * z
    return FeatureFrame(uv[m], desc[m], np.stack([x, y, z], 1), kind, (time.perf_counter() - t0) * 1e3)


def match_features(a: FeatureFrame, b: FeatureFrame, ratio: float = 0.8) -> np.ndarray:
    """M x 2 index pairs (into a, into b): Lowe ratio test, then mutual (cross-check) nearest neighbours."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    norm = cv2.NORM_HAMMING if a.desc.dtype == np.uint8 else cv2.NORM_L2
    matchers = _thread_cache("matchers")
    bf = matchers.get(norm)
    if bf is None:
        bf = matchers[norm] = cv2.BFMatcher(norm, crossCheck=False)
    ab = bf.knnMatch(b.desc, a.desc, k=2)  # query = b (current), train = a (previous)
    rows = [(m[0].trainIdx, m[0].queryIdx, m[0].distance) for m in ab
            if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if not rows:
        return np.zeros((0, 2), np.int64)
    P = np.asarray(rows, np.float64)
    # One-to-one: where several current keypoints picked the same previous one, keep the closest.
    order = np.lexsort((P[:, 2], P[:, 0]))
    P = P[order]
    first = np.r_[True, P[1:, 0] != P[:-1, 0]]
    return P[first, :2].astype(np.int64)


def _kabsch_batch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fits B ~ R A + t for batches A, B [M, k, 3]: returns R [M,3,3], t [M,3]."""
    ma, mb = A.mean(1, keepdims=True), B.mean(1, keepdims=True)
    H = np.matmul((B - mb).transpose(0, 2, 1), A - ma)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    t = mb[:, 0] - np.matmul(R, ma[:, 0, :, None])[:, :, 0]
    return R, t


def estimate_relative_pose(pa: np.ndarray, pb: np.ndarray, *, inlier_m: float = 0.03, iters: int = 200,
                           min_inliers: int = 15, min_ratio: float = 0.2, seed: int = 0) -> RelPose:
    """RANSAC (3-point Kabsch hypotheses, scored in one batch) + Umeyama refit: ``T_a_b`` with pa ~ T pb.

    The inlier threshold grows with depth (``inlier_m * max(1, z_a)``) as depth noise does.
    """
    n = len(pa)
    if n < 3:
        return RelPose(np.eye(4), 0, n, 0.0, 0.0, False)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(iters, 3))
    A, B = pb[idx], pa[idx]
    # Reject repeated indices and degenerate (near-collinear) samples.
    area = np.linalg.norm(np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0]), axis=1)
    keep = (area > 1e-4) & (idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])
    if not keep.any():
        return RelPose(np.eye(4), 0, n, 0.0, 0.0, False)
    R, t = _kabsch_batch(A[keep], B[keep])
    thr = inlier_m * np.maximum(1.0, pa[:, 2])
    d = np.matmul(pb[None], R.transpose(0, 2, 1)) + (t[:, None] - pa[None])
    inl = (d * d).sum(2) < (thr * thr)[None]
    best = int(np.argmax(inl.sum(1)))
    mask = inl[best]
    T = make_se3(R[best], t[best])
    for _ in range(2):
        if mask.sum() < 3:
            break
        T, _ = umeyama(pb[mask], pa[mask])
        r = np.linalg.norm(pb @ T[:3, :3].T + T[:3, 3] - pa, axis=1)
        mask = r < thr
    n_in = int(mask.sum())
    r = np.linalg.norm(pb[mask] @ T[:3, :3].T + T[:3, 3] - pa[mask], axis=1) if n_in else np.zeros(1)
    ratio = n_in / max(1, n)
    conf = float(ratio * min(1.0, n_in / (3.0 * min_inliers)))
    ok = n_in >= min_inliers and ratio >= min_ratio
    return RelPose(T, n_in, n, float(np.sqrt((r ** 2).mean())), conf, bool(ok))


def feature_relative_pose(prev: FeatureFrame | None, cur: FeatureFrame | None, *, ratio: float = 0.8,
                          inlier_m: float = 0.03, iters: int = 200, min_inliers: int = 15,
                          seed: int = 0) -> RelPose | None:
    """``T_prev_cur`` from two feature frames (None when either is missing)."""
    import time

    if prev is None or cur is None:
        return None
    t0 = time.perf_counter()
    M = match_features(prev, cur, ratio)
    if len(M) < 3:
        return RelPose(np.eye(4), 0, len(M), 0.0, 0.0, False, (time.perf_counter() - t0) * 1e3)
    rp = estimate_relative_pose(prev.pts[M[:, 0]], cur.pts[M[:, 1]], inlier_m=inlier_m, iters=iters,
                                min_inliers=min_inliers, seed=seed)
    rp.ms = (time.perf_counter() - t0) * 1e3
    return rp


# ---------------------------------------------------------------------------------------------- IMU
def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def integrate_gyro(samples, t0_ns: int, t1_ns: int, R_cam_imu: np.ndarray | None = None) -> np.ndarray | None:
    """Rotation ``R_prev_cur`` (camera axes) from gyro samples over [t0, t1] (piecewise-constant rates).

    ``samples``: iterable of :class:`ImuSample`; samples without a gyro reading are skipped. Each rate holds
    from its time to the next gyro sample's (the first one also covers the start of the window). Rates in
    ``"imu"`` axes are rotated by ``R_cam_imu`` (IMU -> camera; None = identity). Returns None when no gyro
    sample overlaps the window.
    """
    S = []
    for s in samples:
        if not isinstance(s, ImuSample):
            raise TypeError(f"IMU samples must be profusion_live.frame.ImuSample, got {type(s).__name__}")
        if s.gyro is None:
            continue
        g = np.asarray(s.gyro, np.float64)
        if s.frame == "imu" and R_cam_imu is not None:
            g = R_cam_imu @ g
        S.append((s.t_ns, g))
    S.sort(key=lambda x: x[0])
    if not S or t1_ns <= t0_ns:
        return None
    R = np.eye(3)
    used = 0
    for i, (ts, w) in enumerate(S):
        te = S[i + 1][0] if i + 1 < len(S) else max(ts, t1_ns)
        a, b = max(ts, t0_ns), min(te, t1_ns)
        if i == 0 and ts > t0_ns:
            a = t0_ns  # the first rate also covers the start of the window
        if b <= a:
            continue
        R = R @ _so3_exp(w * (b - a) * 1e-9)
        used += 1
    return R if used else None


def frame_time_ns(frame: RGBDFrame) -> int:
    """The frame's device time in ns (``meta['t_ns']``, ``meta['device_ts_ns']`` or the timestamp)."""
    t = frame.meta.get("t_ns", frame.meta.get("device_ts_ns"))
    return int(t) if t is not None else round(frame.timestamp * 1e9)


_warned_no_extrinsics = False


def imu_relative_rotation(prev: RGBDFrame, cur: RGBDFrame, samples=None) -> np.ndarray | None:
    """``R_prev_cur`` from gyro samples (``samples``, default the current frame's ``meta['imu']``), or None."""
    global _warned_no_extrinsics
    if samples is None:
        samples = cur.meta.get("imu")
    if not samples:
        return None
    R_ci = cur.meta.get("imu_R_cam_imu")
    if R_ci is None and not _warned_no_extrinsics and any(s.frame == "imu" for s in samples
                                                          if isinstance(s, ImuSample)):
        _warned_no_extrinsics = True
        log.warning("IMU samples without imu_R_cam_imu (IMU-to-camera rotation): assuming the IMU axes are the "
                    "camera's")
    return integrate_gyro(samples, frame_time_ns(prev), frame_time_ns(cur),
                          None if R_ci is None else np.asarray(R_ci, np.float64).reshape(3, 3))
