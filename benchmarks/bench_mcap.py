"""MCAP write / replay throughput at 640x480: frames per second, MiB per frame.

    python benchmarks/bench_mcap.py [--frames 60] [--dataset ../shared/data/tum_fr1_desk_first9]

Frames are the dataset's (looped) when it exists, else synthetic (smooth depth, textured colour).
"Write" = encode (JPEG/raw) + protobuf + chunk compression + file write, one thread (what the
recorder's writer thread does); "replay" = McapDataset iteration: read, decompress, decode to
float32 metres + RGB.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from profusion_live.capture.mcap_io import McapFrameWriter
from profusion_live.capture.replay import DatasetSource, McapDataset
from profusion_live.capture.source import SourceMetadata, make_frame
from profusion_live.frame import Intrinsics

CONFIGS = [("jpeg", "zstd"), ("jpeg", "lz4"), ("raw", "zstd"), ("raw", "none")]


def synthetic(n: int) -> tuple[list, SourceMetadata]:
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        depth = (1.5 + 0.5 * np.sin(xx / 80 + i * 0.1) * np.cos(yy / 60)).astype(np.float32)
        noise = rng.integers(0, 30, (480, 640, 1), dtype=np.uint8)
        color = np.dstack([(xx + i * 3) % 256, (yy * 2) % 256, (xx + yy) % 256]).astype(np.uint8) + noise
        frames.append(make_frame(i, depth, color, intr, device_ts_ns=i * 33_333_333))
    return frames, SourceMetadata(backend="synthetic", depth_intrinsics=intr, color_intrinsics=intr, depth_scale=1000.0)


def from_dataset(path: Path, n: int) -> tuple[list, SourceMetadata]:
    src = DatasetSource(path, loop=True)
    with src:
        frames = [src.read(1.0) for _ in range(n)]
    return frames, src.metadata


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--dataset", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data"
                                             / "tum_fr1_desk_first9"))
    a = ap.parse_args()
    ds = Path(a.dataset)
    frames, meta = from_dataset(ds, a.frames) if ds.is_dir() else synthetic(a.frames)
    what = f"{ds.name} (looped)" if ds.is_dir() else "synthetic"
    print(f"{len(frames)} frames of {what}, 640x480, depth 16UC1 lossless, 2 MiB chunks")
    print(f"{'color':>6} {'chunks':>6} | {'write fps':>9} {'MiB/frame':>9} | {'replay fps':>10}")
    with tempfile.TemporaryDirectory() as td:
        for color, comp in CONFIGS:
            p = Path(td) / f"{color}_{comp}.mcap"
            t0 = time.perf_counter()
            w = McapFrameWriter(p, meta, color=color, compression=comp)
            for f in frames:
                w.write_frame(f)
            w.close(fsync=True)
            wt = time.perf_counter() - t0
            t0 = time.perf_counter()
            n = sum(1 for _ in McapDataset(p))
            rt = time.perf_counter() - t0
            assert n == len(frames)
            print(f"{color:>6} {comp:>6} | {len(frames) / wt:9.1f} {p.stat().st_size / 2**20 / len(frames):9.3f} | "
                  f"{n / rt:10.1f}")


if __name__ == "__main__":
    main()
