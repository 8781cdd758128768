"""SE(3) algebra in numpy (float64). Quaternions are (qx, qy, qz, qw), Hamilton, as in TUM files."""
from __future__ import annotations

import numpy as np


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a 3-vector."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a stack ...x4x4)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (...x3x3) from quaternions (...x4, x y z w); normalises the input."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (x y z w, w >= 0) from a 3x3 rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (rotation projected onto SO(3) by SVD); stops drift under composition."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def tum_to_pose(vals: np.ndarray) -> np.ndarray:
    """4x4 pose from TUM ``tx ty tz qx qy qz qw``."""
    vals = np.asarray(vals, dtype=np.float64)
    return make_se3(quat_to_rot(vals[3:7]), vals[0:3])


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """TUM ``tx ty tz qx qy qz qw`` from a 4x4 pose."""
    return np.concatenate([np.asarray(T)[:3, 3], rot_to_quat(np.asarray(T)[:3, :3])])


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of a rotation matrix or a stack of them."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    ``src``, ``dst``: Nx3. Returns the 4x4 rigid part (R, t) and the scale (1 without scale).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two Nx3 arrays of equal shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = 1.0
    if with_scale:
        var = (xs ** 2).sum() / len(src)
        s = float(np.trace(np.diag(D) @ S) / var) if var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return make_se3(R, t), s


def backproject(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Camera-frame points (Nx3 float32) of pixels (us, vs) with their z-depth."""
    z = depth[vs, us].astype(np.float32)
    x = (us.astype(np.float32) - np.float32(cx)) / np.float32(fx) * z
    y = (vs.astype(np.float32) - np.float32(cy)) / np.float32(fy) * z
    return np.stack([x, y, z], axis=1)
