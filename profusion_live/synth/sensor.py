"""Sensor models applied to rendered frames: ``raw`` (perfect) and ``noisy`` (Kinect-like).

``noisy`` (all draws from ``numpy.random.default_rng((seed, frame_index))``, so deterministic):

- **Axial depth noise**: Gaussian, ``sigma(z) = 0.0012 + 0.0019 * (z - 0.4)**2`` metres
  (Nguyen, Izadi & Lovell 2012, Kinect v1 fit; ``depth_sigma``).
- **Grazing-angle holes**: a pixel whose viewing ray meets the surface at angle theta from the
  normal is dropped with probability ``clip((theta - 70 deg) / (85 deg - 70 deg), 0, 1)``.
- **Depth-edge holes**: pixels next to a depth discontinuity (a 4-neighbour differs by more than
  ``max(0.04 m, 0.03 z)``) are dropped, on both sides, with probability 0.8.
- **Range**: depth outside [0.3, 8.0] m is invalid; plus 0.2 % random dropouts.
- **Quantisation**: 1 mm (``round(z * 1000) / 1000``; exact in the 1/5000 m storage too).
- **Motion blur** of the colour image: the pixel motion over the exposure (``exposure_s``, 20 ms
  by default, centred on the frame time) is estimated from the depth and the neighbouring GT pose,
  and the image is averaged along it (box kernel, one sample per ~1.5 px, at most 12; ``cv2.remap``).
- **Exposure jitter**: per-frame gain ``~ N(1, 0.05)`` clipped to [0.85, 1.15], plus Gaussian read
  noise of 1.5 grey levels.

``raw`` returns depth and colour unchanged (depth is only quantised to 1/5000 m on storage).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from profusion_live.frame import Intrinsics
from profusion_live.synth.render import pixel_dirs

SENSORS = ("raw", "noisy")


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Std (metres) of the axial depth noise at z-depth ``z``: 0.0012 + 0.0019 (z - 0.4)^2."""
    z = np.asarray(z, dtype=np.float64)
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def grazing_drop_probability(theta_deg: np.ndarray, start_deg: float = 70.0, full_deg: float = 85.0) -> np.ndarray:
    """Hole probability at incidence angle ``theta_deg`` (0 = ray along the normal)."""
    th = np.asarray(theta_deg)
    return np.clip((th - th.dtype.type(start_deg)) * th.dtype.type(1.0 / (full_deg - start_deg)), 0.0, 1.0)


@dataclass(frozen=True)
class NoisyParams:
    """Parameters of the ``noisy`` sensor (see the module docstring)."""

    depth_noise: bool = True
    grazing_start_deg: float = 70.0
    grazing_full_deg: float = 85.0
    edge_abs_m: float = 0.04
    edge_rel: float = 0.03
    edge_drop_p: float = 0.8
    z_min: float = 0.3
    z_max: float = 8.0
    random_dropout: float = 0.002
    quant_m: float = 0.001
    exposure_s: float = 0.02
    max_blur_samples: int = 12
    gain_sigma: float = 0.05
    read_noise: float = 1.5


def pixel_motion(depth: np.ndarray, K: Intrinsics, T_world_cam: np.ndarray, T_world_other: np.ndarray) -> np.ndarray:
    """Per-pixel image motion (HxWx2 float32, pixels) of the surface seen at each pixel when the
    camera moves from ``T_world_cam`` to ``T_world_other``: ``proj_other(X) - (u, v)``.
    Pixels without depth get 0."""
    d = pixel_dirs(K)
    H, W = depth.shape
    X = d * depth[..., None]                                           # camera frame
    T_o_c = np.linalg.inv(np.asarray(T_world_other, float)) @ np.asarray(T_world_cam, float)
    R, t = T_o_c[:3, :3].astype(np.float32), T_o_c[:3, 3].astype(np.float32)
    Y = X @ R.T + t
    z = Y[..., 2]
    ok = (depth > 0) & (z > 1e-3)
    zs = np.where(ok, z, 1.0)
    u2 = K.fx * Y[..., 0] / zs + K.cx
    v2 = K.fy * Y[..., 1] / zs + K.cy
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    flow = np.stack([u2 - uu, v2 - vv], axis=-1).astype(np.float32)
    flow[~ok] = 0.0
    return flow


def motion_blur(color: np.ndarray, flow_exposure: np.ndarray, max_samples: int = 12) -> np.ndarray:
    """Average ``color`` along each pixel's motion during the exposure.

    ``flow_exposure`` (HxWx2) is how far the scene moves in the image over the exposure; the
    exposure is centred on the frame time, so samples run over ``(u, v) + s * flow`` for
    ``s`` in [-1/2, 1/2]. Occlusion changes within the exposure are ignored.
    """
    mag = np.sqrt(flow_exposure[..., 0] ** 2 + flow_exposure[..., 1] ** 2) if flow_exposure.size else None
    length = float(np.percentile(mag[::4, ::4], 99)) if mag is not None else 0.0
    n = int(min(max_samples, np.ceil(length / 1.5)))          # one sample per ~1.5 px of motion
    if length < 1.0:
        return color.copy()
    n = max(n, 2)
    H, W = color.shape[:2]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    base = np.stack([uu, vv], axis=-1)
    acc = np.zeros((H, W, 3), dtype=np.uint16)
    for s in (np.arange(n) + 0.5) / n - 0.5:
        m = base + np.float32(s) * flow_exposure
        acc += np.asarray(cv2.remap(color, m, None, interpolation=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE), dtype=np.uint16)
    return ((acc + n // 2) // n).astype(np.uint8)


def noisy_depth(depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator,
                p: NoisyParams = NoisyParams()) -> np.ndarray:
    """Kinect-like depth from a perfect z-depth image (see the module docstring)."""
    z = depth.astype(np.float32)
    valid = z > 0
    out = z.copy()
    if p.depth_noise:
        sig = (np.float32(0.0012) + np.float32(0.0019) * (z - np.float32(0.4)) ** 2)
        out += rng.standard_normal(z.shape, dtype=np.float32) * sig
    # grazing angles
    theta = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    u = rng.random(z.shape, dtype=np.float32)
    drop = u < grazing_drop_probability(theta, p.grazing_start_deg, p.grazing_full_deg)
    # depth discontinuities (4-neighbourhood, both sides)
    thr = np.maximum(np.float32(p.edge_abs_m), np.float32(p.edge_rel) * z)
    edge = np.zeros(z.shape, dtype=bool)
    dx = np.abs(np.diff(z, axis=1))
    dy = np.abs(np.diff(z, axis=0))
    ex = dx > np.minimum(thr[:, 1:], thr[:, :-1])
    ey = dy > np.minimum(thr[1:, :], thr[:-1, :])
    edge[:, 1:] |= ex
    edge[:, :-1] |= ex
    edge[1:, :] |= ey
    edge[:-1, :] |= ey
    u2 = rng.random(z.shape, dtype=np.float32)
    drop |= edge & (u2 < p.edge_drop_p)
    drop |= u2 >= np.float32(1.0 - p.random_dropout)          # independent of the edge draw
    drop |= (out < p.z_min) | (out > p.z_max) | ~valid
    out = (np.round(out.astype(np.float64) / p.quant_m) * p.quant_m).astype(np.float32)
    out[drop] = 0.0
    return out


def noisy_color(color: np.ndarray, rng: np.random.Generator, flow_exposure: np.ndarray | None,
                p: NoisyParams = NoisyParams()) -> np.ndarray:
    """Motion blur + per-frame gain + read noise."""
    img = motion_blur(color, flow_exposure, p.max_blur_samples) if flow_exposure is not None else color
    gain = float(np.clip(rng.normal(1.0, p.gain_sigma), 0.85, 1.15))
    f = img.astype(np.float32) * np.float32(gain)
    if p.read_noise > 0:
        f += rng.standard_normal(f.shape, dtype=np.float32) * np.float32(p.read_noise)
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def apply_sensor(sensor: str, depth: np.ndarray, color: np.ndarray, cos_incidence: np.ndarray, *,
                 intrinsics: Intrinsics, T_world_cam: np.ndarray, T_world_neighbor: np.ndarray | None = None,
                 neighbor_dt: float = 1.0 / 30.0, seed: int = 0, frame_index: int = 0,
                 params: NoisyParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(depth, color)`` as the sensor ``sensor`` ("raw" or "noisy") would give them.

    ``T_world_neighbor`` is the GT pose ``neighbor_dt`` seconds away (negative: earlier); it gives
    the camera velocity for the motion blur. Without it there is no blur.
    """
    if sensor == "raw":
        return depth, color
    if sensor != "noisy":
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    p = params or NoisyParams()
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, int(frame_index)])
    flow = None
    if T_world_neighbor is not None and p.exposure_s > 0 and neighbor_dt != 0:
        fl = pixel_motion(depth, intrinsics, T_world_cam, T_world_neighbor)
        # motion of the scene in the image over the exposure, in the direction of time
        flow = fl * np.float32(p.exposure_s / neighbor_dt)
    d = noisy_depth(depth, cos_incidence, rng, p)
    c = noisy_color(color, rng, flow, p)
    return d, c
