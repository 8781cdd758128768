"""Training subcommand: ``profusion train-regressor``."""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from profusion_live.errors import ConfigError, DatasetError

log = logging.getLogger(__name__)

EPILOG = """examples:
  profusion train-regressor ../shared/data/tum_fr1_desk_first9 --out out/pr_vits --arch vits --steps 2000
  profusion train-regressor DATA1 DATA2 --out out/pr --resume            # continue from out/pr/last.pt
weights for tracking: tracking.regressor_weights: out/pr/regressor.pth (tracking.regressor_arch is read from it)
"""


def cmd_train_regressor(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from profusion_live.tracking.regressor.train import TrainConfig, train
    from profusion_live.util import progress_enabled

    for d in a.data:
        if not Path(d).is_dir():
            raise DatasetError(f"{d} is not a folder")
    cfg = TrainConfig(arch=a.arch, steps=a.steps, batch=a.batch, lr=a.lr, weight_decay=a.weight_decay,
                      warmup=a.warmup, max_angle_deg=a.max_angle_deg, max_dist_m=a.max_dist_m, max_gap=a.max_gap,
                      val_split=a.val_split, val_every=a.val_every, ckpt_every=a.ckpt_every, bf16=a.bf16,
                      seed=a.seed, stride=a.stride, max_frames=a.max_frames)
    out = Path(a.out)
    resume = None
    if a.resume is not None:
        resume = out / "last.pt" if a.resume == "auto" else Path(a.resume)
        if not resume.is_file():
            raise ConfigError(f"--resume: no checkpoint at {resume}")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    bar = tqdm(total=cfg.steps, desc="train-regressor", unit="step", dynamic_ncols=True,
               disable=not progress_enabled())

    def progress(step: int, m: dict[str, float]) -> None:
        if bar.n < step:
            bar.update(step - bar.n)
        bar.set_postfix(loss=f"{m['loss']:.3f}", rot=f"{m['rot_deg']:.1f}deg", t=f"{m['trans_cm']:.1f}cm",
                        lr=f"{m['lr']:.1e}", refresh=False)

    def message(s: str) -> None:
        tqdm.write(s)

    try:
        rep = train(cfg, a.data, out, resume=resume, device=a.device, progress=progress, message=message)
        if resume is not None:
            bar.n = rep["step"]
            bar.refresh()
    finally:
        bar.close()
    summary = {k: rep[k] for k in ("step", "checkpoint", "weights", "train_pairs", "val_pairs")}
    summary["final_loss"] = rep["losses"][-1] if rep["losses"] else None
    summary["val"] = rep["val"][-1] if rep["val"] else None
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-regressor", help="train the pose-regression network on RGB-D folders with ground truth",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", nargs="+", metavar="DATA_DIR", help="TUM / ETH3D / 7-Scenes / synthetic folders with GT poses")
    p.add_argument("--out", required=True, help="output folder (last.pt, regressor.pth, train_config.json)")
    p.add_argument("--arch", default="vits", help="vitl (released size) | vitb | vits | tiny (default vits)")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps in total (default 2000)")
    p.add_argument("--batch", type=int, default=8, help="pairs per step (default 8)")
    p.add_argument("--lr", type=float, default=1e-4, help="peak AdamW learning rate (default 1e-4)")
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--warmup", type=int, default=100, help="linear warm-up steps, then cosine decay")
    p.add_argument("--max-angle-deg", type=float, default=30.0, help="largest GT relative rotation of a pair")
    p.add_argument("--max-dist-m", type=float, default=0.3, help="largest GT relative translation of a pair")
    p.add_argument("--max-gap", type=int, default=60, help="largest frame gap of a pair (after --stride)")
    p.add_argument("--val-split", type=float, default=0.1,
                   help="share of each sequence's last frames held out for validation RPE (0 = none)")
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--ckpt-every", type=int, default=250, help="write OUT/last.pt every N steps (atomic)")
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="continue from CKPT (default OUT/last.pt)")
    p.add_argument("--stride", type=int, default=1, help="keep every Nth frame")
    p.add_argument("--max-frames", type=int, help="read at most N frames per folder")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast on CPU (faster on AMX CPUs)")
    p.add_argument("--device", help="cpu | cuda (default: cuda when available)")
    p.add_argument("--threads", type=int, help="torch CPU threads (1 is much faster on a CPU shared with other jobs)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train_regressor)
