"""Learned coarse relative pose (METHOD §4): the PROFusion pose-regression network.

>>> reg = load_regressor("profusion_pr.pth", "vitl")          # doctest: +SKIP
>>> T_prev_cur = reg.relative_pose(prev_frame, cur_frame)      # doctest: +SKIP

``load_regressor`` reads the released flat ``state_dict`` (or a checkpoint written by
``profusion train-regressor``), maps common key variations and builds :class:`PoseRegressor`,
which runs fp32 on CUDA and bf16 on CPUs with native bf16 (AVX512-BF16 / AMX), fp32 otherwise.
Each frame is encoded once: its encoder tokens and reference-stack inputs are cached and reused
when it becomes the next pair's reference.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from profusion_live.errors import ConfigError
from profusion_live.frame import RGBDFrame
from profusion_live.tracking.regressor.model import (
    CONFIGS,
    PoseNet,
    ReferenceMemory,
    RegressorConfig,
    count_parameters,
    rotation_from_9d,
)
from profusion_live.tracking.regressor.preprocess import Preprocessed, preprocess, preprocess_full

log = logging.getLogger(__name__)

__all__ = [
    "CONFIGS", "PoseNet", "PoseRegressor", "Preprocessed", "RegressorConfig", "build_model", "count_parameters",
    "default_dtype", "load_regressor", "load_state_dict_into", "preprocess", "preprocess_full", "remap_state_dict",
    "rotation_from_9d",
]


def build_model(arch: str | RegressorConfig, device: str | torch.device | None = None) -> PoseNet:
    """A randomly initialised network of a named config (``CONFIGS``) or an explicit one."""
    cfg = _config(arch) if isinstance(arch, str) else arch
    if device is None:
        return PoseNet(cfg)
    with torch.device(device):
        return PoseNet(cfg)


def _config(arch: str) -> RegressorConfig:
    if arch not in CONFIGS:
        raise ConfigError(f"unknown regressor architecture {arch!r}; expected one of {', '.join(CONFIGS)}")
    return CONFIGS[arch]


def default_dtype(device: torch.device | str) -> torch.dtype:
    """fp32 on CUDA; bf16 on a CPU with native bf16 matmuls (oneDNN + AVX512-BF16 or AMX); else fp32."""
    if torch.device(device).type != "cpu":
        return torch.float32
    native = False
    try:
        native = bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # older torch
        native = False
    return torch.bfloat16 if (native and torch.backends.mkldnn.is_available()) else torch.float32


# --------------------------------------------------------------------------------------------------
# Checkpoint keys

_WRAPPERS = ("model", "state_dict", "model_state_dict", "net", "module")
_PREFIXES = ("module.", "_orig_mod.", "model.")
_RENAMES = (  # (old prefix, ours): spellings seen in DUSt3R-family code and re-saved checkpoints
    ("patch_embed.weight", "patch_embed.proj.weight"),
    ("patch_embed.bias", "patch_embed.proj.bias"),
    ("point_embedder.", "ponit_embedder."),
    ("pose_head.", "pose_downstream_head2."),
    ("dec_blocks.", "mv_dec_blocks1."),
    ("dec_blocks2.", "mv_dec_blocks2."),
)
_IGNORED = ("mask_token", "enc_pos_embed", "dec_pos_embed", "downstream_head1.", "downstream_head2.")


def _unwrap(obj: Any) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None]:
    """The tensor dict inside a checkpoint, and our training config when the checkpoint has one."""
    cfg = None
    for _ in range(3):
        if not isinstance(obj, dict):
            break
        if isinstance(obj.get("config"), dict):
            cfg = obj["config"]
        inner = next((obj[k] for k in _WRAPPERS if isinstance(obj.get(k), dict)), None)
        if inner is None or all(isinstance(v, torch.Tensor) for v in obj.values()):
            break
        obj = inner
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ConfigError("checkpoint is not a state_dict (expected a dict of tensors, optionally under 'model')")
    return obj, cfg


def remap_state_dict(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Strip wrapper prefixes (``module.``, ``_orig_mod.``, ``model.``), apply known renames, drop
    keys that belong to other heads (DUSt3R's depth heads, mask token)."""
    keys = list(sd)
    for pre in _PREFIXES:
        if keys and all(k.startswith(pre) for k in keys):
            keys = [k[len(pre):] for k in keys]
    out: dict[str, torch.Tensor] = {}
    for k_new, v in zip(keys, sd.values()):
        for old, ours in _RENAMES:
            if k_new.startswith(old) and not k_new.startswith(ours):
                k_new = ours + k_new[len(old):]
                break
        if k_new.startswith(_IGNORED):
            continue
        out[k_new] = v
    return out


def _shapes_fit(model_sd: dict[str, torch.Tensor], sd: dict[str, torch.Tensor]) -> bool:
    return set(model_sd) == set(sd) and all(tuple(model_sd[k].shape) == tuple(sd[k].shape) for k in sd)


def _key_prefixes(keys: list[str]) -> list[str]:
    """Shortest prefixes (up to the first dot, or two levels for numbered lists) covering ``keys``."""
    out: list[str] = []
    for k in keys:
        parts = k.split(".")
        pre = parts[0] + "." if len(parts) > 1 else k
        if pre not in out:
            out.append(pre)
    return out


def load_state_dict_into(model: PoseNet, sd: dict[str, torch.Tensor], *, assign: bool = False, what: str = "checkpoint") -> None:
    """Load a (remapped) state_dict strictly; a ConfigError names missing/unexpected/mis-shaped keys and, for
    unexpected ones, the loading option that drops them (``ignore_keys`` / ``tracking.regressor_ignore_keys``)."""
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    bad = sorted(f"{k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)}"
                 for k in set(sd) & set(own) if tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or unexpected or bad:
        def few(xs: list[str]) -> str:
            return ", ".join(xs[:8]) + (f" (+{len(xs) - 8} more)" if len(xs) > 8 else "")
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing: {few(missing)}")
        if unexpected:
            pre = _key_prefixes(unexpected)
            parts.append(f"{len(unexpected)} unexpected: {few(unexpected)} (if these belong to another head, "
                         f"drop them with tracking.regressor_ignore_keys: {pre!r} or "
                         f"load_regressor(..., ignore_keys={tuple(pre)!r}))")
        if bad:
            parts.append(f"{len(bad)} shape mismatches (file vs model): {few(bad)}")
        raise ConfigError(f"{what} does not fit the pose regressor: " + "; ".join(parts))
    model.load_state_dict(sd, strict=True, assign=assign)


def load_regressor(weights_path: str | os.PathLike[str], arch: str = "vitl", *, device: str | torch.device | None = None,
                   dtype: torch.dtype | None = None, ignore_keys: tuple[str, ...] | list[str] = ()) -> PoseRegressor:
    """Build the network, load ``weights_path`` (``torch.load(weights_only=True)``), wrap it for inference.

    A checkpoint of ``profusion train-regressor`` carries its own config, which wins over ``arch``;
    for a flat state_dict whose shapes do not fit ``arch`` but fit another config, that one is used
    (with a warning). ``ignore_keys``: key prefixes of the file to drop before the (strict) load, for
    checkpoints that carry extra heads; each dropped key is logged. Anything else that does not fit raises
    ConfigError naming the keys.
    """
    path = Path(weights_path).expanduser()
    if not path.is_file():
        raise ConfigError(f"regressor weights {path} not found")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a user error here
        raise ConfigError(f"cannot read regressor weights {path}: {e}") from None
    sd, saved_cfg = _unwrap(raw)
    sd = remap_state_dict(sd)
    if ignore_keys:
        drop = [k for k in sd if k.startswith(tuple(ignore_keys))]
        for k in drop:
            del sd[k]
        if drop:
            log.info("regressor weights %s: dropped %d keys by ignore_keys %s", path, len(drop), list(ignore_keys))
    if saved_cfg is not None:
        cfg = RegressorConfig.from_dict(saved_cfg)
    else:
        cfg = _config(arch)
    cfg = replace(cfg, ref_cross_params=any(k.startswith("mv_dec_blocks1.0.cross_attn.") for k in sd))
    with torch.device("meta"):
        model = PoseNet(cfg)
    if saved_cfg is None and not _shapes_fit(model.state_dict(), sd):
        for name, other in CONFIGS.items():
            other = replace(other, ref_cross_params=cfg.ref_cross_params)
            with torch.device("meta"):
                cand = PoseNet(other)
            if _shapes_fit(cand.state_dict(), sd):
                log.warning("regressor weights %s fit architecture %r, not %r: using %r", path, name, arch, name)
                model, cfg = cand, other
                break
    load_state_dict_into(model, sd, assign=True, what=f"regressor weights {path}")
    model.reset_buffers("cpu")
    log.info("pose regressor: %s (%.1f M parameters) from %s", arch, count_parameters(model) / 1e6, path)
    return PoseRegressor(model, device=device, dtype=dtype)


# --------------------------------------------------------------------------------------------------
# Inference


@dataclass
class _Encoded:
    tokens: torch.Tensor
    geo: torch.Tensor
    memory: ReferenceMemory | None = None


class PoseRegressor:
    """``relative_pose(prev, cur) -> T_prev_cur`` (4x4 float64), encoding each frame once.

    ``cache_size`` frames keep their encoder tokens and, once used as a reference, the reference
    stack's block inputs; a frame is recognised by identity (the tracker passes the same objects).
    ``cache=False`` recomputes everything for every pair (benchmark baseline).
    """

    def __init__(self, model: PoseNet, *, device: str | torch.device | None = None, dtype: torch.dtype | None = None,
                 cache: bool = True, cache_size: int = 3) -> None:
        dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.device = dev
        self.dtype = dtype or default_dtype(dev)
        self.model = model.to(device=dev, dtype=self.dtype).eval()
        self.model.reset_buffers(dev)
        self.cache = cache
        self.cache_size = max(2, int(cache_size))
        self._cache: list[tuple[RGBDFrame, _Encoded]] = []
        self.stats = {"pairs": 0, "encoded_frames": 0, "cache_hits": 0}

    @property
    def config(self) -> RegressorConfig:
        return self.model.cfg

    def clear_cache(self) -> None:
        self._cache.clear()

    def _encoded(self, frame: RGBDFrame) -> _Encoded:
        if self.cache:
            for f, e in self._cache:
                if f is frame:
                    self.stats["cache_hits"] += 1
                    return e
        img, xyz = preprocess(frame, self.model.cfg.img_size)
        img = img[None].to(self.device, self.dtype)
        xyz = xyz[None].to(self.device, self.dtype)
        tokens = self.model.encode(img)
        enc = _Encoded(tokens, self.model.geometry(xyz, 1, tokens))
        self.stats["encoded_frames"] += 1
        if self.cache:
            self._cache.append((frame, enc))
            del self._cache[:-self.cache_size]
        return enc

    @torch.inference_mode()
    def relative_pose(self, prev: RGBDFrame, cur: RGBDFrame) -> np.ndarray:
        """``T_prev_cur``: maps points of the current camera into the previous camera."""
        ref = self._encoded(prev)
        if ref.memory is None:
            ref.memory = self.model.reference(ref.tokens, ref.geo)
        c = self._encoded(cur)
        R, t = self.model.head(self.model.current(c.tokens, c.geo, ref.memory))
        self.stats["pairs"] += 1
        T = np.eye(4)
        T[:3, :3] = R[0].double().cpu().numpy()
        T[:3, 3] = t[0].double().cpu().numpy()
        return T
