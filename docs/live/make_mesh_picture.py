"""Renders docs/live/streamed_mesh.png: the union of the /scan/mesh blocks the live viewer streams.

Runs the shipped TUM desk frames through the engine, feeds a map snapshot after each frame to the viewer's
MeshStreamer (exactly what `scan --viewer` sends on /scan/mesh, minus the WebSocket), keeps the latest mesh of
every block and renders their union. ``python docs/live/make_mesh_picture.py``
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.eval.plots import render_mesh_png
from profusion_live.pipeline.live import MapSnapshot
from profusion_live.pipeline.mesh_stream import MeshStreamer
from profusion_live.pipeline.reconstruct import Reconstruction

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


def main() -> None:
    cfg = load_config(None).with_overrides(volume={"voxel_size": 0.01, "dims": (256, 256, 256)})
    rec = Reconstruction(cfg, "tum")
    ms = MeshStreamer(max_blocks=100_000)
    blocks: dict = {}
    sent = 0
    for f in open_dataset(REPO / "tests" / "data" / "tum_fr1_desk_first9"):
        res = rec.step(f)
        for k, m in ms.update(MapSnapshot.of(rec.volume, res.index, res.pose)):
            blocks[k] = m
            sent += 1
    vs, fs, cs, off = [], [], [], 0
    for m in blocks.values():
        if m.is_empty:
            continue
        vs.append(m.vertices)
        fs.append(m.faces + off)
        cs.append(m.colors)
        off += len(m.vertices)
    v, f, c = np.concatenate(vs), np.concatenate(fs), np.concatenate(cs)
    render_mesh_png(HERE / "streamed_mesh.png", v, f, c, width=800, height=600)
    print(f"{len(blocks)} blocks, {sent} block updates streamed, {len(v)} vertices, {len(f)} faces")


if __name__ == "__main__":
    main()
