"""Pure-torch reference of the ``torch.ops.profusion`` kernels: the test oracle and the fallback.

The float32 operation order mirrors ``kernels/*/*_impl.h`` (``((a*x + b*y) + c*z) + d``, no FMA), so the
scalar C++ path agrees with this code bit for bit; the SIMD paths use FMA and may differ on a handful of
borderline points. Volume layout: 8^3 bricks, linear voxel index ``b*512 + l`` (see ``brick_voxel_index``).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from profusion_live.geometry import quat_to_rot
from profusion_live.ops.structs import REFINE_PACKED, RefineTerms, RoStep

__all__ = [
    "brick_voxel_index",
    "huber",
    "integrate",
    "integrate_mark",
    "particle_maps",
    "refine_accumulate",
    "refine_residuals",
    "register_depth",
    "ro_fitness",
    "ro_update",
]

_F32 = torch.float32


def brick_voxel_index(i: torch.Tensor, j: torch.Tensor, k: torch.Tensor, dims: tuple[int, int, int],
                      table: torch.Tensor | None = None) -> torch.Tensor:
    """Linear index (int64) of voxel (i, j, k) in the bricked layout; through the brick ``table`` (int32 pool
    slot per brick of the grid, slot 0 = the empty brick) for a sparse volume."""
    nby, nbz = dims[1] // 8, dims[2] // 8
    b = ((i >> 3) * nby + (j >> 3)) * nbz + (k >> 3)
    if table is not None:
        b = table[b].to(torch.int64)
    return b * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7))


def particle_maps(particles: torch.Tensor, scale: torch.Tensor, pose: torch.Tensor, ref_cam_world: torch.Tensor,
                  ref_intr: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
    """Per-candidate affine maps [K, 24] float32: grid map G (3x4) then projective map P (3x4), in double."""
    p = particles.detach().to(torch.float64)
    s = scale.detach().to(torch.float64)
    T = pose.detach().to(torch.float64)
    C = ref_cam_world.detach().to(torch.float64)
    g = geom.detach().to(torch.float64)
    fx, fy, cx, cy = (float(v) for v in ref_intr.detach().to(torch.float64))
    dt = p[:, 0:3] * s[0:3]
    qv = p[:, 3:6] * s[3:6]
    n2 = (qv * qv).sum(1)
    big = n2 > 1.0
    qv = torch.where(big[:, None], qv * (1.0 / n2.clamp_min(1e-300).sqrt())[:, None], qv)
    qw = torch.where(big, torch.zeros_like(n2), (1.0 - n2).clamp_min(0.0).sqrt())
    qx, qy, qz = qv.unbind(1)
    dR = torch.stack([
        1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw),
        2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw),
        2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy),
    ], 1).reshape(-1, 3, 3)
    R = dR @ T[:3, :3]
    t = T[:3, 3] + dt
    inv_vs = 1.0 / g[3]
    Gm = torch.cat([R * inv_vs, ((t - g[:3]) * inv_vs)[:, :, None]], 2)
    Rc = C[:3, :3] @ R
    tc = (C[:3, :3] @ t[:, :, None])[:, :, 0] + C[:3, 3]
    Cm = torch.cat([Rc, tc[:, :, None]], 2)
    Pm = torch.stack([fx * Cm[:, 0] + cx * Cm[:, 2], fy * Cm[:, 1] + cy * Cm[:, 2], Cm[:, 2]], 1)
    return torch.cat([Gm.reshape(-1, 12), Pm.reshape(-1, 12)], 1).to(_F32)


def _row(M: torch.Tensor, r: int, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    c = M[:, 4 * r: 4 * r + 4, None]
    return ((c[:, 0] * x + c[:, 1] * y) + c[:, 2] * z) + c[:, 3]


@torch.no_grad()
def ro_fitness(points: torch.Tensor, particles: torch.Tensor, scale: torch.Tensor, pose: torch.Tensor,
               ref_cam_world: torch.Tensor, ref_intr: torch.Tensor, ref_size: tuple[int, int], tsdf: torch.Tensor,
               dims: tuple[int, int, int], geom: torch.Tensor, max_elems: int = 1 << 22,
               table: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-candidate (sum of |tsdf| over kept points [K] float32, kept count [K] int32). ``table``: brick
    table of a sparse volume (:func:`brick_voxel_index`)."""
    W, H = float(ref_size[0]), float(ref_size[1])
    maps = particle_maps(particles, scale, pose, ref_cam_world, ref_intr, geom)
    pts = points.detach().to(_F32)
    x, y, z = pts[:, 0][None], pts[:, 1][None], pts[:, 2][None]
    K, N = maps.shape[0], pts.shape[0]
    sums = torch.zeros(K, dtype=torch.float64)
    counts = torch.zeros(K, dtype=torch.int32)
    if N == 0 or K == 0:
        return sums.to(_F32), counts
    chunk = max(1, max_elems // N)
    dx, dy, dz = (float(d) for d in dims)
    for k0 in range(0, K, chunk):
        M = maps[k0:k0 + chunk]
        pu, pv, pz = _row(M, 3, x, y, z), _row(M, 4, x, y, z), _row(M, 5, x, y, z)
        keep = (pz > 0) & (pu >= 0) & (pu < W * pz) & (pv >= 0) & (pv < H * pz)
        gx, gy, gz = _row(M, 0, x, y, z), _row(M, 1, x, y, z), _row(M, 2, x, y, z)
        keep &= (gx >= 0) & (gx < dx) & (gy >= 0) & (gy < dy) & (gz >= 0) & (gz < dz)
        kk, nn = keep.nonzero(as_tuple=True)
        idx = brick_voxel_index(gx[kk, nn].to(torch.int64), gy[kk, nn].to(torch.int64), gz[kk, nn].to(torch.int64),
                                dims, table)
        vals = tsdf[idx].to(torch.float64).abs()
        sums[k0:k0 + chunk] = torch.zeros(M.shape[0], dtype=torch.float64).index_add_(0, kk, vals)
        counts[k0:k0 + chunk] = keep.sum(1).to(torch.int32)
    return sums.to(_F32), counts


def ro_update(sums: np.ndarray, counts: np.ndarray, particles: np.ndarray, scale: np.ndarray, pose: np.ndarray,
              max_advantage: int) -> RoStep:
    """One RO update from scored particles (METHOD.md section 3), in float64 numpy: the oracle of the update in
    ``ro_step`` (the C++ op = the fitness kernel + this update)."""
    cnt = np.asarray(counts).astype(np.int64)
    fit = np.where(cnt > 0, np.asarray(sums).astype(np.float64) / np.maximum(cnt, 1), 1.0)
    f0, c0 = float(fit[0]), int(cnt[0])
    better = np.flatnonzero((fit[1:] < f0) & (cnt[1:] > c0 / 2))[:max_advantage] + 1
    if better.size == 0:
        return RoStep(np.array(pose, dtype=np.float64), f0, False, np.zeros(6), f0, c0, 0)
    w = f0 - fit[better]
    wsum = w.sum()
    P = np.asarray(particles)[better].astype(np.float64)
    s = np.asarray(scale, dtype=np.float64)
    dt = P[:, :3] * s[:3]
    qv = P[:, 3:] * s[3:]
    n2 = (qv * qv).sum(1)
    over = n2 > 1.0
    if over.any():
        qv[over] /= np.sqrt(n2[over])[:, None]
        n2 = np.minimum(n2, 1.0)
    qw = np.sqrt(np.maximum(0.0, 1.0 - n2))
    dt_m = (w[:, None] * dt).sum(0) / wsum
    q = np.concatenate([(w[:, None] * qv).sum(0) / wsum, [(w * qw).sum() / wsum]])
    q /= np.linalg.norm(q)
    T = np.asarray(pose, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = quat_to_rot(q) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + dt_m
    new_fit = float((w * fit[better]).sum() / wsum)
    return RoStep(out, new_fit, True, np.abs(np.concatenate([dt_m, q[:3]])), f0, c0, int(better.size))


def _rigid_inverse_rows(cw: torch.Tensor) -> list[list[float]]:
    """Rows of the inverse of a rigid T_cam_world, computed in double and rounded to float32 (as the kernel)."""
    c = [[float(v) for v in row] for row in cw.detach().to(_F32).tolist()]
    out = []
    for r in range(3):
        t = 0.0
        for k in range(3):
            t -= c[k][r] * c[k][3]
        out.append([c[0][r], c[1][r], c[2][r], float(torch.tensor(t, dtype=_F32))])
    return out


def _free_space_bricks(depth: torch.Tensor, dmax: torch.Tensor, tr: torch.Tensor, fx: float, fy: float, cx: float,
                       cy: float, wc: list[list[float]], origin: tuple[float, float, float], vs: float,
                       dims: tuple[int, int, int], nb: list[int], stride: int) -> list[torch.Tensor]:
    """Bricks on the ray of every ``stride``-th pixel from the camera to depth - trunc, sampled every 4 voxels of
    camera depth and clipped to the volume (the kernel's ``integrate_mark_free_pixel``, same float32 order)."""
    H, W = depth.shape
    vv, uu = torch.meshgrid(torch.arange(0, H, stride), torch.arange(0, W, stride), indexing="ij")
    d = depth[vv, uu]
    ok = (d > 0) & (d <= dmax)
    d, u, v = d[ok], uu[ok].to(_F32), vv[ok].to(_F32)
    x0, y0 = (u - cx) / fx, (v - cy) / fy
    f = lambda x: torch.tensor(x, dtype=_F32)
    o = [f(wc[r][3]) for r in range(3)]
    dirs = [(wc[r][0] * x0 + wc[r][1] * y0) + f(wc[r][2]) for r in range(3)]
    t0 = torch.zeros_like(d)
    t1 = d - tr
    keep = torch.ones_like(d, dtype=torch.bool)
    for a in range(3):
        lo = f(origin[a])
        hi = lo + f(float(dims[a])) * f(vs)
        da = dirs[a]
        zero = da == 0
        keep &= ~zero | ((o[a] >= lo) & (o[a] <= hi))
        dd = torch.where(zero, torch.ones_like(da), da)
        ta, tb = (lo - o[a]) / dd, (hi - o[a]) / dd
        ta, tb = torch.minimum(ta, tb), torch.maximum(ta, tb)
        t0 = torch.where(zero, t0, torch.maximum(t0, ta))
        t1 = torch.where(zero, t1, torch.minimum(t1, tb))
    keep &= t0 < t1
    x0, y0, t0, t1 = x0[keep], y0[keep], t0[keep], t1[keep]
    step = f(4.0) * f(vs)
    out = []
    n_max = int(torch.ceil((t1 - t0) / step).max().item()) + 1 if len(t0) else 0
    for s in range(n_max):
        z = t0 + f(float(s)) * step
        live = z < t1
        if not bool(live.any()):
            break
        zl, xl, yl = z[live], x0[live], y0[live]
        X, Y = xl * zl, yl * zl
        w = [((r[0] * X + r[1] * Y) + r[2] * zl) + r[3] for r in wc]
        b = [torch.floor(((w[a] - origin[a]) / vs) / 8.0) for a in range(3)]
        inside = torch.ones_like(zl, dtype=torch.bool)
        for a in range(3):
            inside &= (b[a] >= 0) & (b[a] < nb[a])
        bi = [bb[inside].to(torch.int64) for bb in b]
        out.append((bi[0] * nb[1] + bi[1]) * nb[2] + bi[2])
    return out


@torch.no_grad()
def integrate(depth: torch.Tensor, color: torch.Tensor | None, intr: torch.Tensor, cam_world: torch.Tensor,
              tsdf: torch.Tensor, weight: torch.Tensor, rgb: torch.Tensor, dims: tuple[int, int, int],
              geom: torch.Tensor, trunc: float, max_weight: int = 40, depth_max: float = 8.0,
              mark_stride: int = 2, pix_weight: torch.Tensor | None = None, weight_units: int = 1,
              deintegrate: bool = False, carve_stride: int = 0, table: torch.Tensor | None = None,
              bricks: torch.Tensor | None = None) -> torch.Tensor:
    """Block-sparse TSDF/colour update in place; returns the touched brick ids (int64, ascending).

    ``pix_weight`` [H,W] (per-pixel weights in (0, 1]) and ``deintegrate`` follow ``integrate_voxel_ex`` in
    ``kernels/integrate/integrate_impl.h``: weights quantised to 1/``weight_units``, de-integration subtracts.
    ``carve_stride`` > 0 also marks the bricks on the rays from the camera to the bands (free-space carving).
    Sparse volume: ``table`` maps bricks to pool slots (bricks on slot 0 are not written); ``bricks`` (from
    :func:`integrate_mark`) skips the marking."""
    depth = depth.detach().to(_F32)
    touched = (integrate_mark(depth, intr, cam_world, dims, geom, trunc, depth_max, mark_stride, carve_stride)
               if bricks is None else bricks.to(torch.int64))
    fx, fy, cx, cy = (float(v) for v in intr.detach().to(_F32))
    ox, oy, oz, vs = (float(v) for v in geom.detach().to(_F32))
    nb = [d // 8 for d in dims]
    tr = torch.tensor(trunc, dtype=_F32)
    dmax = torch.tensor(depth_max, dtype=_F32)
    cw = [[float(v) for v in row] for row in cam_world.detach().to(_F32).tolist()]
    slots = touched
    if table is not None:
        slots = table[touched].to(torch.int64)
        keep_b = slots > 0
        slots, bricks_w = slots[keep_b], touched[keep_b]
    else:
        bricks_w = touched

    # 2. update voxels of the touched bricks
    l = torch.arange(512)
    bz = bricks_w % nb[2]
    by = (bricks_w // nb[2]) % nb[1]
    bx = bricks_w // (nb[2] * nb[1])
    i = (bx[:, None] * 8 + (l >> 6)[None]).reshape(-1)
    j = (by[:, None] * 8 + ((l >> 3) & 7)[None]).reshape(-1)
    k = (bz[:, None] * 8 + (l & 7)[None]).reshape(-1)
    idx = (slots[:, None] * 512 + l[None]).reshape(-1)
    return _update_voxels(depth, color, tsdf, weight, rgb, touched, i, j, k, idx, fx, fy, cx, cy, ox, oy, oz, vs,
                          cw, tr, dmax, max_weight, pix_weight, weight_units, deintegrate)


@torch.no_grad()
def integrate_mark(depth: torch.Tensor, intr: torch.Tensor, cam_world: torch.Tensor, dims: tuple[int, int, int],
                   geom: torch.Tensor, trunc: float, depth_max: float = 8.0, mark_stride: int = 2,
                   carve_stride: int = 0) -> torch.Tensor:
    """The bricks :func:`integrate` updates for this frame (int64, ascending), touching no volume."""
    depth = depth.detach().to(_F32)
    H, W = depth.shape
    fx, fy, cx, cy = (float(v) for v in intr.detach().to(_F32))
    ox, oy, oz, vs = (float(v) for v in geom.detach().to(_F32))
    nb = [d // 8 for d in dims]
    tr = torch.tensor(trunc, dtype=_F32)
    dmax = torch.tensor(depth_max, dtype=_F32)
    n = math.ceil(2.0 * float(tr) / (4.0 * vs)) + 1
    wc = _rigid_inverse_rows(cam_world)

    # 1. mark bricks
    vv, uu = torch.meshgrid(torch.arange(0, H, mark_stride), torch.arange(0, W, mark_stride), indexing="ij")
    d = depth[vv, uu]
    ok = (d > 0) & (d <= dmax)
    d, u, v = d[ok], uu[ok].to(_F32), vv[ok].to(_F32)
    x0, y0 = (u - cx) / fx, (v - cy) / fy
    step = (2 * tr) / (n - 1)
    zstart = d - tr
    bricks = []
    for s in range(n):
        z = zstart + s * step
        X, Y = x0 * z, y0 * z
        w = [((r[0] * X + r[1] * Y) + r[2] * z) + r[3] for r in wc]
        b = [torch.floor(((w[a] - o) / vs) / 8.0) for a, o in enumerate((ox, oy, oz))]
        inside = torch.ones_like(z, dtype=torch.bool)
        for a in range(3):
            inside &= (b[a] >= 0) & (b[a] < nb[a])
        bi = [bb[inside].to(torch.int64) for bb in b]
        bricks.append((bi[0] * nb[1] + bi[1]) * nb[2] + bi[2])
    if carve_stride > 0:
        bricks.extend(_free_space_bricks(depth, dmax, tr, fx, fy, cx, cy, wc, (ox, oy, oz), vs, dims, nb,
                                         carve_stride))
    return torch.unique(torch.cat(bricks)) if bricks else torch.zeros(0, dtype=torch.int64)


def _update_voxels(depth, color, tsdf, weight, rgb, touched, i, j, k, idx, fx, fy, cx, cy, ox, oy, oz, vs, cw, tr,
                   dmax, max_weight, pix_weight, weight_units, deintegrate) -> torch.Tensor:
    """The voxel update of :func:`integrate` for voxels (i, j, k) stored at ``idx``; returns ``touched``."""
    H, W = depth.shape
    wx = ox + (i.to(_F32) + 0.5) * vs
    wy = oy + (j.to(_F32) + 0.5) * vs
    wz = oz + (k.to(_F32) + 0.5) * vs
    c = [((r[0] * wx + r[1] * wy) + r[2] * wz) + r[3] for r in cw[:3]]
    sel = c[2] > 0
    cxx, cyy, czz, idx = c[0][sel], c[1][sel], c[2][sel], idx[sel]
    uf = torch.floor(((fx * cxx) / czz + cx) + 0.5)
    vf = torch.floor(((fy * cyy) / czz + cy) + 0.5)
    sel = (uf >= 0) & (uf < W) & (vf >= 0) & (vf < H)
    cxx, cyy, czz, idx, uf, vf = cxx[sel], cyy[sel], czz[sel], idx[sel], uf[sel], vf[sel]
    pix = vf.to(torch.int64) * W + uf.to(torch.int64)
    dd = depth.reshape(-1)[pix]
    sel = (dd > 0) & (dd <= dmax)
    cxx, cyy, czz, idx, uf, vf, pix, dd = (t[sel] for t in (cxx, cyy, czz, idx, uf, vf, pix, dd))
    ra = (uf - cx) / fx
    rb = (vf - cy) / fy
    ray = torch.sqrt((ra * ra + rb * rb) + 1.0)
    dist = torch.sqrt((cxx * cxx + cyy * cyy) + czz * czz)
    sdf = dd - dist / ray
    sel = sdf >= -tr
    sdf, idx, pix = sdf[sel], idx[sel], pix[sel]
    tnew = torch.clamp(sdf / tr, max=1.0)
    if pix_weight is not None or deintegrate:
        _update_ex(tsdf, weight, rgb, color, idx, pix, sdf, tnew, tr, max_weight, pix_weight, weight_units,
                   deintegrate)
        return touched
    wold = weight[idx]
    wo = wold.to(_F32)
    told = tsdf[idx].to(_F32)
    tsdf[idx] = ((told * wo + tnew) / (wo + 1.0)).to(torch.float16)
    weight[idx] = torch.clamp(wold.to(torch.int32) + 1, max=max_weight).to(torch.uint8)
    if color is not None and color.numel() > 0:
        csel = sdf.abs() <= tr
        ci, cp, cwo = idx[csel], pix[csel], wo[csel, None]
        col = color.reshape(-1, 3)[cp].to(_F32)
        old = rgb[ci].to(_F32)
        rgb[ci] = torch.floor((old * cwo + col) / (cwo + 1.0) + 0.5).to(torch.uint8)
    return touched


def _update_ex(tsdf: torch.Tensor, weight: torch.Tensor, rgb: torch.Tensor, color: torch.Tensor | None,
               idx: torch.Tensor, pix: torch.Tensor, sdf: torch.Tensor, tnew: torch.Tensor, tr: torch.Tensor,
               max_weight: int, pix_weight: torch.Tensor | None, weight_units: int, deintegrate: bool) -> None:
    """The voxel update of ``integrate_voxel_ex`` (weighted and/or de-integration) for selected voxels."""
    inc = torch.ones_like(idx, dtype=torch.int32)
    cap = max_weight
    if pix_weight is not None:
        pw = pix_weight.detach().to(_F32).reshape(-1)[pix]
        ok = pw > 0
        idx, pix, sdf, tnew, pw = idx[ok], pix[ok], sdf[ok], tnew[ok], pw[ok]
        inc = torch.clamp(torch.floor(pw * float(weight_units) + 0.5), 1, weight_units).to(torch.int32)
        cap = min(255, max_weight * weight_units)
    wold = weight[idx].to(torch.int32)
    wo, wi = wold.to(_F32), inc.to(_F32)
    told = tsdf[idx].to(_F32)
    col_img = color if color is not None and color.numel() > 0 else None
    has_col = col_img is not None
    csel = (sdf.abs() <= tr) if has_col else torch.zeros_like(sdf, dtype=torch.bool)
    if not deintegrate:
        tsdf[idx] = ((told * wo + wi * tnew) / (wo + wi)).to(torch.float16)
        weight[idx] = torch.clamp(wold + inc, max=cap).to(torch.uint8)
        if col_img is not None:
            ci, cwo, cwi = idx[csel], wo[csel, None], wi[csel, None]
            col = col_img.reshape(-1, 3)[pix[csel]].to(_F32)
            rgb[ci] = torch.floor((rgb[ci].to(_F32) * cwo + cwi * col) / (cwo + cwi) + 0.5).to(torch.uint8)
        return
    seen = wold > 0
    wn = wold - inc
    gone = seen & (wn <= 0)
    keep = seen & (wn > 0)
    tsdf[idx[gone]] = 1.0
    weight[idx[gone]] = 0
    rgb[idx[gone]] = 0
    k_idx, wnf = idx[keep], wn[keep].to(_F32)
    t = (told[keep] * wo[keep] - wi[keep] * tnew[keep]) / wnf
    tsdf[k_idx] = torch.clamp(t, -1.0, 1.0).to(torch.float16)
    weight[k_idx] = wn[keep].to(torch.uint8)
    if col_img is not None:
        cs = csel & keep
        ci, cwo, cwi = idx[cs], wo[cs, None], wi[cs, None]
        col = col_img.reshape(-1, 3)[pix[cs]].to(_F32)
        c = torch.floor((rgb[ci].to(_F32) * cwo - cwi * col) / (wn[cs, None].to(_F32)) + 0.5)
        rgb[ci] = torch.clamp(c, 0, 255).to(torch.uint8)


@torch.no_grad()
def refine_residuals(points: torch.Tensor, pose: np.ndarray, tsdf: torch.Tensor, dims: tuple[int, int, int],
                     geom: torch.Tensor, trunc: float,
                     table: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per point of the dense refinement: (valid [N] bool, residual r [N] metres, Jacobian J [N,6]), float32.

    r = trunc * trilinear tsdf at the world point, valid where all 8 corners are inside the volume with
    |tsdf| < 1 (r and J are 0 elsewhere); J = [n, p x n] (right perturbation, camera frame), n = R^T grad r.
    Same float32 operations as ``kernels/refine/refine_impl.h``.
    """
    T = np.asarray(pose, dtype=np.float64)
    g64 = geom.detach().to(torch.float64)
    inv_vs = 1.0 / float(g64[3])
    Gm = torch.zeros(3, 4, dtype=torch.float64)
    Gm[:, :3] = torch.from_numpy(T[:3, :3]) * inv_vs
    Gm[:, 3] = (torch.from_numpy(T[:3, 3]) - g64[:3]) * inv_vs - 0.5
    G = Gm.to(_F32)
    R = torch.from_numpy(T[:3, :3]).to(_F32)
    gs = torch.tensor(float(trunc) * inv_vs, dtype=_F32)
    tr = torch.tensor(trunc, dtype=_F32)
    pts = points.detach().to(_F32).reshape(-1, 3)
    N = pts.shape[0]
    valid = torch.zeros(N, dtype=torch.bool)
    r_out = torch.zeros(N, dtype=_F32)
    J_out = torch.zeros(N, 6, dtype=_F32)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    g = [((G[r, 0] * x + G[r, 1] * y) + G[r, 2] * z) + G[r, 3] for r in range(3)]
    f0 = [torch.floor(a) for a in g]
    keep = torch.ones(N, dtype=torch.bool)
    for a in range(3):
        keep &= (f0[a] >= 0) & (f0[a] < dims[a] - 1)
    sel = keep.nonzero(as_tuple=True)[0]
    g = [a[sel] for a in g]
    f0 = [a[sel] for a in f0]
    i, j, k = (a.to(torch.int64) for a in f0)
    c = [tsdf[brick_voxel_index(i + (q >> 2), j + ((q >> 1) & 1), k + (q & 1), dims, table)].to(_F32)
         for q in range(8)]
    obs = torch.ones(sel.numel(), dtype=torch.bool)
    for v in c:
        obs &= v.abs() < 1
    sel = sel[obs]
    c = [v[obs] for v in c]
    u, v, w = (g[a][obs] - f0[a][obs] for a in range(3))
    x, y, z = x[sel], y[sel], z[sel]
    x00 = c[0] + u * (c[4] - c[0])
    x01 = c[1] + u * (c[5] - c[1])
    x10 = c[2] + u * (c[6] - c[2])
    x11 = c[3] + u * (c[7] - c[3])
    d00, d01, d10, d11 = c[4] - c[0], c[5] - c[1], c[6] - c[2], c[7] - c[3]
    xy0 = x00 + v * (x10 - x00)
    xy1 = x01 + v * (x11 - x01)
    dxy0 = d00 + v * (d10 - d00)
    dxy1 = d01 + v * (d11 - d01)
    ey0, ey1 = x10 - x00, x11 - x01
    val = xy0 + w * (xy1 - xy0)
    dvx = dxy0 + w * (dxy1 - dxy0)
    dvy = ey0 + w * (ey1 - ey0)
    dvz = xy1 - xy0
    nw = (gs * dvx, gs * dvy, gs * dvz)
    n = [(R[0, a] * nw[0] + R[1, a] * nw[1]) + R[2, a] * nw[2] for a in range(3)]
    valid[sel] = True
    r_out[sel] = tr * val
    J_out[sel] = torch.stack([n[0], n[1], n[2], y * n[2] - z * n[1], z * n[0] - x * n[2], x * n[1] - y * n[0]], 1)
    return valid, r_out, J_out


def huber(r: torch.Tensor, delta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, cost) of residuals ``r`` under the Huber loss with threshold ``delta`` (float32)."""
    d = torch.tensor(delta, dtype=_F32)
    ar = r.abs()
    inl = ar <= d
    w = torch.where(inl, torch.ones_like(r), d / torch.maximum(ar, d))
    cost = torch.where(inl, 0.5 * r * r, d * (ar - 0.5 * d))
    return w, cost


@torch.no_grad()
def refine_accumulate(points: torch.Tensor, pose: np.ndarray, tsdf: torch.Tensor, dims: tuple[int, int, int],
                      geom: torch.Tensor, trunc: float, huber_delta: float,
                      table: torch.Tensor | None = None) -> RefineTerms:
    """Gauss-Newton terms of the dense point-to-TSDF refinement (``kernels/refine/refine_impl.h``) from
    :func:`refine_residuals` with Huber weights: H = sum w J J^T, g = sum w J r, Huber cost, count, summed in the
    kernel's packed layout (H upper triangle row-major, g, cost, count). Float32 per point (as the scalar kernel),
    float64 sums. ``table``: brick table of a sparse volume."""
    out = np.zeros(REFINE_PACKED)
    valid, r, J = refine_residuals(points, pose, tsdf, dims, geom, trunc, table)
    r, J = r[valid], J[valid]
    if r.numel() == 0:
        return RefineTerms.unpack(out)
    wt, cost = huber(r, huber_delta)
    q = 0
    for a in range(6):
        wj = wt * J[:, a]
        for b in range(a, 6):
            out[q] = float((wj * J[:, b]).double().sum())
            q += 1
        out[21 + a] = float((wj * r).double().sum())
    out[27] = float(cost.double().sum())
    out[28] = float(r.numel())
    return RefineTerms.unpack(out)


def register_depth(depth: np.ndarray, depth_intr: tuple[float, float, float, float], T_color_depth: np.ndarray,
                   color_intr: tuple[float, float, float, float], color_size: tuple[int, int],
                   max_rel_jump: float = 0.05, max_extent: int = 64) -> np.ndarray:
    """Depth (pinhole, metres) warped into the colour camera: the oracle of ``kernels/register``.

    Samples are projected into the colour camera; the two triangles of every 2x2 quad whose raw depths
    differ by at most ``max_rel_jump`` (relative) are rasterised (pixel centres inside, inverse depth
    interpolated) with a z-buffer; samples in no drawn triangle are splatted to their nearest pixel where no
    triangle landed. Returns [Hc, Wc] float32 metres (0 = no depth).
    """
    f32 = np.float32
    d = np.ascontiguousarray(depth, dtype=f32)
    hd, wd = d.shape
    Wc, Hc = int(color_size[0]), int(color_size[1])
    dfx, dfy, dcx, dcy = (f32(v) for v in depth_intr)
    cfx, cfy, ccx, ccy = (f32(v) for v in color_intr)
    T = np.asarray(T_color_depth, dtype=f32)
    valid = (d > 0) & (d < np.inf)
    r, c = np.mgrid[0:hd, 0:wd].astype(f32)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        x = (c - dcx) / dfx * d
        y = (r - dcy) / dfy * d
        X = ((T[0, 0] * x + T[0, 1] * y) + T[0, 2] * d) + T[0, 3]
        Y = ((T[1, 0] * x + T[1, 1] * y) + T[1, 2] * d) + T[1, 3]
        Z = ((T[2, 0] * x + T[2, 1] * y) + T[2, 2] * d) + T[2, 3]
        ok = valid & (Z > f32(1e-6))
        pu = np.where(ok, cfx * X / Z + ccx, f32(0)).astype(f32).ravel()
        pv = np.where(ok, cfy * Y / Z + ccy, f32(0)).astype(f32).ravel()
        pz = np.where(ok, Z, f32(0)).astype(f32).ravel()
    draw = np.where(valid, d, f32(0)).ravel()
    zbuf = np.full(Hc * Wc, np.inf, dtype=f32)
    used = np.zeros(hd * wd, bool)
    a = (np.arange(hd - 1)[:, None] * wd + np.arange(wd - 1)[None, :]).ravel()
    for tri in ((a, a + 1, a + wd), (a + 1, a + wd + 1, a + wd)):
        i0, i1, i2 = tri
        z0, z1, z2 = pz[i0], pz[i1], pz[i2]
        good = (z0 > 0) & (z1 > 0) & (z2 > 0)
        d0, d1, d2 = draw[i0], draw[i1], draw[i2]
        dmin = np.minimum(d0, np.minimum(d1, d2))
        dmax = np.maximum(d0, np.maximum(d1, d2))
        good &= ~(dmax - dmin > f32(max_rel_jump) * dmin)
        u0, v0, u1, v1, u2, v2 = pu[i0], pv[i0], pu[i1], pv[i1], pu[i2], pv[i2]
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        degenerate = good & ~(np.abs(area) > f32(1e-12))
        umin, umax = np.minimum(u0, np.minimum(u1, u2)), np.maximum(u0, np.maximum(u1, u2))
        vmin, vmax = np.minimum(v0, np.minimum(v1, v2)), np.maximum(v0, np.maximum(v1, v2))
        drawn = good & ~degenerate & ~((umax - umin > max_extent) | (vmax - vmin > max_extent))
        for ids in (i0, i1, i2):
            used[ids[drawn | degenerate]] = True
        k = np.nonzero(drawn)[0]
        if not len(k):
            continue
        u0, v0, u1, v1, u2, v2 = u0[k], v0[k], u1[k], v1[k], u2[k], v2[k]
        inv_area = f32(1) / area[k]
        iz0, iz1, iz2 = f32(1) / z0[k], f32(1) / z1[k], f32(1) / z2[k]
        x0 = np.maximum(np.ceil(umin[k]).astype(np.int64), 0)
        x1 = np.minimum(np.floor(umax[k]).astype(np.int64), Wc - 1)
        y0 = np.maximum(np.ceil(vmin[k]).astype(np.int64), 0)
        y1 = np.minimum(np.floor(vmax[k]).astype(np.int64), Hc - 1)
        span_x = int(max(0, (x1 - x0).max() + 1)) if len(k) else 0
        span_y = int(max(0, (y1 - y0).max() + 1)) if len(k) else 0
        for oy in range(span_y):
            for ox in range(span_x):
                px, py = x0 + ox, y0 + oy
                inb = (px <= x1) & (py <= y1)
                fx, fy = px.astype(f32), py.astype(f32)
                w0 = ((u1 - fx) * (v2 - fy) - (u2 - fx) * (v1 - fy)) * inv_area
                w1 = ((u2 - fx) * (v0 - fy) - (u0 - fx) * (v2 - fy)) * inv_area
                w2 = f32(1) - w0 - w1
                eps = f32(-1e-5)
                inside = inb & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
                iz = (w0 * iz0 + w1 * iz1) + w2 * iz2
                inside &= iz > 0
                if inside.any():
                    np.minimum.at(zbuf, py[inside] * Wc + px[inside], f32(1) / iz[inside])
    covered = np.isfinite(zbuf)
    iso = np.nonzero(~used & (pz > 0))[0]
    uf, vf = np.floor(pu[iso] + f32(0.5)), np.floor(pv[iso] + f32(0.5))
    inb = (uf >= 0) & (uf < Wc) & (vf >= 0) & (vf < Hc)
    iso, uf, vf = iso[inb], uf[inb].astype(np.int64), vf[inb].astype(np.int64)
    o = vf * Wc + uf
    keep = ~covered[o]
    np.minimum.at(zbuf, o[keep], pz[iso[keep]])
    return np.where(np.isfinite(zbuf), zbuf, f32(0)).reshape(Hc, Wc).astype(f32)
