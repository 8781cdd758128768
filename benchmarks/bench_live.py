"""Live-pipeline throughput on real 640x480 recordings, and the share of frames dropped at 30 FPS input.

Each sequence is replayed as its dataset folder (PNG colour + 16-bit PNG depth: ~13 ms of decoding per
frame on this machine) and as an MCAP recording made from it with ``profusion convert`` (JPEG colour,
zstd-compressed raw depth: what ``profusion scan --record`` writes; ~3 ms of decoding). For each:
  offline   Reconstruction.run over the frames (the baseline: no threads)
  replay    the live pipeline, blocking queue, every frame tracked: end-to-end FPS
  paced     the live pipeline fed at ``--fps`` (like a camera), size-1 latest-frame-wins queue, with the
            default frame budget (RO refinement cut after 75 % of the frame period, ``cut`` frames):
            frames dropped, tracked FPS, end-to-end latency, ATE
  paced-nob the same without a frame budget (the baseline: every frame refined to convergence)

    /work/venv/bin/python benchmarks/bench_live.py                       # fr1_rpy_first40, 7-Scenes kitchen (40)
    /work/venv/bin/python benchmarks/bench_live.py --seq 7scenes_redkitchen_0000-0199 --max-frames 120 --format mcap
    /work/venv/bin/python benchmarks/bench_live.py --seq tum_fr1_desk_first9 --max-frames 9 --json out.json

``--viewer``: instead, the cost of the Foxglove live view on a long scan. The sequence is fed at ``--fps``
(live mode, default frame budget) with no viewer, then with a viewer whose trajectory was preloaded with
0 / 2000 / 4000 / 10000 synthetic poses (``--preload``) and one real WebSocket client subscribed to every
topic and reading everything: tracked FPS, drops, tracking and viewer ms per frame, bytes received.

    /work/venv/bin/python benchmarks/bench_live.py --viewer --seq 7scenes_redkitchen_0000-0199 --max-frames 150
    git show <rev>:profusion_live/pipeline/viewer.py > /tmp/old_viewer.py    # before / after, interleaved
    /work/venv/bin/python benchmarks/bench_live.py --viewer --compare-viewer /tmp/old_viewer.py ...
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live import ops
from profusion_live.capture.convert import convert_dataset
from profusion_live.capture.replay import DatasetSource
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.eval.trajectory import ate
from profusion_live.pipeline.live import LiveOptions, LivePipeline
from profusion_live.pipeline.reconstruct import Reconstruction

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DEFAULT_SEQS = ("tum_fr1_rpy_first40", "7scenes_redkitchen_0000-0199")


def _open(path: Path, max_frames: int):
    """The dataset (folder or recording) behind a replay source of ``path``."""
    src = DatasetSource(path, max_frames=max_frames)
    src.open()
    return src.ds


def _ate_cm(rec, ds) -> float:
    gt = ds.groundtruth()
    if gt is None or len(rec.results) < 3:
        return float("nan")
    try:
        t, P = rec.trajectory()
        return 100 * ate(t, P, gt[0], gt[1]).rmse_m
    except Exception:  # noqa: BLE001 - too few matched poses: no figure
        return float("nan")


def bench_seq(name: str, path: Path, fmt: str, max_frames: int, fps: float, offline: bool, cfg) -> list[dict]:
    rows = []
    ds = _open(path, max_frames)
    w, h = ds.intrinsics.width, ds.intrinsics.height
    base = {"sequence": name, "format": fmt, "size": f"{w}x{h}", "frames": len(ds)}
    if offline:
        rec = Reconstruction(cfg, ds.layout)
        t0 = time.perf_counter()
        rec.run(ds.iter_frames(), progress=False)
        el = time.perf_counter() - t0
        rows.append({**base, "mode": "offline", "tracked": len(rec.results), "fps": len(rec.results) / el,
                     "track_ms": float(np.median(rec.frame_ms)), "e2e_ms": float("nan"), "e2e_p95_ms": float("nan"),
                     "dropped": 0, "dropped_pct": 0.0, "budget_cut": 0, "ate_cm": _ate_cm(rec, ds)})
        offline_poses = rec.trajectory()[1]
    for mode in ("replay", "paced", "paced-nobudget"):
        paced = mode != "replay"
        src = DatasetSource(path, realtime=paced, fps=fps if paced else None, max_frames=max_frames)
        opts = LiveOptions(mode="live" if paced else "replay", snapshot_every=0,
                           frame_budget_ms=0 if mode == "paced-nobudget" else None)
        pipe = LivePipeline(src, cfg, layout=ds.layout, progress=False, options=opts)
        pipe.run()
        lv = pipe.report()["live"]
        sm = lv["stage_ms"]
        label = {"replay": "replay", "paced": f"paced@{fps:g}", "paced-nobudget": f"paced@{fps:g}-nob"}[mode]
        row = {**base, "mode": label, "tracked": lv["processed"],
               "fps": lv["fps"], "track_ms": sm["track"]["median"], "e2e_ms": sm["e2e"]["median"],
               "e2e_p95_ms": sm["e2e"]["p95"], "dropped": lv["dropped"]["capture"],
               "dropped_pct": 100 * lv["dropped_share"], "budget_cut": lv["budget_stops"],
               "ate_cm": _ate_cm(pipe.rec, ds)}
        if mode == "replay" and offline:
            row["same_as_offline"] = bool(np.array_equal(pipe.rec.trajectory()[1], offline_poses))
        rows.append(row)
    return rows


class _ViewerClient:
    """A real WebSocket client on its own thread: subscribes to every advertised topic, reads all."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.bytes = 0
        self.messages = 0
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._stop: Any = None
        self._loop: Any = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import asyncio

        asyncio.run(self._main())

    async def _main(self) -> None:
        import asyncio

        import websockets

        SUBPROTOCOL = "foxglove.sdk.v1"

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOL], max_size=None,
                                          close_timeout=0.5) as ws:
                chans: dict[str, Any] = {}
                while len(chans) < 7:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 20))
                    if m["op"] == "advertise":
                        chans.update({c["topic"]: c for c in m["channels"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i + 1, "channelId": c["id"]} for i, c in enumerate(chans.values())]}))
                self.ready.set()

                async def read() -> None:
                    async for msg in ws:
                        self.bytes += len(msg)
                        self.messages += 1
                rx = asyncio.ensure_future(read())
                await self._stop.wait()
                rx.cancel()
        except BaseException as e:  # noqa: BLE001 - reported by the benchmark
            self.error = e
            self.ready.set()

    def start(self) -> _ViewerClient:
        self.thread.start()
        self.ready.wait(30)
        if self.error is not None:
            raise self.error
        return self

    def close(self) -> None:
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)


def _synthetic_poses(n: int) -> list[np.ndarray]:
    """A long walk around a room (a slow helix), standing in for a long scan's trajectory."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / 3000.0
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [2 * np.sin(a), 0.1 * np.sin(i / 50.0), 2 * np.cos(a)]
        out.append(T)
    return out


def _viewer_class(path: str | None) -> Any:
    """FoxgloveViewer of this checkout, or of the ``viewer.py`` file at ``path`` (e.g. the version before
    issue 21, ``git show <rev>:profusion_live/pipeline/viewer.py > old_viewer.py``), loaded beside it."""
    if path is None:
        from profusion_live.pipeline.viewer import FoxgloveViewer

        return FoxgloveViewer
    import importlib.util

    spec = importlib.util.spec_from_file_location("profusion_bench_old_viewer", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.FoxgloveViewer


def bench_viewer(name: str, path: Path, max_frames: int, fps: float, preloads: list[int], cfg,
                 compare: str | None = None) -> list[dict]:
    impls = [("", _viewer_class(None))] + ([("old ", _viewer_class(compare))] if compare else [])
    rows = []
    ds = _open(path, max_frames)
    runs = [(None, "", None)] + [(n, label, cls) for n in preloads for label, cls in impls]
    for n, label, cls in runs:  # new and old interleaved per length: the same machine load for both
        src = DatasetSource(path, realtime=True, fps=fps, max_frames=max_frames)
        viewer, client = None, None
        if n is not None:
            viewer = cls(port=0)
            viewer.start()
            client = _ViewerClient(viewer.port).start()
            if hasattr(viewer, "preload_trajectory"):
                viewer.preload_trajectory(_synthetic_poses(n))
                if not viewer.wait_subscribed(["/scan/pose", "/scan/trajectory"], 20):
                    raise RuntimeError("the benchmark client did not subscribe")
            else:  # the viewer of earlier versions (PYTHONPATH=an older checkout): the before/after table
                viewer._traj.extend(_synthetic_poses(n))
                time.sleep(1.0)
        pipe = LivePipeline(src, cfg, layout=ds.layout, progress=False, consumers=[viewer] if viewer else [],
                            options=LiveOptions(mode="live", snapshot_every=2.0 if viewer else 0))
        try:
            pipe.run()
        finally:
            if client is not None:
                client.close()
        lv = pipe.report()["live"]
        sm = lv["stage_ms"]
        rows.append({"sequence": name, "frames": len(ds), "viewer": "none" if n is None else f"{label}{n} poses",
                     "tracked": lv["processed"], "fps": lv["fps"], "track_ms": sm["track"]["median"],
                     "track_p95_ms": sm["track"]["p95"], "e2e_ms": sm["e2e"]["median"],
                     "viewer_ms": sm.get("viewer", {}).get("median", float("nan")),
                     "viewer_p95_ms": sm.get("viewer", {}).get("p95", float("nan")),
                     "dropped": lv["dropped"]["capture"], "dropped_pct": 100 * lv["dropped_share"],
                     "client_mb": (client.bytes / 2**20) if client else 0.0})
    return rows


def _print_viewer(rows: list[dict]) -> None:
    hdr = (f"{'sequence':30s} {'viewer':16s} {'frames':>6s} {'tracked':>7s} {'FPS':>6s} {'track ms':>8s} {'p95':>5s} "
           f"{'e2e ms':>6s} {'viewer ms':>9s} {'p95':>5s} {'dropped':>7s} {'drop %':>6s} {'client MB':>9s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['sequence']:30s} {r['viewer']:16s} {r['frames']:6d} {r['tracked']:7d} {r['fps']:6.2f} "
              f"{r['track_ms']:8.1f} {r['track_p95_ms']:5.0f} {r['e2e_ms']:6.0f} {r['viewer_ms']:9.2f} "
              f"{r['viewer_p95_ms']:5.1f} {r['dropped']:7d} {r['dropped_pct']:6.1f} {r['client_mb']:9.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", action="append", help="sequence folder name under ../shared/data (repeatable)")
    ap.add_argument("--max-frames", type=int, default=40)
    ap.add_argument("--fps", type=float, default=30.0, help="paced input rate")
    ap.add_argument("--no-offline", action="store_true", help="skip the offline baseline")
    ap.add_argument("--iterations", type=int, help="RO iterations (default: the config's)")
    ap.add_argument("--format", choices=("folder", "mcap", "both"), default="both",
                    help="replay the dataset folder, an MCAP recording converted from it, or both (default)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    ap.add_argument("--viewer", action="store_true", help="measure the live viewer's cost instead (see above)")
    ap.add_argument("--preload", type=int, nargs="+", default=[0, 2000, 4000, 10000],
                    help="with --viewer: trajectory lengths to preload")
    ap.add_argument("--compare-viewer", metavar="VIEWER.py",
                    help="with --viewer: also run the FoxgloveViewer of this file (an older viewer.py), interleaved")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cfg = load_config(None).with_overrides(tracking={"iterations": a.iterations})
    seqs = a.seq or list(DEFAULT_SEQS)
    # warm-up, untimed: particle sets, caches, first-touch memory of the volume. Measured: the first full run
    # of a process is ~2x slower per frame than the following ones (a 3-frame warm-up was not enough).
    for s in seqs:
        if (DATA / s).is_dir():
            w = open_dataset(DATA / s, max_frames=a.max_frames)
            Reconstruction(cfg, w.layout).run(w.iter_frames(), progress=False)
            break
    rows = []
    if a.viewer:
        for s in seqs:
            if (DATA / s).is_dir():
                rows.extend(bench_viewer(s, DATA / s, a.max_frames, a.fps, a.preload, cfg, a.compare_viewer))
        load = os.getloadavg()
        print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f}; kernels {ops.backend()}; "
              f"input paced at {a.fps:g} FPS, one WebSocket client reading every topic")
        _print_viewer(rows)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=2))
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_live_") as tmp:
        for s in seqs:
            if not (DATA / s).is_dir():
                print(f"skipping {s}: {DATA / s} not found", file=sys.stderr)
                continue
            if a.format in ("folder", "both"):
                rows.extend(bench_seq(s, DATA / s, "folder", a.max_frames, a.fps, not a.no_offline, cfg))
            if a.format in ("mcap", "both"):
                rec_path = Path(tmp) / f"{s}.mcap"
                convert_dataset(DATA / s, rec_path, max_frames=a.max_frames)
                rows.extend(bench_seq(s, rec_path, "mcap", a.max_frames, a.fps, not a.no_offline, cfg))
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} (shared machine: timings are noisy); "
          f"kernels {ops.backend()}; torch threads {__import__('torch').get_num_threads()}")
    hdr = (f"{'sequence':30s} {'format':6s} {'size':8s} {'mode':12s} {'frames':>6s} {'tracked':>7s} {'FPS':>6s} {'track ms':>8s} "
           f"{'e2e ms':>7s} {'e2e p95':>7s} {'dropped':>7s} {'drop %':>6s} {'cut':>4s} {'ATE cm':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['sequence']:30s} {r['format']:6s} {r['size']:8s} {r['mode']:12s} {r['frames']:6d} {r['tracked']:7d} {r['fps']:6.2f} "
              f"{r['track_ms']:8.0f} {r['e2e_ms']:7.0f} {r['e2e_p95_ms']:7.0f} {r['dropped']:7d} {r['dropped_pct']:6.1f} "
              f"{r['budget_cut']:4d} {r['ate_cm']:6.2f}"
              + ("" if "same_as_offline" not in r else f"  same trajectory as offline: {r['same_as_offline']}"))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
