"""Pose graph of a whole sequence: dense pairwise alignment of depth maps and SE(3) least squares.

Used by the offline global pass (:mod:`profusion_live.pipeline.refuse`): every processed frame is a node
(``T_world_cam``), edges are relative poses ``Z_ij = T_i^-1 T_j`` ("i from j") measured by point-to-plane ICP
between the two depth maps (:func:`dense_icp`), each with its information matrix (the ICP's Gauss-Newton
JᵀWJ over the noise of its residuals). :class:`PoseGraph` minimises sum_e rho(|log(Z_ij^-1 T_i^-1 T_j)|²_Ω)
by Gauss-Newton on the right perturbations ``T exp(xi)``, xi = (rho, omega), with a Cauchy kernel on the
whitened residuals and the first node held fixed (it defines the world). numpy + scipy.sparse only.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from profusion_live.frame import Intrinsics
from profusion_live.geometry import inv_se3, orthonormalize
from profusion_live.tracking.refine import se3_exp

log = logging.getLogger(__name__)

__all__ = ["DepthLevel", "Edge", "IcpResult", "PoseGraph", "dense_icp", "depth_level", "se3_log"]


# ---------------------------------------------------------------------------------------------- SE(3)
def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist xi = (rho, omega) with ``se3_exp(xi) == T`` (inverse of :func:`profusion_live.tracking.refine.se3_exp`)."""
    R, t = T[:3, :3], T[:3, 3]
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    th = math.acos(c)
    if th < 1e-9:
        w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        W = _hat(w)
        Vinv = np.eye(3) - 0.5 * W
    else:
        if th > math.pi - 1e-6:  # near pi: axis from the symmetric part
            A = (R + np.eye(3)) / 2.0
            k = int(np.argmax(np.diag(A)))
            axis = A[:, k] / math.sqrt(max(A[k, k], 1e-12))
            w = axis / np.linalg.norm(axis) * th
        else:
            w = th / (2.0 * math.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        W = _hat(w)
        a, b = math.sin(th) / th, (1 - math.cos(th)) / th ** 2
        Vinv = np.eye(3) - 0.5 * W + (1.0 / th ** 2) * (1.0 - a / (2.0 * b)) * W @ W
    return np.concatenate([Vinv @ t, w])


def _adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of T for twists ordered (rho, omega): ``T exp(xi) T^-1 = exp(Ad_T xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[:3, 3:] = _hat(t) @ R
    return A


# ---------------------------------------------------------------------------------------------- ICP
@dataclass
class DepthLevel:
    """One pyramid level of a depth map: vertex and normal maps in the camera frame (NaN-free; ``valid`` mask)."""

    V: np.ndarray
    """h x w x 3 float64 points (metres)."""
    N: np.ndarray
    """h x w x 3 unit normals facing the camera."""
    valid: np.ndarray
    """h x w bool: the point and its normal are usable."""
    fx: float
    fy: float
    cx: float
    cy: float


def depth_level(depth: np.ndarray, intr: Intrinsics, factor: int, depth_min: float = 0.1,
                depth_max: float = 4.0, max_jump: float = 0.05) -> DepthLevel:
    """Average depth over ``factor`` x ``factor`` blocks (blocks with invalid pixels or a depth spread over
    ``max_jump`` are dropped) and compute points and normals (central differences) at that resolution."""
    d = np.asarray(depth, dtype=np.float64)
    H, W = d.shape
    h, w = H // factor, W // factor
    blk = d[: h * factor, : w * factor].reshape(h, factor, w, factor)
    ok_px = (blk > depth_min) & (blk <= depth_max)
    allok = ok_px.all(axis=(1, 3))
    z = blk.mean(axis=(1, 3))
    spread = blk.max(axis=(1, 3)) - blk.min(axis=(1, 3))
    ok = allok & (spread < max_jump)
    z = np.where(ok, z, 0.0)
    fx, fy = intr.fx / factor, intr.fy / factor
    cx, cy = (intr.cx + 0.5) / factor - 0.5, (intr.cy + 0.5) / factor - 0.5
    u = (np.arange(w) - cx) / fx
    v = (np.arange(h) - cy) / fy
    V = np.stack([u[None, :] * z, v[:, None] * z, z], axis=-1)
    N = np.zeros_like(V)
    dx = V[1:-1, 2:] - V[1:-1, :-2]
    dy = V[2:, 1:-1] - V[:-2, 1:-1]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=-1)
    zc = z[1:-1, 1:-1]
    nb = ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & ok[1:-1, 1:-1]
    nb &= (np.abs(z[1:-1, 2:] - zc) < max_jump) & (np.abs(z[1:-1, :-2] - zc) < max_jump)
    nb &= (np.abs(z[2:, 1:-1] - zc) < max_jump) & (np.abs(z[:-2, 1:-1] - zc) < max_jump)
    nb &= nn > 0
    n = n / np.where(nn > 0, nn, 1.0)[..., None]
    flip = (n * V[1:-1, 1:-1]).sum(-1) > 0
    n[flip] *= -1
    N[1:-1, 1:-1] = n
    valid = np.zeros((h, w), dtype=bool)
    valid[1:-1, 1:-1] = nb
    return DepthLevel(V, N, valid, fx, fy, cx, cy)


@dataclass
class IcpResult:
    T: np.ndarray
    """``T_dst_src`` (maps points of the source camera into the destination camera)."""
    info: np.ndarray
    """6x6 information of ``T`` for right perturbations ``T exp(xi)`` (JᵀWJ / sigma²)."""
    overlap: float
    """Share of the source's valid points with a correspondence at the final pose."""
    rmse: float
    """RMS point-to-plane residual of the correspondences (metres)."""
    n: int
    ok: bool
    iterations: int = 0


ICP_LEVELS: tuple[tuple[int, int, float], ...] = ((4, 8, 0.10), (4, 6, 0.04), (2, 4, 0.02))
"""(pyramid factor, iterations, correspondence distance in metres), coarse to fine."""


def _icp_terms(src: DepthLevel, dst: DepthLevel, T: np.ndarray, max_dist: float, huber: float,
               max_normal_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray, float, int, float]:
    R, t = T[:3, :3], T[:3, 3]
    ps = src.V[src.valid]
    ns = src.N[src.valid]
    p = ps @ R.T + t
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(dst.fx * p[:, 0] / z + dst.cx)
        v = np.rint(dst.fy * p[:, 1] / z + dst.cy)
    h, w = dst.valid.shape
    inb = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui, vi = u[inb].astype(np.int64), v[inb].astype(np.int64)
    sel = np.flatnonzero(inb)
    okd = dst.valid[vi, ui]
    sel, ui, vi = sel[okd], ui[okd], vi[okd]
    q = dst.V[vi, ui]
    n = dst.N[vi, ui]
    pp = p[sel]
    diff = pp - q
    dist = np.linalg.norm(diff, axis=1)
    cosn = ((ns[sel] @ R.T) * n).sum(1)
    keep = (dist < max_dist) & (cosn > math.cos(math.radians(max_normal_deg)))
    sel, n, diff = sel[keep], n[keep], diff[keep]
    m = len(sel)
    if m < 6:
        return np.zeros((6, 6)), np.zeros(6), 0.0, m, 0.0
    r = (n * diff).sum(1)
    mR = n @ R  # R^T n per row
    J = np.concatenate([mR, np.cross(ps[sel], mR)], axis=1)
    a = np.abs(r)
    wgt = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
    H = (J * wgt[:, None]).T @ J
    g = (J * (wgt * r)[:, None]).sum(0)
    return H, g, float(np.sqrt(np.mean(r * r))), m, m / max(1, len(ps))


def dense_icp(src: dict[int, DepthLevel], dst: dict[int, DepthLevel], T_init: np.ndarray, *,
              levels: tuple[tuple[int, int, float], ...] = ICP_LEVELS, huber: float = 0.01,
              min_overlap: float = 0.3, max_rmse: float = 0.02, sigma_floor: float = 0.003,
              effective_points: float = 100.0) -> IcpResult:
    """Point-to-plane ICP with projective association of ``src`` into ``dst`` (pyramids by factor, as made by
    :func:`depth_level`), from ``T_init`` = ``T_dst_src``. Correspondences need a distance below the level's
    threshold and normals within 30°; residuals are Huber-weighted. ``ok`` when the overlap (share of the
    source's points matched at the finest level) reaches ``min_overlap`` and the RMS residual stays under
    ``max_rmse``; the information is JᵀWJ / max(rmse, sigma_floor)² scaled to ``effective_points``
    independent residuals."""
    T = np.array(T_init, dtype=np.float64)
    it = 0
    H = np.zeros((6, 6))
    rmse, m, ov = 0.0, 0, 0.0
    for factor, n_it, dmax in levels:
        s, d = src[factor], dst[factor]
        for _ in range(n_it):
            H, g, rmse, m, ov = _icp_terms(s, d, T, dmax, huber)
            if m < 50:
                break
            try:
                xi = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            T = T @ se3_exp(xi)
            it += 1
            if np.linalg.norm(xi[:3]) < 1e-5 and np.linalg.norm(xi[3:]) < 1e-5:
                break
    T = orthonormalize(T)
    factor, _, dmax = levels[-1]
    H, _, rmse, m, ov = _icp_terms(src[factor], dst[factor], T, dmax, huber)
    ok = m >= 50 and ov >= min_overlap and rmse <= max_rmse
    # The residuals of neighbouring pixels are far from independent (sensor distortion, rolling shutter): the
    # information counts ``effective_points`` of them, not m, so that the whitened residuals of a graph have
    # unit scale and its robust kernel a meaning.
    info = H / max(rmse, sigma_floor) ** 2 * (effective_points / m) if m >= 6 else np.zeros((6, 6))
    return IcpResult(T, info, float(ov), float(rmse), int(m), bool(ok), it)


# ---------------------------------------------------------------------------------------------- pose graph
@dataclass
class Edge:
    i: int
    j: int
    Z: np.ndarray
    """Measured ``T_i^-1 T_j`` (node i from node j)."""
    info: np.ndarray
    """6x6 information (right perturbation of ``Z``)."""
    kind: str = "odometry"


@dataclass
class PoseGraph:
    """Nodes ``T_world_cam`` and relative-pose edges; :meth:`optimize` solves it with node ``fixed`` held."""

    poses: list[np.ndarray]
    edges: list[Edge] = field(default_factory=list)
    fixed: int = 0

    def add(self, i: int, j: int, Z: np.ndarray, info: np.ndarray, kind: str = "odometry") -> None:
        if not (0 <= i < len(self.poses) and 0 <= j < len(self.poses)) or i == j:
            raise ValueError(f"edge ({i}, {j}) does not join two different nodes of {len(self.poses)}")
        self.edges.append(Edge(int(i), int(j), np.asarray(Z, np.float64), np.asarray(info, np.float64), kind))

    def residual(self, e: Edge, poses: list[np.ndarray] | None = None) -> np.ndarray:
        P = self.poses if poses is None else poses
        return se3_log(inv_se3(e.Z) @ inv_se3(P[e.i]) @ P[e.j])

    def cost(self, poses: list[np.ndarray] | None = None, robust: float | None = None) -> float:
        tot = 0.0
        for e in self.edges:
            r = self.residual(e, poses)
            c2 = float(r @ e.info @ r)
            tot += _rho(c2, robust)
        return tot

    def optimize(self, iterations: int = 20, robust: float | None = 3.0, tol: float = 1e-10) -> dict:
        """Gauss-Newton (Levenberg damping when a step raises the cost), iteratively reweighted with a Cauchy kernel
        of scale ``robust`` on the whitened residual norm (None: plain least squares), so that a wrong loop edge
        loses its say; updates :attr:`poses` in place. Returns a summary (iterations, cost before / after)."""
        n = len(self.poses)
        free = [k for k in range(n) if k != self.fixed]
        col = {k: i for i, k in enumerate(free)}
        lam = 1e-6
        c0 = cost = self.cost(robust=robust)
        it = 0
        for it in range(1, iterations + 1):
            system = self._normal_equations(col, robust)
            if system is None:
                break
            improved, cost_new, lam = self._damped_step(*system, col, cost, lam, robust)
            rel = (cost - cost_new) / max(cost, 1e-300) if improved else 0.0
            cost = cost_new
            if not improved or rel < tol:
                break
        return {"iterations": it, "cost0": c0, "cost": cost, "edges": len(self.edges), "nodes": n}

    def _normal_equations(self, col: dict[int, int], robust: float | None) -> tuple[Any, np.ndarray] | None:
        """The reweighted Gauss-Newton system (sparse JᵀWJ, JᵀWr) over the free poses ``col`` (pose -> column);
        None when no edge touches a free pose."""
        import scipy.sparse as sp

        rows, cols, vals = [], [], []
        b = np.zeros(6 * len(col))
        for e in self.edges:
            r = self.residual(e)
            E = inv_se3(e.Z) @ inv_se3(self.poses[e.i]) @ self.poses[e.j]
            Jj = np.eye(6)
            Ji = -_adjoint(inv_se3(E))
            c2 = float(r @ e.info @ r)
            wgt = _rho_weight(c2, robust)
            Om = wgt * e.info
            blocks = [(e.i, Ji), (e.j, Jj)]
            for a, Ja in blocks:
                if a not in col:
                    continue
                b[6 * col[a]: 6 * col[a] + 6] += Ja.T @ Om @ r
                for bb, Jb in blocks:
                    if bb not in col:
                        continue
                    blk = Ja.T @ Om @ Jb
                    ia, ib = 6 * col[a], 6 * col[bb]
                    ii, jj = np.meshgrid(np.arange(ia, ia + 6), np.arange(ib, ib + 6), indexing="ij")
                    rows.append(ii.ravel())
                    cols.append(jj.ravel())
                    vals.append(blk.ravel())
        if not rows:
            return None
        Hs = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(6 * len(col),) * 2)
        return Hs, b

    def _damped_step(self, Hs: Any, b: np.ndarray, col: dict[int, int], cost: float, lam: float,
                     robust: float | None) -> tuple[bool, float, float]:
        """Up to 8 Levenberg tries of the step; the first that does not raise the cost is taken (poses updated).
        Returns (improved, cost, damping)."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        diag = Hs.diagonal()
        for _ in range(8):
            A = Hs + sp.diags(lam * np.maximum(diag, 1e-9) + 1e-12)
            try:
                dx = -spla.spsolve(A.tocsc(), b)
            except RuntimeError:
                dx = None
            if dx is None or not np.all(np.isfinite(dx)):
                lam *= 10
                continue
            new = list(self.poses)
            for k, c in col.items():
                new[k] = orthonormalize(self.poses[k] @ se3_exp(dx[6 * c: 6 * c + 6]))
            cn = self.cost(new, robust)
            if cn <= cost:
                self.poses = new
                return True, cn, max(lam / 10, 1e-9)
            lam *= 10
        return False, cost, lam


def _rho(c2: float, c: float | None) -> float:
    """Cauchy kernel on the squared whitened residual: c² log(1 + s / c²) (None: plain least squares)."""
    return c2 if c is None else c * c * math.log1p(max(c2, 0.0) / (c * c))


def _rho_weight(c2: float, c: float | None) -> float:
    return 1.0 if c is None else 1.0 / (1.0 + max(c2, 0.0) / (c * c))
