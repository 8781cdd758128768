"""Training of the pose regressor on RGB-D folders with ground truth (TUM, 7-Scenes, synthetic, ...).

Pairs ``(prev, cur)`` of one sequence are kept when their ground-truth relative motion
``T_prev_cur = inv(T_world_prev) @ T_world_cur`` is within ``max_angle_deg`` and ``max_dist_m``
(both directions of a pair are used). The last ``val_split`` of every sequence's frames is held
out: validation pairs come from those frames only, so no validation frame is trained on.

Loss (paper): geodesic angle of ``R_pred^T R_gt`` (radians) + L2 norm of the translation error
(metres), averaged over the batch. AdamW, linear warm-up then cosine decay. Checkpoints
``{model, optimizer, step, config, train}`` are written atomically (temp file + ``os.replace``).
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from profusion_live.errors import ConfigError, DatasetError
from profusion_live.tracking.regressor.model import CONFIGS, PoseNet, RegressorConfig
from profusion_live.tracking.regressor.preprocess import preprocess_full

log = logging.getLogger(__name__)

__all__ = ["PairSet", "Sequence", "TrainConfig", "evaluate", "geodesic_angle", "load_sequences", "make_pairs", "pose_loss",
           "save_checkpoint", "split_pairs", "train", "with_overrides"]


@dataclass(frozen=True)
class TrainConfig:
    """Options of one training run (saved in every checkpoint and in ``train_config.json``)."""

    arch: str = "vits"
    """Network size: a key of ``CONFIGS``."""
    steps: int = 2000
    """Optimiser steps in total (a resumed run continues up to this count)."""
    batch: int = 8
    """Pairs per step."""
    lr: float = 1e-4
    """Peak AdamW learning rate."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    warmup: int = 100
    """Linear warm-up steps (capped at a tenth of ``steps``), then cosine decay to 1% of ``lr``."""
    max_angle_deg: float = 30.0
    """Largest ground-truth relative rotation of a training pair (degrees)."""
    max_dist_m: float = 0.3
    """Largest ground-truth relative translation of a training pair (metres)."""
    max_gap: int = 60
    """Largest frame-index gap of a pair (after stride)."""
    val_split: float = 0.1
    """Share of every sequence's frames (its end) held out for validation; 0 = no validation."""
    val_every: int = 250
    """Validate every N steps (and at the end)."""
    ckpt_every: int = 250
    """Write ``last.pt`` every N steps (and at the end)."""
    rot_weight: float = 1.0
    """Weight of the rotation term (radians)."""
    trans_weight: float = 1.0
    """Weight of the translation term (metres)."""
    bf16: bool = False
    """Autocast to bf16 on CPU (faster on AMX CPUs)."""
    seed: int = 0
    """Seed of pair sampling and initialisation."""
    stride: int = 1
    """Keep every Nth frame of each folder."""
    max_frames: int | None = None
    """Read at most N frames per folder (after stride)."""

    def __post_init__(self) -> None:
        if self.arch not in CONFIGS:
            raise ConfigError(f"unknown --arch {self.arch!r}; expected one of {', '.join(CONFIGS)}")
        for name in ("steps", "batch", "val_every", "ckpt_every", "max_gap", "stride"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"lr must be a positive number, got {self.lr}")
        if not 0 <= self.val_split < 1:
            raise ConfigError(f"val_split must be in [0, 1), got {self.val_split}")
        if not (0 < self.max_angle_deg <= 180):
            raise ConfigError(f"max_angle_deg must be in (0, 180], got {self.max_angle_deg}")
        if not self.max_dist_m > 0:
            raise ConfigError(f"max_dist_m must be positive, got {self.max_dist_m}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# --------------------------------------------------------------------------------------------------
# Data


@dataclass
class Sequence:
    """Preprocessed frames of one folder: colour uint8 [N,3,S,S], XYZ float16 [N,3,S,S], poses [N,4,4]."""

    name: str
    img: torch.Tensor
    xyz: torch.Tensor
    poses: np.ndarray

    def __len__(self) -> int:
        return int(self.img.shape[0])


def load_sequences(paths: list[str | os.PathLike[str]], *, stride: int = 1, max_frames: int | None = None,
                   size: int = 224, progress: Callable[[str], None] | None = None) -> list[Sequence]:
    """Read and preprocess every frame with a ground-truth pose (about 450 kB per frame in memory)."""
    from profusion_live.datasets import open_dataset

    seqs = []
    for p in paths:
        ds = open_dataset(p, stride=stride, max_frames=max_frames)
        imgs, xyzs, poses = [], [], []
        for fr in ds:
            if fr.T_world_cam_gt is None or not np.all(np.isfinite(fr.T_world_cam_gt)):
                continue
            if fr.color is None:
                raise DatasetError(f"{ds.name}: frame {fr.index} has no colour image (the regressor needs colour)")
            pre = preprocess_full(fr, size)
            imgs.append(((pre.img + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8))
            xyzs.append(pre.xyz.to(torch.float16))
            poses.append(np.asarray(fr.T_world_cam_gt, np.float64))
        if len(poses) < 2:
            raise DatasetError(f"{p}: needs at least 2 frames with ground-truth poses for training, found {len(poses)}")
        seqs.append(Sequence(ds.name, torch.stack(imgs), torch.stack(xyzs), np.stack(poses)))
        if progress:
            progress(f"{ds.name}: {len(poses)} frames")
    return seqs


def _relative(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``inv(T_i) @ T_j`` for index arrays (rigid inverse)."""
    Ri, ti = poses[i, :3, :3], poses[i, :3, 3]
    Rj, tj = poses[j, :3, :3], poses[j, :3, 3]
    T = np.zeros((len(i), 4, 4))
    RiT = np.transpose(Ri, (0, 2, 1))
    T[:, :3, :3] = RiT @ Rj
    T[:, :3, 3] = np.einsum("nab,nb->na", RiT, tj - ti)
    T[:, 3, 3] = 1.0
    return T


def _angle(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def make_pairs(poses: np.ndarray, frames: np.ndarray, *, max_angle_deg: float, max_dist_m: float,
               max_gap: int) -> np.ndarray:
    """``[M, 2]`` (prev, cur) positions among ``frames`` whose relative motion is within the limits
    (both directions)."""
    frames = np.asarray(frames, int)
    out = []
    for g in range(1, max_gap + 1):
        if g >= len(frames):
            break
        i, j = frames[:-g], frames[g:]
        T = _relative(poses, i, j)
        ok = (np.degrees(_angle(T[:, :3, :3])) <= max_angle_deg) & (np.linalg.norm(T[:, :3, 3], axis=1) <= max_dist_m)
        out.append(np.stack([i[ok], j[ok]], 1))
        out.append(np.stack([j[ok], i[ok]], 1))
    return np.concatenate(out, 0) if out else np.zeros((0, 2), int)


@dataclass
class PairSet:
    """Pairs over several sequences: rows ``(sequence, prev, cur)``."""

    seqs: list[Sequence]
    rows: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))

    def __len__(self) -> int:
        return len(self.rows)

    def batch(self, idx: np.ndarray, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        r = self.rows[idx]
        img1, xyz1, img2, xyz2, T = [], [], [], [], []
        for s, a, b in r:
            q = self.seqs[s]
            img1.append(q.img[a]); xyz1.append(q.xyz[a]); img2.append(q.img[b]); xyz2.append(q.xyz[b])
            T.append(_relative(q.poses, np.array([a]), np.array([b]))[0])
        def im(x: list[torch.Tensor]) -> torch.Tensor:
            return torch.stack(x).to(device).float() / 127.5 - 1.0
        Tt = torch.from_numpy(np.stack(T)).float().to(device)
        return {"img1": im(img1), "xyz1": torch.stack(xyz1).to(device).float(), "img2": im(img2),
                "xyz2": torch.stack(xyz2).to(device).float(), "R": Tt[:, :3, :3], "t": Tt[:, :3, 3]}


def split_pairs(seqs: list[Sequence], cfg: TrainConfig) -> tuple[PairSet, PairSet]:
    """Training pairs from the first ``1 - val_split`` of each sequence, validation pairs from the rest."""
    tr: list[np.ndarray] = []
    va: list[np.ndarray] = []
    for s, q in enumerate(seqs):
        n = len(q)
        n_val = round(n * cfg.val_split) if cfg.val_split > 0 else 0
        if cfg.val_split > 0 and n_val < 2 and n >= 6:
            n_val = 2
        parts = [(tr, np.arange(0, n - n_val)), (va, np.arange(n - n_val, n))]
        for dst, frames in parts:
            if len(frames) < 2:
                continue
            p = make_pairs(q.poses, frames, max_angle_deg=cfg.max_angle_deg, max_dist_m=cfg.max_dist_m,
                           max_gap=cfg.max_gap)
            dst.append(np.concatenate([np.full((len(p), 1), s), p], 1))
    def cat(x: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(x, 0).astype(int) if x else np.zeros((0, 3), int)
    return PairSet(seqs, cat(tr)), PairSet(seqs, cat(va))


# --------------------------------------------------------------------------------------------------
# Loss and metrics


def geodesic_angle(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Angle (radians) of ``R_pred^T R_gt``; clamped away from +-1 so acos keeps a finite gradient."""
    tr = (R_pred.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.acos(((tr - 1.0) / 2.0).clamp(-1.0 + 1e-6, 1.0 - 1e-6))


def pose_loss(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, *,
              rot_weight: float = 1.0, trans_weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loss, angle_rad [B], trans_err_m [B])``: weighted mean of geodesic angle + translation L2."""
    ang = geodesic_angle(R.float(), R_gt.float())
    terr = (t.float() - t_gt.float()).norm(dim=-1)
    return (rot_weight * ang + trans_weight * terr).mean(), ang.detach(), terr.detach()


@torch.no_grad()
def evaluate(model: PoseNet, pairs: PairSet, *, batch: int = 8, max_pairs: int = 512, device: str | torch.device = "cpu",
             bf16: bool = False) -> dict[str, float]:
    """Validation RPE: median rotation error (deg) and translation error (cm), with the zero-motion baseline."""
    if len(pairs) == 0:
        return {}
    was = model.training
    model.eval()
    idx = np.arange(len(pairs))
    if len(idx) > max_pairs:
        idx = np.random.default_rng(0).choice(idx, max_pairs, replace=False)
    angs, terrs, gt_ang, gt_t = [], [], [], []
    for k in range(0, len(idx), batch):
        b = pairs.batch(idx[k:k + batch], device)
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16 and torch.device(device).type == "cpu"):
            R, t = model(b["img1"], b["xyz1"], b["img2"], b["xyz2"])
        _, a, e = pose_loss(R, t, b["R"], b["t"])
        angs.append(a); terrs.append(e)
        eye = torch.eye(3).expand_as(b["R"])
        gt_ang.append(geodesic_angle(eye, b["R"])); gt_t.append(b["t"].norm(dim=-1))
    model.train(was)
    deg = float(np.degrees(torch.cat(angs).median().item()))
    return {"rot_deg_median": deg, "trans_cm_median": 100 * float(torch.cat(terrs).median()),
            "zero_motion_rot_deg_median": float(np.degrees(torch.cat(gt_ang).median().item())),
            "zero_motion_trans_cm_median": 100 * float(torch.cat(gt_t).median()), "pairs": float(len(idx))}


# --------------------------------------------------------------------------------------------------
# Checkpoints


def save_checkpoint(path: Path, obj: dict[str, Any]) -> None:
    """``torch.save`` to a temp file beside ``path``, then ``os.replace`` (never a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _lr_at(step: int, cfg: TrainConfig) -> float:
    warm = max(1, min(cfg.warmup, cfg.steps // 10))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    p = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def train(cfg: TrainConfig, data: list[str | os.PathLike[str]] | list[Sequence], out_dir: str | os.PathLike[str], *,
          resume: str | os.PathLike[str] | None = None, device: str | torch.device | None = None,
          progress: Callable[[int, dict[str, float]], None] | None = None,
          message: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train; returns ``{"losses": [...], "val": [...], "step": n, "checkpoint": path}``.

    ``data``: folders (read with :func:`load_sequences`) or already loaded sequences. ``resume``: a
    checkpoint written by this function (its config must match ``cfg.arch``). ``progress(step,
    {"loss", "lr", ...})`` is called after every step; ``message`` receives one-line notes.
    """
    say = message or log.info
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_set, val_set = _pair_sets(data, cfg, say)
    torch.manual_seed(cfg.seed)
    mcfg: RegressorConfig = CONFIGS[cfg.arch]
    model = PoseNet(mcfg).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, losses, history = (0, [], []) if resume is None else _resume(Path(resume), model, opt, cfg, dev, say)
    (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2))

    rng = np.random.default_rng(cfg.seed + step)
    ckpt = out / "last.pt"

    def checkpoint() -> None:
        save_checkpoint(ckpt, {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                               "config": mcfg.to_dict(), "train": asdict(cfg), "losses": losses, "val": history})

    model.train()
    use_bf16 = cfg.bf16 and dev.type == "cpu"
    t0 = time.perf_counter()
    while step < cfg.steps:
        info = _train_step(model, opt, train_set.batch(rng.integers(0, len(train_set), cfg.batch), dev), cfg, step,
                           use_bf16)
        step += 1
        losses.append(info["loss"])
        if progress:
            progress(step, info)
        if (step % cfg.val_every == 0 or step == cfg.steps) and len(val_set):
            history.append(_validate(model, val_set, cfg, dev, step, say))
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint()
    if not ckpt.exists():  # resumed at or beyond cfg.steps
        checkpoint()
    final = out / "regressor.pth"
    save_checkpoint(final, {"model": model.state_dict(), "config": mcfg.to_dict(), "step": step})
    say(f"{step} steps in {time.perf_counter() - t0:.1f} s; weights for tracking.regressor_weights: {final}")
    return {"losses": losses, "val": history, "step": step, "checkpoint": str(ckpt), "weights": str(final),
            "train_pairs": len(train_set), "val_pairs": len(val_set)}


def _pair_sets(data: list[str | os.PathLike[str]] | list[Sequence], cfg: TrainConfig,
               say: Callable[[str], None]) -> tuple[PairSet, PairSet]:
    """(training, validation) pairs of ``data`` (folders, or loaded sequences); DatasetError without a training pair."""
    if data and isinstance(data[0], Sequence):
        seqs = data
    else:
        seqs = load_sequences(cast("list[str | os.PathLike[str]]", list(data)), stride=cfg.stride,
                              max_frames=cfg.max_frames, progress=say)
    train_set, val_set = split_pairs(seqs, cfg)
    if len(train_set) == 0:
        raise DatasetError(f"no training pair within {cfg.max_angle_deg:g} deg / {cfg.max_dist_m:g} m "
                           f"(max gap {cfg.max_gap}); raise --max-angle-deg / --max-dist-m")
    say(f"{len(train_set)} training pairs, {len(val_set)} validation pairs from {len(seqs)} sequence(s)")
    return train_set, val_set


def _resume(rp: Path, model: PoseNet, opt: torch.optim.Optimizer, cfg: TrainConfig, dev: torch.device,
            say: Callable[[str], None]) -> tuple[int, list[float], list[dict[str, float]]]:
    """Load a checkpoint of :func:`train` into ``model`` and ``opt``: (step, losses, validation history)."""
    if not rp.is_file():
        raise ConfigError(f"--resume: checkpoint {rp} not found")
    ck = torch.load(rp, map_location=dev, weights_only=True)
    if RegressorConfig.from_dict(ck.get("config", {})) != CONFIGS[cfg.arch]:
        raise ConfigError(f"--resume: {rp} was trained with a different architecture than --arch {cfg.arch}")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    step = int(ck["step"])
    say(f"resumed from {rp} at step {step}")
    return step, list(ck.get("losses", [])), list(ck.get("val", []))


def _validate(model: PoseNet, val_set: PairSet, cfg: TrainConfig, dev: torch.device, step: int,
              say: Callable[[str], None]) -> dict[str, float]:
    """:func:`evaluate` on the validation pairs at ``step``, said in one line."""
    v = evaluate(model, val_set, batch=cfg.batch, device=dev, bf16=cfg.bf16)
    v["step"] = float(step)
    say(f"step {step}: val RPE median {v['rot_deg_median']:.2f} deg / {v['trans_cm_median']:.2f} cm "
        f"(zero motion {v['zero_motion_rot_deg_median']:.2f} deg / {v['zero_motion_trans_cm_median']:.2f} cm, "
        f"{int(v['pairs'])} pairs)")
    return v


def _train_step(model: PoseNet, opt: torch.optim.Optimizer, b: dict[str, torch.Tensor], cfg: TrainConfig, step: int,
                use_bf16: bool) -> dict[str, float]:
    """One optimiser step on batch ``b`` at learning rate ``_lr_at(step)``: {"loss", "rot_deg", "trans_cm", "lr"}."""
    for g in opt.param_groups:
        g["lr"] = _lr_at(step, cfg)
    with torch.autocast("cpu", torch.bfloat16, enabled=use_bf16):
        R, t = model(b["img1"], b["xyz1"], b["img2"], b["xyz2"])
    loss, ang, terr = pose_loss(R, t, b["R"], b["t"], rot_weight=cfg.rot_weight, trans_weight=cfg.trans_weight)
    if not torch.isfinite(loss):
        raise ConfigError(f"loss became {loss.item()} at step {step}; lower --lr")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return {"loss": float(loss.detach()), "rot_deg": float(np.degrees(ang.mean().item())),
            "trans_cm": 100 * float(terr.mean()), "lr": opt.param_groups[0]["lr"]}


def with_overrides(cfg: TrainConfig, **kw: Any) -> TrainConfig:
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
