"""Configuration: frozen dataclasses, defaults in ``configs/default.yaml``, CLI overrides.

Every field has a docstring-style comment; ``Config.to_dict()`` is what lands in ``config.yaml``
beside every output. Values ``null`` mean "choose from the dataset scale" (see ``resolve``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import yaml

from profusion_live.errors import ConfigError

DEFAULT_YAML = Path(__file__).parent / "configs" / "default.yaml"


@dataclass(frozen=True)
class VolumeConfig:
    voxel_size: float | None = None
    """Voxel edge in metres; null = by dataset scale (1 cm TUM/ETH3D-like, 2 cm rooms)."""
    trunc: float | None = None
    """Truncation distance in metres; null = 4 voxels (at least 3 cm)."""
    dims: tuple[int, int, int] | None = None
    """Grid size in voxels (rounded up to multiples of 8); null = by dataset scale."""
    first_cam: tuple[float, float, float] = (0.5, 0.5, 0.25)
    """Where the first camera sits inside the grid, as fractions of its extent (x, y, z)."""
    depth_min: float = 0.1
    """Depth below this (metres) is ignored."""
    depth_max: float = 8.0
    """Depth beyond this (metres) is ignored (the reference drops depth beyond 8 m)."""
    max_weight: int = 40
    """Cap of the per-voxel fusion weight."""
    mark_stride: int = 2
    """Pixel stride used to find the bricks a frame touches."""
    carve_free_space: bool = False
    """Also update the voxels between the camera and the surface (free-space carving: surfaces fused in the
    wrong place or objects that moved are erased over time); rays of every ``mark_stride``-th pixel."""


@dataclass(frozen=True)
class TrackingConfig:
    method: str = "ours"
    """'ours' (the tracker below: more starts, quality-gated fusion, LOST/relocalisation) or 'reference': the
    paper's tracker exactly (tracking/reference.py), for fair comparisons."""
    start: str = "mix"
    """Start poses for RO: 'zero' (previous pose, = ROSEFusion), 'const_vel', 'features', 'imu', or 'mix' (all available, best wins)."""
    levels: tuple[tuple[int, int], ...] = ((10240, 32), (3072, 16), (1024, 8))
    """RO schedule of (particles, pixel stride); success advances a level, failure resets to the first."""
    iterations: int = 20
    """RO iterations per frame."""
    s0: float = 0.09
    """Initial search size in all six dimensions (metres / quaternion units)."""
    max_advantage: int = 200
    """At most this many improving particles (first in set order) enter the weighted mean."""
    early_stop: bool = True
    """Stop when the last full level cycle moved the pose by less than the thresholds below."""
    early_stop_trans: float = 0.003
    """Early-stop threshold on translation per level cycle (metres)."""
    early_stop_rot_deg: float = 0.3
    """Early-stop threshold on rotation per level cycle (degrees)."""
    min_valid_depth: float = 0.5
    """Depth gate: below this share of valid depth pixels a frame is not tracked nor fused."""
    particle_seed: int = 2026
    """Seed of the generated particle sets (20 sets per size, cached on disk)."""
    features: str = "orb"
    """Image features for the 'features' start and relocalisation: 'orb' or 'sift'."""
    feature_policy: str = "on_demand"
    """In 'mix': 'on_demand' matches features only when the cheap starts do not give a GOOD frame
    (keeps the frame rate); 'always' adds the feature pose to every frame's candidates."""
    feature_trigger_m: float = 0.03
    """'on_demand' also matches features when RO moved the pose more than this from its start (metres)..."""
    feature_trigger_deg: float = 3.0
    """... or more than this many degrees."""
    feature_count: int = 1000
    """Keypoints detected per frame."""
    feature_scale: float = 1.0
    """Detect on the color image resized by this factor (keypoints lifted with full-res depth)."""
    feature_ratio: float = 0.8
    """Lowe ratio-test threshold for descriptor matches."""
    feature_inlier_m: float = 0.03
    """RANSAC 3D inlier threshold in metres (times max(1, depth in m))."""
    feature_min_inliers: int = 15
    """A feature pose counts only with at least this many RANSAC inliers (and >= 20% inlier ratio)."""
    feature_ransac_iters: int = 200
    """RANSAC hypotheses (3-point Kabsch, scored in one batch)."""
    good_overlap: float = 0.5
    """GOOD needs at least this share of the frame's points in observed voxels at the refined pose."""
    good_inlier: float = 0.75
    """GOOD needs at least this share of those observed points near the surface (|tsdf| < 0.5)."""
    max_disagreement_m: float = 0.05
    """POOR when a confident feature pose and the RO result differ by more than this (metres) ..."""
    max_disagreement_deg: float = 5.0
    """... or by more than this (degrees)."""
    lost_after: int = 3
    """Consecutive non-GOOD frames (POOR, failed, gated) after which tracking is LOST (relocalisation)."""
    keyframe_every: int = 5
    """Store a keyframe (features + pose) every N fused frames ..."""
    keyframe_trans: float = 0.10
    """... or when the camera moved this far (metres) from the last keyframe ..."""
    keyframe_rot_deg: float = 10.0
    """... or turned this much (degrees)."""
    keyframe_max: int = 200
    """Keyframes kept (oldest thinned out beyond this)."""
    keyframe_background: bool = True
    """Extract keyframe features in a worker thread instead of on the tracking thread (same results)."""
    reloc_candidates: int = 3
    """Keyframes (most inliers) whose feature poses RO verifies per LOST frame."""
    reloc_confirm: int = 3
    """Consecutive GOOD frames after a relocalisation before fusion resumes."""
    regressor_weights: str | None = None
    """Path of pose-regressor weights (e.g. profusion_pr.pth); null = weight-free starts only."""
    regressor_arch: str = "vitl"
    """Regressor size: 'vitl' (released checkpoint), 'vitb' or 'vits'."""
    regressor_policy: str = "auto"
    """'always' run the regressor each frame, or 'auto': only when cheap candidates disagree or score badly."""
    regressor_ignore_keys: tuple[str, ...] = ()
    """Key prefixes of the weights file dropped before the strict load (extra heads of a checkpoint)."""


@dataclass(frozen=True)
class DataConfig:
    stride: int = 1
    """Keep every Nth frame."""
    drop: float = 0.0
    """Drop this fraction of frames uniformly at random (seeded) to mimic an unstable stream."""
    seed: int = 0
    """Seed for --drop."""
    max_frames: int | None = None
    """Process at most this many frames."""
    depth_scale: float | None = None
    """Raw depth units per metre; null = the dataset's convention."""
    intrinsics: str | None = None
    """Path of an intrinsics YAML profile (or profile name) overriding the dataset's."""


@dataclass(frozen=True)
class Config:
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def to_dict(self) -> dict[str, Any]:
        def conv(v: Any) -> Any:
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            return v
        return {f.name: {k: conv(v) for k, v in dataclasses.asdict(getattr(self, f.name)).items()} for f in fields(self)}

    def with_overrides(self, **sections: dict[str, Any]) -> "Config":
        """New config with ``section={field: value}`` overrides; ``None`` values are ignored."""
        out = self
        for sec, vals in sections.items():
            cur = getattr(out, sec)
            vals = {k: v for k, v in vals.items() if v is not None}
            names = {f.name for f in fields(cur)}
            bad = set(vals) - names
            if bad:
                raise ConfigError(f"unknown {sec} option(s): {sorted(bad)}")
            out = replace(out, **{sec: replace(cur, **vals)})
        return out


def _from_dict(cls: type, d: dict[str, Any] | None, where: str) -> Any:
    d = d or {}
    names = {f.name: f for f in fields(cls)}
    bad = set(d) - set(names)
    if bad:
        raise ConfigError(f"unknown option(s) in {where}: {sorted(bad)}")
    kw = {}
    for k, v in d.items():
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kw[k] = v
    return cls(**kw)


def load_config(path: str | Path | None = None) -> Config:
    """Defaults from the packaged YAML, then the user's YAML file (if given) on top."""
    base = yaml.safe_load(DEFAULT_YAML.read_text()) or {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            user = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
        for sec, vals in user.items():
            if sec not in base:
                raise ConfigError(f"unknown config section '{sec}' in {p} (known: {sorted(base)})")
            base[sec] = {**(base[sec] or {}), **(vals or {})}
    return Config(
        volume=_from_dict(VolumeConfig, base.get("volume"), "volume"),
        tracking=_from_dict(TrackingConfig, base.get("tracking"), "tracking"),
        data=_from_dict(DataConfig, base.get("data"), "data"),
    )


# Scale presets: (voxel size m, grid dims) chosen from the dataset layout / scene size.
SCALE_PRESETS: dict[str, tuple[float, tuple[int, int, int]]] = {
    "desk": (0.01, (512, 512, 512)),    # TUM / ETH3D: 5.1 m cube at 1 cm (~0.8 GB)
    "room": (0.02, (384, 256, 384)),    # 7-Scenes / rooms: 7.7 x 5.1 x 7.7 m at 2 cm (~0.23 GB)
    "large": (0.02, (512, 320, 768)),   # FastCaMo-like large rooms (~0.75 GB)
}
LAYOUT_SCALE = {"tum": "desk", "eth3d": "desk", "tum_keyframes": "desk", "7scenes": "room",
                "fastcamo": "large", "femto": "room"}


def resolve_volume(vc: VolumeConfig, layout: str | None) -> VolumeConfig:
    """Fill the null fields of the volume config from the dataset scale."""
    voxel, dims = SCALE_PRESETS[LAYOUT_SCALE.get(layout or "", "room")]
    if vc.voxel_size is not None:
        if not (vc.voxel_size > 0):
            raise ConfigError(f"voxel_size must be > 0, got {vc.voxel_size}")
        if vc.dims is None:  # keep the metric extent of the preset
            dims = tuple(max(8, int(round(d * voxel / vc.voxel_size))) for d in dims)
        voxel = vc.voxel_size
    if vc.dims is not None:
        if len(vc.dims) != 3 or min(vc.dims) <= 0:
            raise ConfigError(f"dims must be three positive integers, got {vc.dims}")
        dims = tuple(int(d) for d in vc.dims)
    dims = tuple(-(-int(d) // 8) * 8 for d in dims)
    trunc = vc.trunc if vc.trunc is not None else max(0.03, 4 * voxel)
    if trunc <= 0:
        raise ConfigError(f"trunc must be > 0, got {trunc}")
    if vc.depth_max <= vc.depth_min:
        raise ConfigError(f"depth_max ({vc.depth_max}) must exceed depth_min ({vc.depth_min})")
    return replace(vc, voxel_size=float(voxel), dims=dims, trunc=float(trunc))
