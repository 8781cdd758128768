"""Where the engine runs: ``--device auto|cpu|cuda`` resolution and pinned host-to-device uploads.

The frame loop keeps the volume, the particle sets and the frames on one device; only the frames go up
(once each, through a reusable pinned staging buffer) and only poses and small statistics come back.
"""
from __future__ import annotations

import logging

import numpy as np
import torch

from profusion_live.errors import BackendError

__all__ = ["DEVICES", "Uploader", "cuda_usable", "resolve_device"]

log = logging.getLogger(__name__)

DEVICES = ("auto", "cpu", "cuda")


def cuda_usable() -> tuple[bool, str]:
    """(whether the CUDA kernels can run here, why not)."""
    from profusion_live import ops

    if not torch.cuda.is_available():
        why = "this torch has no CUDA" if not torch.version.cuda else "no CUDA GPU is visible"
        return False, why
    if not ops.cuda_built():
        return False, ("profusion_live._C was built without CUDA (rebuild: PROFUSION_CUDA=1 pip install "
                       "--no-build-isolation -e .)")
    return True, ""


def resolve_device(name: str | torch.device | None) -> torch.device:
    """``auto``: the GPU when torch sees one and the kernels were built with CUDA, else the CPU; ``cpu``;
    ``cuda`` / ``cuda:N``: that GPU, or a :class:`BackendError` saying why it cannot be used."""
    if isinstance(name, torch.device):
        name = str(name)
    name = (name or "auto").strip().lower()
    if name == "cpu":
        return torch.device("cpu")
    if name == "auto":
        ok, why = cuda_usable()
        if ok:
            return torch.device("cuda", torch.cuda.current_device())
        log.debug("device auto -> cpu (%s)", why)
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        ok, why = cuda_usable()
        if not ok:
            raise BackendError(f"--device {name} requested but {why}; use --device cpu")
        dev = torch.device(name)
        return torch.device("cuda", torch.cuda.current_device() if dev.index is None else dev.index)
    raise BackendError(f"unknown device {name!r}: choose one of {', '.join(DEVICES)} (or cuda:N)")


class Uploader:
    """Host-to-device copies through reusable pinned buffers (one per name and shape), so that uploading a
    frame is one asynchronous DMA. A buffer is reused only after its previous copy has finished."""

    def __init__(self, device: torch.device) -> None:
        self.device = torch.device(device)
        self._bufs: dict[tuple, tuple[torch.Tensor, torch.cuda.Event | None]] = {}

    def __call__(self, name: str, arr: np.ndarray) -> torch.Tensor:
        a = np.ascontiguousarray(arr)
        if self.device.type == "cpu":
            return torch.from_numpy(a)
        key = (name, a.shape, a.dtype.str)
        buf, ev = self._bufs.get(key, (None, None))
        if buf is None:
            buf = torch.empty(a.shape, dtype=torch.from_numpy(np.empty(0, a.dtype)).dtype, pin_memory=True)
        elif ev is not None:
            ev.synchronize()
        buf.numpy()[...] = a
        out = buf.to(self.device, non_blocking=True)
        ev = torch.cuda.Event()
        ev.record(torch.cuda.current_stream(self.device))
        self._bufs[key] = (buf, ev)
        return out
