"""``profusion``: reconstruct recorded RGB-D sequences with PROFusion-style RO + TSDF fusion.

Every subcommand turns a ``ProfusionError`` into one clear line on stderr and exit code 1.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from profusion_live.errors import ProfusionError

log = logging.getLogger("profusion_live")

EPILOG = """examples:
  profusion demo                                   # synthetic fast-motion scene, no camera, no download
  profusion reconstruct ../shared/data/tum_fr1_rpy_first40 --out out/rpy
  profusion reconstruct ../shared/data/7scenes_redkitchen_0000-0199 --out out/kitchen --stride 2
  profusion eval ../shared/data/tum_fr1_rpy_first40/groundtruth.txt out/rpy/trajectory.txt
  profusion mesh out/rpy/volume.npz --out out/rpy/mesh_again.ply
"""


# Each module has ``register(subparsers)`` adding its subcommands (with ``set_defaults(func=...)``).
EXTRA_COMMAND_MODULES = ("profusion_live.cli.capture_cmds", "profusion_live.cli.train_cmds",
                         "profusion_live.cli.live_cmds", "profusion_live.cli.calib_cmds",
                         "profusion_live.cli.regress_cmds")


def _add_data_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input selection")
    g.add_argument("--stride", type=int, help="keep every Nth frame (default 1)")
    g.add_argument("--drop", type=float, help="drop this fraction of frames at random, seeded (mimics an unstable stream)")
    g.add_argument("--seed", type=int, help="seed for --drop (default 0)")
    g.add_argument("--max-frames", type=int, help="process at most N frames")
    g.add_argument("--depth-scale", type=float, help="raw depth units per metre (default: the dataset's, e.g. 5000 for TUM)")
    g.add_argument("--intrinsics", help="intrinsics YAML profile (path or name in calib/) overriding the dataset's")
    g.add_argument("--intrinsics-scale", type=float, metavar="S",
                   help="scale the intrinsics by S (images resized: e.g. 0.5 for 320x240 images, 640x480 intrinsics)")


def _add_engine_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("volume")
    g.add_argument("--voxel-size", type=float, help="voxel edge in metres (default by scale: 0.01 TUM, 0.02 rooms)")
    g.add_argument("--trunc", type=float, help="truncation distance in metres (default 4 voxels, >= 3 cm)")
    g.add_argument("--dims", type=int, nargs=3, metavar=("X", "Y", "Z"),
                   help="grid size in voxels (sparse storage: the first window, which grows)")
    g.add_argument("--storage", choices=["sparse", "dense"],
                   help="volume storage: sparse bricks allocated on first touch, with no fixed extent (default; memory ~ observed surface, capped by --max-memory) or a dense, fixed grid of --dims")
    g.add_argument("--max-memory", type=float, metavar="GIB",
                   help="memory cap of a sparse volume in GiB (default: half the available memory)")
    g.add_argument("--spill", metavar="DIR",
                   help="at the memory cap, move the bricks farthest from the camera to DIR (long scans)")
    g.add_argument("--depth-max", type=float, help="ignore depth beyond this many metres (default 8)")
    g.add_argument("--device", help="where the volume and the RO loop run: auto (GPU if usable, default), cpu, "
                                    "cuda or cuda:N")
    g = p.add_argument_group("tracking")
    g.add_argument("--start", choices=["zero", "const_vel", "features", "imu", "mix"],
                   help="RO start pose: zero motion (= ROSEFusion), constant velocity, ORB features + RANSAC, IMU gyro, "
                        "or mix (default: every available candidate, the best of one RO sweep continues; features "
                        "only when the cheap starts fail, see tracking.feature_policy)")
    g.add_argument("--iterations", type=int, help="RO iterations per frame (default 20)")
    g.add_argument("--no-early-stop", action="store_true", help="always run all RO iterations")
    g.add_argument("--method", choices=["ours", "reference"],
                   help="tracker: ours (default) or reference = the paper's tracker exactly (starts {previous, "
                        "previous x network}, 20 iterations, fusion of every tracked frame, free-space carving)")
    g.add_argument("--carve", action="store_true", help="free-space carving in our mode (volume.carve_free_space)")
    g.add_argument("--bootstrap-revise", action="store_true",
                   help="once past the first 3 s (or at the end of a shorter stream), track those frames again "
                        "backwards in the background (each against the map of the frames after it) and re-integrate "
                        "them in the map at the new poses (tracking.bootstrap_revise; live too; for fast-motion "
                        "starts)")
    p.add_argument("--config", help="YAML config file (sections volume/tracking/data) applied over the defaults")


def _add_offline_args(p: argparse.ArgumentParser) -> None:
    """Options of the offline runs only (reconstruct, replay)."""
    p.add_argument("--global-pass", action="store_true",
                   help="after tracking: track the first 3 s again backwards (each early frame against the map of "
                        "the frames after it), then fuse the sequence again at the new poses (tracking.global_pass; "
                        "for fast-motion scans; ignored with --live)")


def _config_from_args(a: argparse.Namespace):
    from profusion_live.config import load_config

    cfg = load_config(getattr(a, "config", None))
    return cfg.with_overrides(
        data=dict(stride=getattr(a, "stride", None), drop=getattr(a, "drop", None), seed=getattr(a, "seed", None),
                  max_frames=getattr(a, "max_frames", None), depth_scale=getattr(a, "depth_scale", None),
                  intrinsics=getattr(a, "intrinsics", None), intrinsics_scale=getattr(a, "intrinsics_scale", None)),
        volume=dict(voxel_size=getattr(a, "voxel_size", None), trunc=getattr(a, "trunc", None),
                    dims=tuple(a.dims) if getattr(a, "dims", None) else None, depth_max=getattr(a, "depth_max", None),
                    carve_free_space=True if getattr(a, "carve", False) else None,
                    storage=getattr(a, "storage", None), max_memory=getattr(a, "max_memory", None),
                    spill=getattr(a, "spill", None),
                    device=getattr(a, "device", None)),
        tracking=dict(method=getattr(a, "method", None), start=getattr(a, "start", None),
                      iterations=getattr(a, "iterations", None),
                      early_stop=False if getattr(a, "no_early_stop", False) else None,
                      global_pass=True if getattr(a, "global_pass", False) else None,
                      bootstrap_revise=True if getattr(a, "bootstrap_revise", False) else None),
    )


def _summary(rep: dict, out: Path) -> str:
    lines = [(f"frames {rep['frames']}: tracked {rep['tracked']}, failed {rep['failed']}, gated {rep['gated']}, "
              f"unreadable {len(rep['skipped_unreadable'])}"),
             (f"speed: {rep['fps']:.1f} FPS end to end (RO {rep['stage_ms'].get('ro', {}).get('median', 0):.1f} ms, "
              f"integrate {rep['stage_ms'].get('integrate', {}).get('median', 0):.1f} ms median; "
              f"kernels {rep['kernel_backend']})")]
    if "ate" in rep and "rmse_cm" in rep["ate"]:
        lines.append(f"ATE-RMSE {rep['ate']['rmse_cm']:.2f} cm, orientation RMSE {rep['ate']['rot_rmse_deg']:.2f} deg "
                     f"({rep['ate']['n_matched']} poses matched to ground truth"
                     f"{'; ' + rep['ate']['scope'] if 'scope' in rep['ate'] else ''})")
    if "mesh" in rep:
        lines.append(f"mesh: {rep['mesh']['vertices']} vertices, {rep['mesh']['faces']} faces")
    from profusion_live.outputs import written_names

    lines.append(f"outputs in {out}/: {' '.join(written_names(out))}")
    return "\n".join(lines)


MIN_TRACKED_SHARE = 0.10
"""A run that tracked fewer than this share of its frames (after the first) exits 1 (outputs still written)."""


def check_tracked(rep: dict, out: Path) -> None:
    """Raise TrackingError when fewer than :data:`MIN_TRACKED_SHARE` of the frames after the first were tracked."""
    from profusion_live.errors import TrackingError

    n = int(rep.get("frames", 0)) - 1
    if n < 1 or rep.get("interrupted") or rep.get("tracked", 0) >= MIN_TRACKED_SHARE * n:
        return
    raise TrackingError(
        f"only {rep.get('tracked', 0)} of the {n} frames after the first were tracked "
        f"(< {MIN_TRACKED_SHARE:.0%}); the outputs in {out}/ are written but are no reconstruction: check the "
        f"intrinsics (--intrinsics, --intrinsics-scale), the depth scale (--depth-scale) and the frame order")


def cmd_reconstruct(a: argparse.Namespace) -> int:
    from profusion_live.outputs import OutputSet

    cfg = _config_from_args(a)
    out = Path(a.out) if a.out else Path("out") / Path(a.input).resolve().name
    with OutputSet(out) as outs:  # locked and writable before the engine is even imported
        from profusion_live.pipeline.reconstruct import reconstruct

        rep = reconstruct(a.input, outs, cfg, progress=not a.quiet, save_volume=a.save_volume, mesh=not a.no_mesh)
    print(_summary(rep, out))
    check_tracked(rep, out)
    return 130 if rep.get("interrupted") or rep.get("interrupted_while_writing") else 0


def cmd_eval(a: argparse.Namespace) -> int:
    from profusion_live.eval.trajectory import evaluate_files, format_report

    res = evaluate_files(a.estimate, a.groundtruth, max_diff=a.max_diff)
    print(json.dumps(res, indent=2) if a.json else format_report(res))
    return 0


def cmd_mesh(a: argparse.Namespace) -> int:
    from profusion_live.fusion.mesh import write_ply
    from profusion_live.fusion.volume import TSDFVolume

    vol = TSDFVolume.load(a.volume)
    t0 = time.perf_counter()
    m = vol.extract_mesh()
    out = Path(a.out) if a.out else Path(a.volume).with_name("mesh.ply")
    write_ply(out, m)
    print(f"{out}: {len(m.vertices)} vertices, {len(m.faces)} faces ({time.perf_counter() - t0:.2f} s)")
    return 0


def cmd_synth(a: argparse.Namespace) -> int:
    from profusion_live.errors import ConfigError
    from profusion_live.synth import generate_sequence

    scene = None
    motion, frames = a.motion, a.frames
    if a.scene == "rooms":
        from profusion_live.synth.rooms import make_rooms
        from profusion_live.synth.trajectory import walk_frames

        try:
            scene = make_rooms(a.scene_seed, tuple(a.extent), tuple(a.rooms) if a.rooms else None, a.room[2])
        except ValueError as e:
            raise ConfigError(str(e)) from None
        motion = motion or "walk"
        if frames is None:
            if motion != "walk":
                raise ConfigError("--scene rooms with a motion other than 'walk' needs --frames")
            frames = walk_frames(scene, a.seed, a.walk_speed)
    elif motion == "walk":
        raise ConfigError("--motion walk needs a multi-room scene (--scene rooms)")
    motion, frames = motion or "fast", 60 if frames is None else frames
    info = generate_sequence(a.out, scene_seed=a.scene_seed, motion=motion, n_frames=frames, sensor=a.sensor,
                             width=a.width, height=a.height, seed=a.seed, drop_rate=a.drop_rate,
                             room_size=tuple(a.room), imu=a.imu, scene=scene)
    print(f"wrote {frames} frames to {a.out}")
    stats = info.get("motion_stats") if isinstance(info, dict) else None
    if stats:
        print("motion: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()))
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from profusion_live.pipeline.demo import run_demo

    cfg = _config_from_args(a)
    rep = run_demo(Path(a.out), cfg, frames=a.frames, width=a.width, height=a.height, motion=a.motion,
                   progress=not a.quiet)
    print(_summary(rep, Path(a.out)))
    print(f"pictures: {a.out}/mesh.png (the reconstruction) and {a.out}/trajectory.png (estimate vs ground truth)")
    check_tracked(rep, Path(a.out))
    return 130 if rep.get("interrupted") or rep.get("interrupted_while_writing") else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="profusion", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Robust dense RGB-D reconstruction: randomized-optimization tracking against a TSDF, "
                    "TSDF fusion, colored mesh output.")
    from profusion_live import __version__

    p.add_argument("--version", action="version", version=f"profusion {__version__}")
    _add_verbosity(p, top=True)
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")

    r = sub.add_parser("reconstruct", help="reconstruct a dataset folder (TUM, ETH3D, 7-Scenes, FastCaMo, Femto Bolt)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Track and fuse a recorded RGB-D sequence; writes trajectory.txt, mesh.ply, "
                                   "config.yaml and report.json (with ATE when ground truth exists).")
    r.add_argument("input", help="dataset folder (layout auto-detected)")
    r.add_argument("--out", help="output folder (default out/<input name>)")
    r.add_argument("--save-volume", action="store_true", help="also save the TSDF as volume.npz (for `profusion mesh`)")
    r.add_argument("--no-mesh", action="store_true", help="skip mesh extraction")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_data_args(r)
    _add_engine_args(r)
    _add_offline_args(r)
    r.set_defaults(func=cmd_reconstruct)

    e = sub.add_parser("eval", help="ATE / RPE of a TUM trajectory against ground truth (REF EST, as evo_ape)",
                       description="ATE (SE(3)-aligned), orientation and RPE of an estimated trajectory against a "
                                   "reference. Ground truth first, like `evo_ape tum REF EST`.")
    e.add_argument("groundtruth", help="reference / ground-truth trajectory (TUM format)")
    e.add_argument("estimate", help="estimated trajectory (TUM format)")
    e.add_argument("--max-diff", type=float, default=0.02, help="timestamp association tolerance in seconds")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.set_defaults(func=cmd_eval)

    m = sub.add_parser("mesh", help="extract a mesh from a saved volume (volume.npz)")
    m.add_argument("volume", help="volume.npz written by `reconstruct --save-volume`")
    m.add_argument("--out", help="output PLY (default: mesh.ply beside the volume)")
    m.set_defaults(func=cmd_mesh)

    s = sub.add_parser("synth", help="render a synthetic RGB-D sequence with ground truth (TUM layout)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("out", help="output folder")
    s.add_argument("--scene", default="room", choices=["room", "rooms"],
                   help="'room': one furnished room (--room); 'rooms': a storey of connected furnished rooms "
                        "(--extent, --rooms, height from --room H), walked through with --motion walk")
    s.add_argument("--motion", default=None, choices=["smooth", "fast", "shake", "fast_rotation", "walk"],
                   help="default: 'fast' in a room, 'walk' (through every room) in --scene rooms")
    s.add_argument("--sensor", default="raw", choices=["raw", "noisy"])
    s.add_argument("--frames", type=int, default=None,
                   help="default: 60; for a walk, as many as --walk-speed takes")
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--room", type=float, nargs=3, default=(4.0, 5.0, 2.7), metavar=("W", "D", "H"))
    s.add_argument("--extent", type=float, nargs=2, default=(20.0, 20.0), metavar=("X", "Y"),
                   help="--scene rooms: size of the storey in metres (e.g. 5 5 for a small test scene)")
    s.add_argument("--rooms", type=int, nargs=2, default=None, metavar=("NX", "NY"),
                   help="--scene rooms: rooms per axis (default: ~6.5 m rooms, at least 2 x 2)")
    s.add_argument("--walk-speed", type=float, default=1.0,
                   help="--motion walk without --frames: walking speed in m/s (the frame count follows)")
    s.add_argument("--scene-seed", type=int, default=0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--drop-rate", type=float, default=0.0)
    s.add_argument("--imu", action="store_true", help="also write imu.txt: gyro + accel at 8x the frame rate, "
                   "seeded noise, IMU axes rotated against the camera (synth.json imu.R_cam_imu)")
    s.set_defaults(func=cmd_synth)

    d = sub.add_parser("demo", help="render a small fast-motion scene, reconstruct it, write pictures (no camera, no download)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d.add_argument("--out", default="out/demo", help="output folder")
    d.add_argument("--frames", type=int, default=90)
    d.add_argument("--width", type=int, default=640)
    d.add_argument("--height", type=int, default=480)
    d.add_argument("--motion", default="fast", choices=["smooth", "fast", "shake", "fast_rotation"])
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    d.add_argument("--intrinsics", help="camera profile used instead of the renderer's exact intrinsics")
    _add_engine_args(d)
    d.set_defaults(func=cmd_demo)

    # Subcommands that live in their own modules (capture/recording, training, live scanning).
    import importlib

    for mod in EXTRA_COMMAND_MODULES:  # an ImportError here is a bug: it is raised, never swallowed
        importlib.import_module(mod).register(sub)
    for sp in sub.choices.values():  # -v / -q accepted after the subcommand too
        _add_verbosity(sp, top=False)
    return p


def _sigterm_as_sigint() -> None:
    """SIGTERM gets the same treatment as Ctrl-C in every command (KeyboardInterrupt in the main thread)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, on_term)


def _add_verbosity(p: argparse.ArgumentParser, *, top: bool) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` on ``p`` (skipping either where the subcommand defines it itself).

    On subcommands the default is SUPPRESS, so a flag given before the subcommand is not reset after it.
    """
    have = {o for a in p._actions for o in a.option_strings}
    kw: dict[str, Any] = {} if top else {"default": argparse.SUPPRESS}
    if "-v" not in have and "--verbose" not in have:
        p.add_argument("-v", "--verbose", action="store_true", help="log debug details", **kw)
    if "-q" not in have and "--quiet" not in have:
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings and errors only", **kw)


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    verbose, quiet = bool(getattr(a, "verbose", False)), bool(getattr(a, "quiet", False))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s" if verbose else "%(message)s")
    for noisy in ("matplotlib", "PIL", "numba"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if not getattr(a, "cmd", None):
        p.print_help(sys.stderr)
        return 2
    _sigterm_as_sigint()
    try:
        return int(a.func(a) or 0)
    except ProfusionError as e:
        print(f"profusion: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("profusion: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
