"""Camera trajectories inside a synthetic room, deterministic from a seed.

Every generator returns ``[N, 4, 4]`` poses ``T_world_cam`` (camera-to-world, OpenCV camera axes:
x right, y down, z forward) sampled at ``fps``. Positions are sums of sinusoids around a centre
in the scene's ``free_box`` (so the camera keeps ``scene.clearance`` metres, 0.5 m by default,
from every surface); orientations are yaw / pitch / roll about the world z-up axis with the
pitch kept in [-45, +20] deg so the view holds room content, never the bare ceiling. The time
scale of each path is calibrated on the sampled poses so that ``motion_stats`` reports the
requested mean speeds.

Kinds (``make_trajectory(kind, ...)``):

- ``smooth``: handheld scan, ~17 deg/s and ~0.3 m/s.
- ``fast``: FastCaMo-like, 54 deg/s mean angular speed and up to 1.7 m/s (less in small rooms:
  the path oscillates within the free box, and the frequency is capped at ``max_freq_hz``).
- ``shake``: the smooth path plus sudden jolts (damped 6-12 Hz oscillations of 2-6 deg and
  1-3 cm, ~1 per second), ETH3D-like.
- ``fast_rotation``: turning on the spot, yaw rate >= 90 deg/s (120 by default), < 0.1 m/s.
- ``walk``: (multi-room scenes, :func:`profusion_live.synth.rooms.make_rooms`) walking through every
  room at a steady handheld pace (1 m/s by default, or as fast as ``n_frames`` asks), looking ahead and
  around (+-45 deg sweeps, straighter through doorways); :func:`walk_frames` gives the frame count
  of a walk at a given speed.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from profusion_live.geometry.se3 import make_se3, rotation_angle
from profusion_live.synth.scene import Scene

MOTIONS = ("smooth", "fast", "shake", "fast_rotation", "walk")


# ---------------------------------------------------------------------- rotations
def look_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R_world_cam (...x3x3) of an OpenCV camera looking along (yaw, pitch) in a z-up world, then
    rolled by ``roll`` about its optical axis. yaw = 0, pitch = 0 looks along +x."""
    yaw, pitch, roll = np.broadcast_arrays(np.asarray(yaw, float), np.asarray(pitch, float), np.asarray(roll, float))
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    z = np.stack([cp * cy, cp * sy, sp], -1)                  # forward
    x = np.stack([sy, -cy, np.zeros_like(sy)], -1)           # right = forward x up (normalised)
    y = np.cross(z, x)                                        # down
    cr, sr = np.cos(roll)[..., None], np.sin(roll)[..., None]
    xr, yr = cr * x + sr * y, -sr * x + cr * y
    return np.stack([xr, yr, z], -1)


def _poses(pos: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    R = look_rotation(yaw, pitch, roll)
    T = np.tile(np.eye(4), (len(pos), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pos
    return T


# ---------------------------------------------------------------------- statistics
def motion_stats(poses: np.ndarray, fps: float = 30.0) -> dict:
    """Speeds of a pose sequence: mean / max / p95 angular speed (deg/s, from the relative
    rotation between consecutive frames), mean / max linear speed (m/s), mean |yaw rate| about
    world z (deg/s), path length, total rotation and per-frame maxima."""
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must be Nx4x4, got {P.shape}")
    n = len(P)
    out: dict = {"n_frames": int(n), "fps": float(fps), "duration_s": float(max(0, n - 1) / fps)}
    if n < 2:
        out.update(mean_angular_speed_deg_s=0.0, max_angular_speed_deg_s=0.0, p95_angular_speed_deg_s=0.0,
                   mean_linear_speed_m_s=0.0, max_linear_speed_m_s=0.0, mean_yaw_rate_deg_s=0.0,
                   path_length_m=0.0, total_rotation_deg=0.0, max_rotation_per_frame_deg=0.0,
                   max_translation_per_frame_m=0.0)
        return out
    R = P[:, :3, :3]
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    ang = np.degrees(rotation_angle(rel))
    dt = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    fwd = R[:, :, 2]
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    yaw_rate = np.degrees(np.abs(np.diff(yaw))) * fps
    out.update(
        mean_angular_speed_deg_s=float(ang.mean() * fps),
        max_angular_speed_deg_s=float(ang.max() * fps),
        p95_angular_speed_deg_s=float(np.percentile(ang, 95) * fps),
        mean_linear_speed_m_s=float(dt.mean() * fps),
        max_linear_speed_m_s=float(dt.max() * fps),
        mean_yaw_rate_deg_s=float(yaw_rate.mean()),
        path_length_m=float(dt.sum()),
        total_rotation_deg=float(ang.sum()),
        max_rotation_per_frame_deg=float(ang.max()),
        max_translation_per_frame_m=float(dt.max()),
    )
    return out


# ---------------------------------------------------------------------- building blocks
def _sines(rng: np.random.Generator, n_terms: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random (relative) frequencies, amplitudes (sum 1) and phases of a sum of sinusoids."""
    f = rng.uniform(0.6, 1.6, n_terms)
    a = rng.uniform(0.5, 1.0, n_terms)
    a /= a.sum()
    ph = rng.uniform(0, 2 * np.pi, n_terms)
    return f, a, ph


def _eval(t: np.ndarray, terms: tuple[np.ndarray, np.ndarray, np.ndarray], scale: float) -> np.ndarray:
    f, a, ph = terms
    return (a[None, :] * np.sin(2 * np.pi * f[None, :] * scale * t[:, None] + ph[None, :])).sum(axis=1)


def _calibrate(build: Callable[[float], np.ndarray], measure: Callable[[np.ndarray], float],
               target: float, s0: float = 1.0, iters: int = 40) -> tuple[float, np.ndarray]:
    """Time scale ``s`` with ``measure(build(s)) ~= target``: bracket, then bisect in log(s)
    (speed grows with s, though not linearly for short sequences of slow sinusoids)."""
    lo, hi = s0, s0
    m_lo = m_hi = measure(build(s0))
    for _ in range(40):                       # bracket
        if m_lo > target:
            hi, m_hi = lo, m_lo
            lo /= 2.0
            m_lo = measure(build(lo))
        elif m_hi < target:
            lo, m_lo = hi, m_hi
            hi *= 2.0
            m_hi = measure(build(hi))
        else:
            break
    s = lo
    for _ in range(iters):                    # bisect
        s = float(np.sqrt(lo * hi))
        m = measure(build(s))
        if abs(m - target) <= 0.002 * target:
            break
        if m < target:
            lo = s
        else:
            hi = s
    return s, build(s)


def _centre_and_half(scene: Scene, rng: np.random.Generator, frac: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(v, float) for v in scene.free_box)
    half = np.maximum((hi - lo) / 2.0, 0.0)
    centre = (lo + hi) / 2.0
    centre[2] = np.clip(rng.uniform(1.2, 1.5), lo[2], hi[2]) if hi[2] >= lo[2] else centre[2]
    half[2] = min(half[2], centre[2] - lo[2], hi[2] - centre[2])
    return centre, half * frac


def _check_clearance(scene: Scene, pos: np.ndarray, min_dist: float) -> bool:
    return bool(np.all(scene.distance(pos) >= min_dist) and np.all(scene.inside_room(pos, min_dist)))


def _fit_in_scene(scene: Scene, make: Callable[[float], np.ndarray], min_dist: float | None) -> np.ndarray:
    """Call ``make(amplitude_factor)`` with 1, 0.8, 0.64, ... until every position keeps
    ``min_dist`` from the geometry."""
    md = 0.8 * scene.clearance if min_dist is None else float(min_dist)
    k = 1.0
    for _ in range(12):
        P = make(k)
        if _check_clearance(scene, P[:, :3, 3], md):
            return P
        k *= 0.8
    return make(0.0)


def _path(scene: Scene, n: int, fps: float, seed: int, *, lin_speed: float, ang_speed: float,
          yaw_amp: float, pitch_mid: float, pitch_amp: float, roll_amp: float, pos_frac: float,
          max_freq_hz: float, yaw_drift: float = 0.0, min_dist: float | None = None) -> np.ndarray:
    """Sinusoidal position + orientation path with calibrated mean linear and angular speeds."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    centre, half = _centre_and_half(scene, rng, pos_frac)
    pos_terms = [_sines(rng, 3) for _ in range(3)]
    yaw0 = rng.uniform(-np.pi, np.pi)
    ori_terms = [_sines(rng, 3) for _ in range(3)]
    drift_sign = rng.choice([-1.0, 1.0])

    def make(kamp: float) -> np.ndarray:
        h = half * kamp

        def positions(s: float) -> np.ndarray:
            return centre + np.stack([h[i] * _eval(t, pos_terms[i], s) for i in range(3)], axis=1)

        # linear: the frequency scale s (Hz of the fastest term ~1.6 s) is capped
        if lin_speed > 0 and np.any(h > 1e-3):
            s_lin, _ = _calibrate(lambda s: positions(s)[:, None, :],
                                  lambda P: float(np.linalg.norm(np.diff(P[:, 0], axis=0), axis=1).mean() * fps),
                                  lin_speed, s0=0.2)
            s_lin = min(s_lin, max_freq_hz)
        else:
            s_lin = 0.0
        pos = positions(s_lin)

        def build(s: float) -> np.ndarray:
            yaw = yaw0 + yaw_amp * _eval(t, ori_terms[0], s) + drift_sign * yaw_drift * s * t
            pitch = np.clip(pitch_mid + pitch_amp * _eval(t, ori_terms[1], s), np.radians(-45), np.radians(20))
            roll = roll_amp * _eval(t, ori_terms[2], s)
            return _poses(pos, yaw, pitch, roll)

        _, P = _calibrate(build, lambda P: motion_stats(P, fps)["mean_angular_speed_deg_s"], ang_speed, s0=0.3)
        return P

    return _fit_in_scene(scene, make, min_dist)


# ---------------------------------------------------------------------- public generators
def smooth(scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, *,
           lin_speed: float = 0.3, ang_speed: float = 17.0) -> np.ndarray:
    """Slow handheld scan (~17 deg/s, ~0.3 m/s)."""
    return _path(scene, n_frames, fps, seed, lin_speed=lin_speed, ang_speed=ang_speed,
                 yaw_amp=np.radians(50), pitch_mid=np.radians(-15), pitch_amp=np.radians(10),
                 roll_amp=np.radians(3), pos_frac=0.8, max_freq_hz=0.5, yaw_drift=0.6)


def fast(scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, *,
         lin_speed: float = 1.7, ang_speed: float = 54.0, max_freq_hz: float = 0.9) -> np.ndarray:
    """FastCaMo-like fast handheld motion: mean 54 deg/s; linear speed up to ``lin_speed``
    (oscillating within the room, so smaller rooms reach less)."""
    return _path(scene, n_frames, fps, seed, lin_speed=lin_speed, ang_speed=ang_speed,
                 yaw_amp=np.radians(70), pitch_mid=np.radians(-15), pitch_amp=np.radians(15),
                 roll_amp=np.radians(8), pos_frac=0.9, max_freq_hz=max_freq_hz, yaw_drift=0.8)


def shake(scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, *,
          jolts_per_s: float = 1.0, jolt_deg: tuple[float, float] = (2.0, 6.0),
          jolt_m: tuple[float, float] = (0.01, 0.03)) -> np.ndarray:
    """Smooth base path plus sudden jolts: damped high-frequency (6-12 Hz) rotations and shifts."""
    base = smooth(scene, n_frames, fps, seed, lin_speed=0.3, ang_speed=20.0)
    rng = np.random.default_rng(seed + 7919)
    t = np.arange(n_frames) / fps
    dur = max(t[-1], 1e-6) if n_frames > 1 else 1e-6
    n_j = max(1, rng.poisson(jolts_per_s * dur)) if n_frames > 3 else 0
    rotvec = np.zeros((n_frames, 3))
    dpos = np.zeros((n_frames, 3))
    for _ in range(n_j):
        t0 = rng.uniform(0.0, dur)
        f = rng.uniform(6.0, 12.0)
        tau = rng.uniform(0.08, 0.2)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        amp = np.radians(rng.uniform(*jolt_deg))
        dirv = rng.normal(size=3)
        dirv /= np.linalg.norm(dirv)
        tt = t - t0
        env = np.where(tt >= 0, np.exp(-np.maximum(tt, 0) / tau) * np.sin(2 * np.pi * f * np.maximum(tt, 0)), 0.0)
        rotvec += env[:, None] * amp * axis[None, :]
        dpos += env[:, None] * rng.uniform(*jolt_m) * dirv[None, :]
    out = base.copy()
    from scipy.spatial.transform import Rotation
    Rj = Rotation.from_rotvec(rotvec).as_matrix()          # camera-frame jolts
    out[:, :3, :3] = np.einsum("nij,njk->nik", base[:, :3, :3], Rj)
    out[:, :3, 3] = base[:, :3, 3] + dpos
    return out


def fast_rotation(scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, *,
                  yaw_rate: float = 120.0) -> np.ndarray:
    """Turning on the spot: mean |yaw rate| ``yaw_rate`` deg/s (one direction, +-20 % modulation),
    small pitch/roll wobble, a few cm of translation."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    centre, half = _centre_and_half(scene, rng, 0.9)
    sign = rng.choice([-1.0, 1.0])
    ph = rng.uniform(0, 2 * np.pi, 6)
    w = np.radians(yaw_rate)
    f_mod = rng.uniform(0.3, 0.6)
    # integral of w * (1 + 0.2 sin(2 pi f t + ph))
    yaw = rng.uniform(-np.pi, np.pi) + sign * (w * t - w * 0.2 / (2 * np.pi * f_mod)
                                              * (np.cos(2 * np.pi * f_mod * t + ph[0]) - np.cos(ph[0])))
    pitch = np.radians(-12) + np.radians(8) * np.sin(2 * np.pi * 0.7 * t + ph[1])
    roll = np.radians(3) * np.sin(2 * np.pi * 0.9 * t + ph[2])
    r = np.minimum(0.05, half)
    pos = centre + np.stack([r[0] * np.sin(2 * np.pi * 0.4 * t + ph[3]), r[1] * np.sin(2 * np.pi * 0.5 * t + ph[4]),
                             r[2] * np.sin(2 * np.pi * 0.3 * t + ph[5])], axis=1)
    return _poses(pos, yaw, pitch, roll)


# ---------------------------------------------------------------------- walks through multi-room scenes
WALK_HEIGHT = 1.45
"""Camera height (metres) of a walk, +- a few cm of slow drift and step bob."""


def _chaikin(P: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Corner cutting (1/4, 3/4) of an open polyline, end points kept."""
    for _ in range(iterations):
        q = 0.75 * P[:-1] + 0.25 * P[1:]
        r = 0.25 * P[:-1] + 0.75 * P[1:]
        P = np.concatenate([P[:1], np.stack([q, r], 1).reshape(-1, P.shape[1]), P[-1:]])
    return P


def _walk_path(scene: Scene, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed floor path (Mx2), its cumulative arc length (M) and the door centres passed (Dx2)."""
    from profusion_live.synth.rooms import walk_waypoints

    if scene.layout is None:
        raise ValueError("the 'walk' motion needs a multi-room scene (synth.rooms.make_rooms / --scene rooms)")
    wp, doors = walk_waypoints(scene.layout, seed, scene.clearance)
    P = _chaikin(wp)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    return P, s, doors


def walk_frames(scene: Scene, seed: int = 0, speed: float = 1.0, fps: float = 30.0) -> int:
    """Frames of a ``walk`` through ``scene`` at ``speed`` m/s (steady pace; 1 s to start and to stop)."""
    if speed <= 0:
        raise ValueError(f"walking speed must be positive, got {speed}")
    _, s, _ = _walk_path(scene, seed)
    return int(np.ceil((s[-1] / speed + 1.0) * fps)) + 1


def walk(scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, *, sweep_deg: float = 45.0) -> np.ndarray:
    """Walk through every room of a multi-room scene in ``n_frames`` frames: a smoothed path through the
    rooms' free centres and straight through the doors, at a steady pace (1 s speeding up and slowing
    down at the ends); the view follows the walking direction (smoothed over ~1 s) plus slow
    +-``sweep_deg`` looks to the sides (narrowed near doorways, so that the camera looks through them and
    not at the wall beside them), a pitch of -12 +- 7 deg and a little roll."""
    P, s, doors = _walk_path(scene, seed)
    rng = np.random.default_rng(seed + 31337)
    n = int(n_frames)
    t = np.arange(n) / fps
    T = max(t[-1], 1e-9)
    tau = min(1.0, T / 4)                                    # ramps of the trapezoidal speed profile
    v = np.clip(np.minimum(t, T - t) / max(tau, 1e-9), 0.0, 1.0)
    u = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]))]) if n > 1 else np.zeros(1)
    dist = u / max(u[-1], 1e-12) * s[-1]
    xy = np.stack([np.interp(dist, s, P[:, 0]), np.interp(dist, s, P[:, 1])], axis=1)
    # walking direction from the path itself (defined during the ramps too), smoothed over ~1 s
    ahead = np.stack([np.interp(np.minimum(dist + 0.3, s[-1]), s, P[:, 0]),
                      np.interp(np.minimum(dist + 0.3, s[-1]), s, P[:, 1])], axis=1)
    back = np.stack([np.interp(np.maximum(dist - 0.3, 0.0), s, P[:, 0]),
                     np.interp(np.maximum(dist - 0.3, 0.0), s, P[:, 1])], axis=1)
    dirv = ahead - back
    heading = np.unwrap(np.arctan2(dirv[:, 1], dirv[:, 0]))
    sig = 0.5 * fps
    k = np.arange(-int(3 * sig), int(3 * sig) + 1)
    g = np.exp(-0.5 * (k / sig) ** 2)
    g /= g.sum()
    heading = np.convolve(np.pad(heading, len(k) // 2, mode="edge"), g, mode="valid")[:n]
    # looks to the sides, narrowed within ~1.5 m of a doorway
    ph = rng.uniform(0, 2 * np.pi, 6)
    d_door = (np.min(np.linalg.norm(xy[:, None, :] - doors[None, :, :], axis=2), axis=1) if len(doors)
              else np.full(n, np.inf))
    env = np.clip((d_door - 0.4) / 1.2, 0.15, 1.0)
    env = np.convolve(np.pad(env, len(k) // 2, mode="edge"), g, mode="valid")[:n]
    sweep = np.radians(sweep_deg) * env * (0.75 * np.sin(2 * np.pi * 0.11 * t + ph[0])
                                           + 0.25 * np.sin(2 * np.pi * 0.23 * t + ph[1]))
    yaw = heading + sweep
    pitch = np.radians(-12.0) + np.radians(7.0) * np.sin(2 * np.pi * 0.17 * t + ph[2])
    roll = np.radians(3.0) * np.sin(2 * np.pi * 0.3 * t + ph[3])
    z = WALK_HEIGHT + 0.05 * np.sin(2 * np.pi * 0.07 * t + ph[4]) + 0.012 * np.sin(2 * np.pi * 1.8 * t + ph[5]) * v
    pos = np.concatenate([xy, z[:, None]], axis=1)
    return _poses(pos, yaw, pitch, roll)


_GENERATORS: dict[str, Callable[..., np.ndarray]] = {
    "smooth": smooth, "fast": fast, "shake": shake, "fast_rotation": fast_rotation, "walk": walk,
}


def make_trajectory(kind: str, scene: Scene, n_frames: int, fps: float = 30.0, seed: int = 0, **kw) -> np.ndarray:
    """Poses [N, 4, 4] (camera-to-world) of motion ``kind`` (one of ``MOTIONS``)."""
    if kind not in _GENERATORS:
        raise ValueError(f"unknown motion {kind!r}; choose one of {', '.join(MOTIONS)}")
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return _GENERATORS[kind](scene, int(n_frames), float(fps), int(seed), **kw)


def drop_frames(indices: int | np.ndarray, rate: float, seed: int = 0) -> np.ndarray:
    """Frame indices kept after dropping a share ``rate`` of them at random (the first frame is
    always kept). ``indices`` is a count ``n`` (meaning ``range(n)``) or an array of indices."""
    idx = np.arange(int(indices)) if isinstance(indices, (int, np.integer)) else np.asarray(indices, dtype=np.int64)
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"drop rate must be in [0, 1), got {rate}")
    if rate == 0.0 or len(idx) <= 1:
        return idx.copy()
    rng = np.random.default_rng(seed)
    keep = rng.uniform(size=len(idx)) >= rate
    keep[0] = True
    return idx[keep]


__all__ = [
    "MOTIONS",
    "drop_frames",
    "fast",
    "fast_rotation",
    "look_rotation",
    "make_se3",
    "make_trajectory",
    "motion_stats",
    "shake",
    "smooth",
    "walk",
    "walk_frames",
]
