"""Configuration: frozen dataclasses — the one source of defaults —, a user YAML on top, CLI overrides.

Every field has a docstring (the documentation, checked by a test); ``Config.to_dict()`` is what lands in
``config.yaml`` beside every output; :func:`default_yaml` writes the defaults as a commented YAML file
(``python -m profusion_live.config``). Values ``null`` mean "choose from the dataset scale" (see
``resolve_volume``).
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import math
import re
import types
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from profusion_live.errors import ConfigError


@dataclass(frozen=True)
class VolumeConfig:
    voxel_size: float | None = None
    """Voxel edge in metres; null = by dataset scale (1 cm TUM/ETH3D-like, 2 cm rooms)."""
    trunc: float | None = None
    """Truncation distance in metres; null = 4 voxels (at least 3 cm)."""
    dims: tuple[int, int, int] | None = None
    """Grid size in voxels (rounded up to multiples of 8); null = by dataset scale. Sparse storage (the default):
    the first window of the world, placed around the first camera, which grows (by whole bricks) wherever a frame
    reaches beyond it, so it bounds nothing; dense storage: the fixed grid (what lies outside is not fused)."""
    storage: Literal["sparse", "dense"] = "sparse"
    """'sparse' (the default): 8^3 bricks allocated on first touch from a pool that grows in chunks, found through
    a brick table (memory ~ observed surface, no fixed extent, capped by ``max_memory``); 'dense': every brick of
    ``dims`` allocated up front, a fixed grid (what lies outside is not fused; benchmarks/bench_sparse.py compares
    the two)."""
    grow: bool = True
    """Sparse storage: grow the window wherever a frame reaches beyond it (no fixed extent); false: keep the
    extent of ``dims`` as a dense grid would (what lies outside is not fused; for comparisons with dense)."""
    max_memory: float | None = None
    """Cap (GiB) of a sparse volume's bricks and brick table; null = half the memory available at start. Reaching
    it stops the run with one clear line, unless ``spill`` is set."""
    spill: str | None = None
    """Sparse storage: a folder where the bricks farthest from the camera go when ``max_memory`` is reached
    (loaded back when a frame touches them again; the saved volume and the mesh include them), for very
    long scans; null = reaching the cap is an error."""
    ro_cache: float = 4.0
    """Sparse storage on CPUs with AVX2 or AVX-512: side (metres) of the RO cache, a dense float16 copy of the TSDF over
    a cube in front of the last fused camera that RO's fitness reads instead of going through the brick table
    (same values, same results; 2 bytes a voxel: 122 MiB at 1 cm, 15 MiB at 2 cm); 0 = none."""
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
    device: str = "auto"
    """Where the volume, the frames and the RO loop live: 'auto' (the GPU when torch sees one and the kernels
    were built with CUDA, else the CPU), 'cpu' or 'cuda' / 'cuda:N'. Mesh extraction always runs on the CPU."""
    weighting: Literal["none", "depth", "depth_angle"] = "none"
    """Per-pixel fusion weights: 'none' (each observation 1), 'depth' (falls as 1/z^2 beyond 1 m, like the sensor
    noise) or 'depth_angle' (also times the cosine of the viewing angle to the surface normal)."""


@dataclass(frozen=True)
class TrackingConfig:
    method: Literal["ours", "reference"] = "ours"
    """'ours' (the tracker below: more starts, quality-gated fusion, LOST/relocalisation) or 'reference': the
    paper's tracker exactly (tracking/reference.py), for fair comparisons."""
    start: Literal["zero", "const_vel", "features", "imu", "mix"] = "mix"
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
    imu_max_samples: int = 20000
    """IMU samples kept for the 'imu' start between two tracked frames (the oldest dropped beyond): bounds the
    memory while frames are gated or lost for long (20 s of a 1 kHz gyro)."""
    features: Literal["orb", "sift"] = "orb"
    """Image features for the 'features' start and relocalisation: 'orb' or 'sift'."""
    feature_policy: Literal["on_demand", "always"] = "on_demand"
    """In 'mix': 'on_demand' matches features only when the cheap starts do not give a GOOD frame
    (keeps the frame rate); 'always' adds the feature pose to every frame's candidates."""
    feature_trigger_m: float = 0.03
    """'on_demand' also matches features when RO moved the pose more than this from its start (metres)..."""
    feature_trigger_deg: float = 3.0
    """... or more than this many degrees."""
    feature_dedup_m: float = 0.01
    """In 'mix', a feature start pose within this distance (metres) of a cheaper start (zero motion, constant
    velocity) ..."""
    feature_dedup_deg: float = 1.0
    """... and within this angle (degrees) is dropped: inside a feature pose's own noise it adds nothing but noise to
    the first sweep."""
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
    """GOOD needs at least this share of those observed points near the surface (|tsdf| < ``inlier_band``)."""
    inlier_band: float = 0.5
    """An observed point is near the surface when its |tsdf| is below this (in truncation units: within half the
    truncation distance of the surface)."""
    min_in_volume: float = 0.1
    """Share of the frame's points that must lie inside the volume for the map to judge the view: below it overlap
    and inlier read 0, and a confident feature pose becomes the frame's pose (start mode 'features_only')."""
    max_disagreement_m: float = 0.05
    """POOR when a confident feature pose and the RO result differ by more than this (metres) ..."""
    max_disagreement_deg: float = 5.0
    """... or by more than this (degrees)."""
    feature_min_confidence: float = 0.3
    """A feature pose takes part in the quality test (the disagreement bound above, 'features_only') only with at
    least this confidence (``RelPose.confidence`` in [0, 1]: inlier ratio times a saturation on the inlier count):
    weaker RANSAC fits are too often wrong to overrule RO."""
    agree_divisor: float = 3.0
    """Two poses agree when they differ by less than ``max_disagreement_m`` / this and ``max_disagreement_deg`` /
    this (dimensionless; a third of the POOR bound): a POOR frame whose confident feature pose agrees with RO does
    not count towards LOST, and weight-free starts that all agree spare the regressor ('auto' on the CPU)."""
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
    keyframe_min_features: int = 20
    """A keyframe needs at least this many features with valid depth (a frame with fewer is not stored): RANSAC
    on fewer matches rarely reaches ``feature_min_inliers``, so such a keyframe could only cost query time."""
    keyframe_background: bool = True
    """Extract keyframe features in a worker thread instead of on the tracking thread (same results)."""
    reloc_candidates: int = 3
    """Keyframes (most inliers) whose feature poses RO verifies per LOST frame."""
    reloc_confirm: int = 3
    """Consecutive GOOD frames after a relocalisation before fusion resumes."""
    regressor_weights: str | None = None
    """Path of pose-regressor weights (e.g. profusion_pr.pth); null = weight-free starts only."""
    regressor_arch: Literal["vitl", "vitb", "vits"] = "vitl"
    """Regressor size: 'vitl' (released checkpoint), 'vitb' or 'vits'."""
    regressor_policy: Literal["auto", "always"] = "auto"
    """'always' run the regressor each frame, or 'auto': each frame on a GPU (--device cuda, as in the paper), on
    the CPU only when cheap candidates disagree or score badly."""
    regressor_ignore_keys: tuple[str, ...] = ()
    """Key prefixes of the weights file dropped before the strict load (extra heads of a checkpoint)."""
    refine: bool = True
    """Dense point-to-TSDF Gauss-Newton refinement of the RO pose (trilinear TSDF, Huber); never in method 'reference'."""
    refine_levels: tuple[tuple[int, int], ...] = ((16, 2), (8, 2), (4, 2))
    """Refinement schedule, coarse to fine: (pixel stride at 640 px width, Gauss-Newton iterations)."""
    refine_huber: float = 0.01
    """Huber threshold of the refinement residuals (metres)."""
    refine_max_trans: float = 0.03
    """Rejection: keep RO's pose when the refinement moves it more than this (metres) ..."""
    refine_max_rot_deg: float = 3.0
    """... or more than this (degrees), or when the robust cost at the finest stride rises."""
    refine_min_points: int = 200
    """Rejection: keep RO's pose when fewer usable points (all 8 corners observed) remain at the finest stride."""
    refine_degenerate: float = 1e-3
    """Degeneracy: eigen-directions of the Gauss-Newton matrix (rotation scaled by the mean depth) weaker than this
    share of the strongest are not refined (RO's estimate kept there, e.g. along a single wall)."""
    # --- offline global pass (issue #12; profusion_live/pipeline/refuse.py) ---
    global_pass: bool = False
    """Offline runs (reconstruct, replay): after the first pass, track the first frames again backwards (and optionally
    solve a pose graph), then fuse the sequence again at the new poses; never in method 'reference' nor live."""
    global_reverse_frames: int = 90
    """Global pass: the processed frames among the first N frames of the source (3 s at 30 FPS, whatever the stride)
    are tracked again in reverse order, each against the map of the frames after it, and take those poses; 0: none."""
    global_pose_graph: bool = False
    """Global pass: also solve a pose graph of dense ICP edges (consecutive frames + overlapping keyframe pairs)."""
    global_keyframe_every: int = 3
    """Global pass: every Nth processed frame is a keyframe; all overlapping keyframe pairs get an edge."""
    global_pair_max_m: float = 0.5
    """Global pass: keyframe pairs further apart than this (metres, first-pass poses) get no edge ..."""
    global_pair_max_deg: float = 30.0
    """... nor pairs rotated more than this (degrees)."""
    global_loops_per_keyframe: int = 8
    """Global pass: each keyframe gets edges to at most this many later keyframes (the nearest in pose)."""
    global_min_overlap: float = 0.3
    """Global pass: an ICP edge needs this share of the source frame's points matched."""
    global_max_correction_m: float = 0.05
    """Global pass: an ICP edge that moves the first pass's relative pose by more than this (metres) ..."""
    global_max_correction_deg: float = 5.0
    """... or this (degrees) is dropped (left the basin)."""
    global_depth_max: float = 4.0
    """Global pass: depth beyond this (metres) is not used by the ICP edges (noise grows with z^2)."""
    global_iterations: int = 20
    """Global pass: Gauss-Newton iterations of the pose graph."""
    global_retrack: bool = False
    """Global pass: after re-fusion, de-integrate each frame, register it again (RO + refinement) against the map of
    all the others and integrate it at its new pose (re-integration)."""
    # --- online revision of the first seconds (issue #12; profusion_live/pipeline/bootstrap.py) ---
    bootstrap_revise: bool = False
    """Online (reconstruct, replay, live): once the run passes the first ``global_reverse_frames`` frames of the source
    (or at the end of a shorter stream), track them again in reverse order in a background thread into a separate
    volume, then re-integrate them in the map at those poses (de-integrate, integrate; the frames after them keep
    theirs); keeps those frames in memory until then (~2 MB a 640x480 frame). Never in method 'reference', with
    free-space carving or with a volume off the CPU."""
    bootstrap_frames_per_step: int = 4
    """Online revision: frames re-integrated before each following frame (spreads the stall: 25-50 ms a frame on 2 CPU
    cores); 0: all at once."""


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
    intrinsics_scale: float | None = None
    """Scale the intrinsics by this factor (images resized, e.g. 0.5: 320x240 images, 640x480 intrinsics)."""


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

    def with_overrides(self, **sections: dict[str, Any]) -> Config:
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
        return validate(out)


# Value ranges checked at load, beside the types (which come from the dataclasses' hints).
_AT_LEAST_1 = {
    "volume": ("max_weight", "mark_stride"),
    "tracking": ("iterations", "max_advantage", "feature_count", "feature_min_inliers", "feature_ransac_iters",
                 "lost_after", "keyframe_every", "keyframe_max", "reloc_candidates", "reloc_confirm",
                 "refine_min_points", "imu_max_samples", "keyframe_min_features"),
    "data": ("stride", "max_frames"),
}
_POSITIVE = {
    "volume": ("voxel_size", "trunc", "depth_max"),
    "tracking": ("s0", "feature_scale", "feature_inlier_m", "refine_huber", "refine_max_trans", "refine_max_rot_deg",
                 "inlier_band", "agree_divisor"),
    "data": ("depth_scale", "intrinsics_scale"),
}


def _describe(hint: Any) -> str:
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({_describe(args[0])})"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    return {type(None): "null", bool: "true/false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, str(hint))


def _check(value: Any, hint: Any, where: str) -> Any:
    """``value`` converted to the type ``hint`` describes (YAML lists -> tuples, ints -> floats)."""
    origin, args = get_origin(hint), get_args(hint)
    bad = ConfigError(f"{where} must be {_describe(hint)}, got {value!r}")
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is not type(None):
                try:
                    return _check(value, a, where)
                except ConfigError:
                    continue
        raise bad
    if origin is Literal:
        if isinstance(value, str) and value in args:
            return value
        raise bad
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad
        return tuple(_check(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise bad
    if hint is str:
        if isinstance(value, str):
            return value
        raise bad
    return value


def _check_section(sec: str, obj: Any) -> Any:
    hints = get_type_hints(type(obj))
    vals = {f.name: _check(getattr(obj, f.name), hints[f.name], f"{sec}.{f.name}") for f in fields(obj)}
    for name in _AT_LEAST_1.get(sec, ()):
        if vals[name] is not None and vals[name] < 1:
            raise ConfigError(f"{sec}.{name} must be >= 1, got {vals[name]}")
    for name in _POSITIVE.get(sec, ()):
        if vals[name] is not None and not vals[name] > 0:
            raise ConfigError(f"{sec}.{name} must be > 0, got {vals[name]}")
    if sec == "data" and not 0 <= vals["drop"] < 1:
        raise ConfigError(f"data.drop must be in [0, 1), got {vals['drop']}")
    if sec == "tracking" and (not vals["levels"] or any(k < 1 or s < 1 for k, s in vals["levels"])):
        raise ConfigError(f"tracking.levels must be a non-empty list of positive [particles, stride] pairs, "
                          f"got {[list(x) for x in vals['levels']]}")
    if sec == "volume" and vals["dims"] is not None and min(vals["dims"]) < 1:
        raise ConfigError(f"volume.dims must be three positive integers, got {list(vals['dims'])}")
    return replace(obj, **vals)


def validate(cfg: Config) -> Config:
    """``cfg`` with every value checked against its field's type hint (``Literal`` choices included) and
    range; ConfigError (one line naming ``section.option``) for the first bad value."""
    return replace(cfg, **{f.name: _check_section(f.name, getattr(cfg, f.name)) for f in fields(cfg)})


def _from_dict(cls: type, d: dict[str, Any] | None, where: str) -> Any:
    d = d or {}
    names = {f.name: f for f in fields(cls)}
    bad = set(d) - set(names)
    if bad:
        import difflib

        k = min(bad)
        close = difflib.get_close_matches(k, names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else " (`python -m profusion_live.config` lists the options)"
        raise ConfigError(f"unknown option(s) in {where}: {sorted(bad)}{hint}")
    hints = get_type_hints(cls)
    return cls(**{k: _check(v, hints[k], f"{where}.{k}") for k, v in d.items()})


SECTIONS: dict[str, type] = {"volume": VolumeConfig, "tracking": TrackingConfig, "data": DataConfig}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls`` (read from its source), by field name."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    out: dict[str, str] = {}
    for a, b in itertools.pairwise(body):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            out[a.target.id] = inspect.cleandoc(b.value.value)
    return out


def default_yaml() -> str:
    """The defaults (from the dataclasses) as a YAML file, each option under its documentation."""
    d = Config().to_dict()
    lines = ["# profusion_live defaults (generated from profusion_live/config.py). null = chosen from the",
             "# dataset scale at run time; the resolved values are written to config.yaml beside every output.",
             "# Use a file with some of these sections/options as --config FILE; CLI flags override both."]
    for sec, cls in SECTIONS.items():
        docs = field_docs(cls)
        lines.append(f"{sec}:")
        for name, value in d[sec].items():
            lines += [f"  # {ln}".rstrip() for ln in docs.get(name, "").splitlines()]
            lines.append(f"  {name}: {yaml.safe_dump(value, default_flow_style=True).strip().removesuffix('...').strip()}")
    return "\n".join(lines) + "\n"


def load_config(path: str | Path | None = None) -> Config:
    """The dataclasses' defaults, then the user's YAML file (if given) on top."""
    base: dict[str, dict[str, Any]] = {sec: {} for sec in SECTIONS}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            user = yaml.safe_load(p.read_text(errors="replace")) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {p} is not valid YAML: {' '.join(str(e).split())}") from None
        except OSError as e:
            raise ConfigError(f"cannot read config file {p}: {e.strerror or e}") from None
        if not isinstance(user, dict):
            raise ConfigError(f"config file {p} must be a mapping of sections ({', '.join(base)}), "
                              f"got {type(user).__name__}")
        for sec, vals in user.items():
            if sec not in base:
                raise ConfigError(f"unknown config section '{sec}' in {p} (known: {sorted(base)})")
            if vals is not None and not isinstance(vals, dict):
                raise ConfigError(f"{p}: section '{sec}' must be a mapping of options, got {vals!r}")
            base[sec] = {**base[sec], **(vals or {})}
    where = f"{path}: " if path is not None else ""
    try:
        return validate(Config(
            volume=_from_dict(VolumeConfig, base.get("volume"), "volume"),
            tracking=_from_dict(TrackingConfig, base.get("tracking"), "tracking"),
            data=_from_dict(DataConfig, base.get("data"), "data"),
        ))
    except ConfigError as e:
        raise ConfigError(f"{where}{e}") from None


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
    voxel, preset = SCALE_PRESETS[LAYOUT_SCALE.get(layout or "", "room")]
    dims: tuple[int, ...] = preset
    if vc.voxel_size is not None:
        if not (vc.voxel_size > 0):
            raise ConfigError(f"voxel_size must be > 0, got {vc.voxel_size}")
        if vc.dims is None:  # keep the metric extent of the preset
            dims = tuple(max(8, round(d * voxel / vc.voxel_size)) for d in dims)
        voxel = vc.voxel_size
    if vc.dims is not None:
        if len(vc.dims) != 3 or min(vc.dims) <= 0:
            raise ConfigError(f"dims must be three positive integers, got {vc.dims}")
        dims = tuple(int(d) for d in vc.dims)
    nx, ny, nz = (-(-int(d) // 8) * 8 for d in dims)  # whole 8^3 bricks
    trunc = vc.trunc if vc.trunc is not None else max(0.03, 4 * voxel)
    if trunc <= 0:
        raise ConfigError(f"trunc must be > 0, got {trunc}")
    if not (vc.device in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", str(vc.device))):
        raise ConfigError(f"volume.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {vc.device!r}")
    if vc.max_memory is not None and not (vc.max_memory > 0):
        raise ConfigError(f"volume.max_memory must be > 0 GiB (or null), got {vc.max_memory}")
    if not (vc.ro_cache >= 0):
        raise ConfigError(f"volume.ro_cache must be >= 0 metres (0: none), got {vc.ro_cache}")
    if vc.depth_max <= vc.depth_min:
        raise ConfigError(f"depth_max ({vc.depth_max}) must exceed depth_min ({vc.depth_min})")
    return replace(vc, voxel_size=float(voxel), dims=(nx, ny, nz), trunc=float(trunc))


if __name__ == "__main__":  # python -m profusion_live.config: print the documented defaults
    print(default_yaml(), end="")
