"""The workload the kernel benchmarks share (``bench_kernels.py``, ``bench_sparse.py``): the first frames of TUM
fr1/desk from the shared data (or a synthetic scene where it is absent) and the RO fitness inputs on them.

Imported by the scripts beside it (their folder is on ``sys.path`` when they run).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from profusion_live.geometry import quat_to_rot

ROOT = Path(__file__).resolve().parents[1]
# the shared data beside the checkout (../shared), also from a worktree one level deeper
SHARED = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
              ROOT.parent / "shared" / "data")
DATA = SHARED / "tum_fr1_desk_first9"
TUM_INTR = (517.3, 516.5, 318.6, 255.3)
SIZES = [(10240, 32), (3072, 16), (1024, 8)]  # (K, pixel stride) -> N ~ 300 / 1200 / 4800


def load_frames(n, data: Path | None = None):
    """[(depth [H,W] f32 m, color [H,W,3] u8, T_world_cam)] from TUM (``data``, default :data:`DATA`), or a
    synthetic box scene; and which of the two."""
    data = DATA if data is None else data
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None and (data / "depth.txt").exists():
        from profusion_live.util import read_image

        def rows(name):
            return [ln.split() for ln in (data / name).read_text().splitlines() if ln.strip() and ln[0] != "#"]
        dep, rgb, gt = rows("depth.txt"), rows("rgb.txt"), rows("groundtruth.txt")
        gt_t = np.array([float(r[0]) for r in gt])
        rgb_t = np.array([float(r[0]) for r in rgb])
        out = []
        for r in dep[:n]:
            t = float(r[0])
            d = read_image(data / r[1]).astype(np.float32) / 5000.0
            c = read_image(data / rgb[int(np.abs(rgb_t - t).argmin())][1])[:, :, ::-1]
            g = [float(x) for x in gt[int(np.abs(gt_t - t).argmin())][1:]]
            T = np.eye(4)
            T[:3, :3] = quat_to_rot(g[3:7])
            T[:3, 3] = g[:3]
            out.append((torch.from_numpy(d), torch.from_numpy(np.ascontiguousarray(c)), T))
        return out, "TUM fr1/desk"
    H, W = 480, 640
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    out = []
    for i in range(n):
        d = (1.5 + 0.5 * np.sin(u / 60.0 + 0.1 * i) + 0.3 * np.cos(v / 45.0)).astype(np.float32)
        T = np.eye(4)
        T[0, 3] = 0.01 * i
        out.append((torch.from_numpy(d), torch.full((H, W, 3), 128, dtype=torch.uint8), T))
    return out, "synthetic"


def ro_fitness_inputs(frames, sizes=SIZES, seed: int = 0):
    """RO fitness on the last of ``frames`` (fused into the volume being measured), against the one before:
    ``(pose, ref_cw, [(K, pts, particles)])`` with ``pose`` the last frame's ground truth ``T_world_cam``,
    ``ref_cw`` the previous frame's ``T_cam_world`` (float32), and per ``(K, stride)`` of ``sizes`` the valid
    points of every ``stride``-th pixel from (5, 5) in the camera frame [N,3] and ``K`` candidates around the
    ground truth (unit 6-vectors scaled by U^(1/6), uniform in the unit 6-ball; the first one zero), drawn in
    that order from one generator seeded ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    depth, _, T = frames[-1]
    ref_cw = torch.from_numpy(np.linalg.inv(frames[-2][2])).float()
    pose = torch.from_numpy(T).float()
    fx, fy, cx, cy = TUM_INTR
    out = []
    for K, stride in sizes:
        H, W = depth.shape
        v, u = torch.meshgrid(torch.arange(5, H, stride), torch.arange(5, W, stride), indexing="ij")
        d = depth[v, u]
        ok = d > 0
        d, uu, vv = d[ok], u[ok].float(), v[ok].float()
        pts = torch.stack([(uu - cx) / fx * d, (vv - cy) / fy * d, d], 1).contiguous()
        p = torch.randn(K, 6, generator=gen)
        p = p / p.norm(dim=1, keepdim=True) * torch.rand(K, 1, generator=gen) ** (1 / 6)
        p[0] = 0
        out.append((K, pts, p))
    return pose, ref_cw, out
