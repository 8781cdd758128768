"""``profusion scan`` (live camera) and ``profusion live-replay`` (a recording through the live pipeline).

Both run :mod:`profusion_live.pipeline.live` (capture, tracking + fusion and consumer threads), show a
refreshing status line, stop cleanly on Ctrl-C / SIGTERM / ``--duration`` / end of stream, and always
write ``trajectory.txt``, ``mesh.ply``, ``config.yaml`` and ``report.json`` (live statistics under "live").
"""
from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from profusion_live.errors import DeviceError, ProfusionError

log = logging.getLogger(__name__)


def _sigterm_as_interrupt() -> None:
    if threading.current_thread() is threading.main_thread():
        def handler(signum: int, frame: Any) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, handler)


def _live_summary(rep: dict[str, Any]) -> str:
    lv = rep.get("live", {})
    st = lv.get("stage_ms", {})
    line = (f"live: {lv.get('processed', 0)} of {lv.get('captured', 0)} frames tracked at {lv.get('fps', 0):.1f} FPS, "
            f"{lv.get('dropped', {}).get('capture', 0)} dropped ({100 * lv.get('dropped_share', 0):.1f}%), "
            f"end-to-end latency median {st.get('e2e', {}).get('median', 0):.0f} ms / "
            f"p95 {st.get('e2e', {}).get('p95', 0):.0f} ms")
    if lv.get("budget_stops"):
        line += f"; {lv['budget_stops']} frame(s) refined within the {lv.get('frame_budget_ms')} ms frame budget"
    if lv.get("stalls"):
        line += f"; {len(lv['stalls'])} stall(s), {lv.get('reopens', 0)} reopen attempt(s)"
    if lv.get("stop_reason"):
        line += f"; stopped: {lv['stop_reason']}"
    if "recording" in rep:
        r = rep["recording"]
        line += f"\nrecording: {r.get('path')} ({r.get('written')} frames, {r.get('dropped')} dropped)"
        if r.get("error"):
            line += f"\nrecording FAILED and stopped (the scan went on): {r['error']}; partial file: {r.get('partial')}"
    return line


def _consumers(a: argparse.Namespace, out: Path) -> list[Any]:
    from profusion_live.pipeline.live import SnapshotWriter

    cons: list[Any] = []
    if getattr(a, "viewer", False):
        from profusion_live.pipeline.viewer import FoxgloveViewer

        cons.append(FoxgloveViewer(host=a.host, port=a.port, allow_origins=getattr(a, "viewer_allow_origin", None) or (),
                                   max_clients=getattr(a, "viewer_max_clients", 4)))
    if getattr(a, "mesh_every", 0):
        cons.append(SnapshotWriter(out / "live_mesh.ply"))
    return cons


def _snapshot_every(a: argparse.Namespace) -> float:
    vals = [v for v in (getattr(a, "mesh_every", 0) or 0, 2.0 if getattr(a, "viewer", False) else 0) if v > 0]
    return min(vals) if vals else 0.0


def _run(a: argparse.Namespace, source: Any, outs: Any, cfg: Any, mode: str, recorder: Any = None) -> dict[str, Any]:
    from profusion_live.cli.main import _summary, check_tracked
    from profusion_live.pipeline.live import LiveOptions, run_live

    layout = _source_layout(getattr(source, "ds", None))
    opts = LiveOptions(mode=mode, duration=a.duration, stall_timeout=a.stall_timeout, max_stall=a.max_stall,
                       snapshot_every=_snapshot_every(a), frame_budget_ms=getattr(a, "frame_budget_ms", None))
    if getattr(a, "mesh_every", 0):
        log.info("live mesh snapshots: %s (the outputs move to %s/ when the scan ends)",
                 outs.dir / "live_mesh.ply", outs.out)
    rep = run_live(source, outs, cfg, options=opts, layout=layout, consumers=_consumers(a, outs.dir),
                   recorder=recorder, progress=not a.quiet)
    print(_summary(rep, outs.out))
    print(_live_summary(rep))
    check_tracked(rep, outs.out)
    return rep


def _source_layout(ds: Any) -> str | None:
    """The dataset layout that sets the volume preset; for a recording, the layout it was recorded from."""
    if ds is None:
        return None
    layout = getattr(ds, "layout", None)
    if layout == "mcap":
        dev = getattr(ds, "device_metadata", None)
        meta = getattr(ds, "metadata", {}) or {}
        layout = meta.get("source_dataset", {}).get("layout") or (dev.extra.get("layout") if dev else None)
    return layout


def _open(spec: str, **kw: Any) -> Any:
    from profusion_live.capture import open_source

    src = open_source(spec, **kw)
    try:
        src.open()
    except ProfusionError:
        raise
    except Exception as e:  # a vendor SDK's own exception: one clear line all the same
        raise DeviceError(f"could not open camera {spec!r}: {type(e).__name__}: {e}") from e
    return src


def _recorder(path: str | None, source: Any, force: bool = False) -> Any:
    if not path:
        return None
    try:
        from profusion_live.capture.recorder import Recorder
    except ImportError as e:
        print(f"profusion: --record skipped: the MCAP recorder is not available ({e})")
        return None
    return Recorder(path, source.metadata, poses="frames", force=force).start()  # the tracked poses place the camera


def cmd_scan(a: argparse.Namespace) -> int:
    from profusion_live.cli.main import _config_from_args
    from profusion_live.outputs import OutputSet

    _sigterm_as_interrupt()
    cfg = _config_from_args(a)
    spec = a.camera
    kw: dict[str, Any] = {"fps": a.fps}
    if getattr(a, "calibration", None):
        kw["calibration"] = a.calibration
    if spec.startswith("replay:"):  # a recording standing in for the camera: paced like one
        kw.update(realtime=True, loop=a.loop)
    if a.record:
        from profusion_live.capture.mcap_io import check_new_recording

        check_new_recording(a.record, force=a.force)
    with OutputSet(a.out) as outs:  # locked and writable before the camera opens
        source = _open(spec, **kw)
        recorder = _recorder(a.record, source, force=getattr(a, "force", False))
        _run(a, source, outs, cfg, mode="live", recorder=recorder)
    return 0  # Ctrl-C is the normal end of a scan


def cmd_live_replay(a: argparse.Namespace) -> int:
    from profusion_live.capture.replay import DatasetSource
    from profusion_live.cli.main import _config_from_args

    _sigterm_as_interrupt()
    cfg = _config_from_args(a)
    inp = getattr(a, "input", None) or a.recording
    out = Path(a.out) if a.out else Path("out") / Path(inp).resolve().name
    d = cfg.data
    src = DatasetSource(inp, realtime=a.realtime, speed=a.speed, stride=d.stride, drop=d.drop, seed=d.seed,
                        max_frames=d.max_frames, depth_scale=d.depth_scale, intrinsics=d.intrinsics,
                        intrinsics_scale=d.intrinsics_scale)
    from profusion_live.outputs import OutputSet

    with OutputSet(out) as outs:
        src.open()
        rep = _run(a, src, outs, cfg, mode="live" if a.realtime else "replay")
    return 130 if rep.get("interrupted") or rep.get("interrupted_while_writing") else 0


def add_live_options(p: argparse.ArgumentParser, viewer_default: bool = False) -> None:
    """The live-pipeline options, for another command that dispatches to :func:`cmd_live_replay` (e.g.
    ``replay --live``): adds only the options ``p`` does not have yet. ``cmd_live_replay`` reads the path
    from ``a.input`` or ``a.recording``."""
    have = set(p._option_string_actions)
    tmp = argparse.ArgumentParser(add_help=False)
    _add_live_args(tmp, viewer_default)
    tmp.add_argument("--realtime", action="store_true", help="pace frames by their timestamps, drop late frames")
    tmp.add_argument("--speed", type=float, default=1.0, help="with --realtime: playback speed factor")
    g = p.add_argument_group("live pipeline (with --live)")
    for act in tmp._actions:
        if act.option_strings and not (set(act.option_strings) & have):
            g._add_action(act)


def _add_live_args(p: argparse.ArgumentParser, viewer_default: bool) -> None:
    g = p.add_argument_group("live pipeline")
    g.add_argument("--viewer", action=argparse.BooleanOptionalAction, default=viewer_default,
                   help="serve a Foxglove WebSocket live view (open ws://HOST:PORT in the Foxglove app)")
    g.add_argument("--host", default="127.0.0.1", help="viewer address to bind (127.0.0.1: this machine only)")
    g.add_argument("--port", type=int, default=8765, help="viewer port (0: any free port)")
    g.add_argument("--viewer-allow-origin", action="append", metavar="ORIGIN",
                   help="also accept browser clients from this origin, e.g. http://localhost:8080 (repeatable; '*': any). "
                        "By default only non-browser clients and https://app.foxglove.dev / studio.foxglove.dev")
    g.add_argument("--viewer-max-clients", type=int, default=4, help="most viewer clients served at once")
    g.add_argument("--duration", type=float, help="stop after this many seconds")
    g.add_argument("--mesh-every", type=float, default=0.0,
                   help="write OUT/live_mesh.ply from a map snapshot every this many seconds (0: off)")
    g.add_argument("--stall-timeout", type=float, default=2.0,
                   help="seconds without frames before the source is reported stalled and reopened")
    g.add_argument("--max-stall", type=float, help="give up after this many seconds without frames (default: wait)")
    g.add_argument("--frame-budget-ms", type=float, default=None,
                   help="live mode (cameras, paced replays): stop refining a frame's pose after this many ms (after "
                        "one full RO level cycle) rather than fall behind and drop frames; default: 75%% of the "
                        "frame period; 0: off. Unpaced replays never cut refinement (results equal offline)")
    g.add_argument("-q", "--quiet", action="store_true", help="no status line")


def register(sub: Any) -> None:
    from profusion_live.cli.main import _add_data_args, _add_engine_args

    s = sub.add_parser("scan", help="live reconstruction from a depth camera (Ctrl-C stops and writes the outputs)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Track and fuse a live RGB-D camera; Ctrl-C, SIGTERM or --duration stop it and "
                                   "write trajectory.txt, mesh.ply, config.yaml and report.json.")
    s.add_argument("--camera", default="auto",
                   help="auto, orbbec[:SERIAL], openni2[:URI], v4l2[:DEVICE] or replay:PATH (a recording as a camera)")
    s.add_argument("--fps", type=float, help="camera frame rate (default: the camera's, 30)")
    s.add_argument("--record", metavar="SESSION.mcap", help="also record every captured frame to this MCAP file")
    s.add_argument("--force", action="store_true", help="overwrite an existing --record file")
    s.add_argument("--loop", action="store_true", help="with --camera replay:PATH, replay in a loop")
    s.add_argument("--calibration", metavar="PROFILE", help="camera profile (from `profusion calib ...`) used instead "
                   "of the device's; with T_color_depth in it, depth is registered to colour in software")
    s.add_argument("--out", required=True, help="output folder")
    _add_live_args(s, viewer_default=True)
    _add_engine_args(s)
    s.set_defaults(func=cmd_scan)

    r = sub.add_parser("live-replay", help="replay a recording or dataset folder through the live pipeline",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Every frame is tracked in order (same trajectory as `profusion reconstruct`); "
                                   "with --realtime frames come at the recorded pace and, like a camera, the newest "
                                   "frame wins when tracking is slower (dropped frames are counted).")
    r.add_argument("input", help="MCAP recording or dataset folder")
    r.add_argument("--out", help="output folder (default out/<input name>)")
    r.add_argument("--realtime", action="store_true", help="pace frames by their timestamps, drop late frames")
    r.add_argument("--speed", type=float, default=1.0, help="with --realtime: playback speed factor")
    _add_live_args(r, viewer_default=False)
    _add_data_args(r)
    _add_engine_args(r)
    r.set_defaults(func=cmd_live_replay)
