"""Capture subcommands: ``devices``, ``record``, ``replay``, ``recover``, ``convert``."""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from profusion_live.errors import RecordingError

log = logging.getLogger(__name__)


def _add_output_format(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording format")
    g.add_argument("--color", default="jpeg", choices=["jpeg", "raw", "none"],
                   help="colour as foxglove.CompressedImage JPEG, RawImage rgb8 (lossless) or not at all")
    g.add_argument("--jpeg-quality", type=int, default=90)
    g.add_argument("--chunk-mib", type=float, default=2.0, help="MCAP chunk size in MiB (1-4 keeps crash losses small)")
    g.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    g.add_argument("--depth-format", default="mm", choices=["mm", "float"],
                   help="depth as ROS REP 118: 16UC1 millimetres (Orbbec's native units; finer data such as TUM's "
                        "0.2 mm is quantised to 1 mm) or 32FC1 metres (lossless for any source)")


def cmd_devices(a: argparse.Namespace) -> int:
    from profusion_live.capture.devices import format_report, scan

    rep = scan(openni2_redist=a.openni2_redist, try_orbbec=not a.no_sdk, try_openni=not a.no_sdk)
    if a.json:
        print(json.dumps({"usb": [c.__dict__ for c in rep.usb], "backends": rep.backends, "notes": rep.notes},
                         indent=2))
    else:
        print(format_report(rep))
    return 0


def _config_yaml(a: argparse.Namespace) -> str:
    import yaml

    from profusion_live.cli.main import _config_from_args

    return yaml.safe_dump(_config_from_args(a).to_dict(), sort_keys=False)


def cmd_record(a: argparse.Namespace) -> int:
    from profusion_live.capture.backends import open_source
    from profusion_live.capture.mcap_io import check_new_recording
    from profusion_live.capture.recorder import record

    out = Path(a.out)
    check_new_recording(out, force=a.force)  # before the camera opens
    src = open_source(a.camera, fps=a.fps, loop=a.loop, realtime=not a.fast, openni2_redist=a.openni2_redist,
                      align=a.align, imu=a.imu, calibration=getattr(a, "calibration", None))

    def progress(s: Any) -> None:
        print(f"recording: {s.captured} frames captured, {s.written} written, {s.dropped} dropped", flush=True)

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        src.open()
        m = src.metadata
        print(f"camera: {m.backend} {m.model} {m.serial} ({m.intrinsics.width}x{m.intrinsics.height}"
              f" @ {m.fps:.0f} fps); writing {out}.partial", flush=True)
        stats = record(src, out, duration=a.duration, max_frames=a.max_frames, progress=progress,
                       queue_size=a.queue, color=a.color, jpeg_quality=a.jpeg_quality,
                       chunk_size=int(a.chunk_mib * 2**20), compression=a.compression, config_yaml=_config_yaml(a),
                       depth_format=a.depth_format, force=a.force)
    finally:
        signal.signal(signal.SIGTERM, old)
    print(f"wrote {out}: {stats.written} frames in {stats.seconds:.1f} s ({stats.dropped} dropped), "
          f"{stats.bytes / 2**20:.1f} MiB")
    return 0


def _volume_from_source_layout(a: argparse.Namespace, ds: Any) -> None:
    """Use the volume preset of the recorded dataset's layout (e.g. TUM: 1 cm) unless the user set one."""
    from profusion_live.config import LAYOUT_SCALE, SCALE_PRESETS

    if a.voxel_size is not None or a.dims is not None:
        return
    dev = ds.device_metadata
    layout = (ds.metadata.get("source_dataset", {}).get("layout") or (dev.extra.get("layout") if dev else None))
    if layout in LAYOUT_SCALE:
        voxel, dims = SCALE_PRESETS[LAYOUT_SCALE[layout]]
        a.voxel_size, a.dims = voxel, list(dims)
        log.info("volume preset of the recorded %s data: %.0f cm voxels", layout, voxel * 100)


def cmd_replay(a: argparse.Namespace) -> int:
    if getattr(a, "live", False):
        from profusion_live.cli.live_cmds import cmd_live_replay

        return cmd_live_replay(a)
    from profusion_live.capture.replay import McapDataset
    from profusion_live.capture.rosbag import RosbagDataset, is_rosbag
    from profusion_live.cli.main import _config_from_args, _summary, check_tracked
    from profusion_live.outputs import OutputSet
    from profusion_live.pipeline.reconstruct import reconstruct_dataset

    cfg = _config_from_args(a)
    d = cfg.data
    sel = dict(stride=d.stride, drop=d.drop, seed=d.seed, max_frames=d.max_frames, depth_scale=d.depth_scale,
               intrinsics=d.intrinsics)
    ds: Any
    if is_rosbag(a.recording):  # a ROS 2 bag (OrbbecSDK_ROS2, realsense-ros, `convert --to ros2`)
        ds = RosbagDataset(a.recording, topics=getattr(a, "topics", None), **sel)
        extra = {"recording": {"path": str(a.recording), "format": "rosbag2", "frames_in_file": ds.frames_total,
                               "topics": {"depth": ds.depth_topic, "color": ds.color_topic, "info": ds.info_topic}}}
    else:
        if Path(a.recording).is_dir():
            raise RecordingError(f"{a.recording} is a folder: `profusion replay` takes a recording (MCAP or ROS 2 "
                                 f"bag); reconstruct a dataset folder with `profusion reconstruct {a.recording}` (or "
                                 f"replay it through the live pipeline with `profusion live-replay {a.recording}`)")
        ds = McapDataset(a.recording, **sel, intrinsics_scale=d.intrinsics_scale)
        _volume_from_source_layout(a, ds)
        extra = {"recording": {"path": str(a.recording), "frames_in_file": ds.frames_total,
                               "complete": ds.walk.complete, "lost_bytes": ds.walk.lost_bytes,
                               "bad_chunks": len(ds.walk.bad_chunks)}}
        if not ds.walk.complete or ds.walk.bad_chunks:
            print(f"warning: {a.recording}: {ds.walk.describe()}; replaying {ds.frames_total} complete frames",
                  file=sys.stderr)
    cfg = _config_from_args(a)
    out = Path(a.out) if a.out else Path("out") / ds.name
    with OutputSet(out) as outs:
        rep = reconstruct_dataset(ds, outs, cfg, progress=not a.quiet, save_volume=a.save_volume,
                                  mesh=not a.no_mesh, extra=extra)
    print(_summary(rep, out))
    check_tracked(rep, out)
    return 130 if rep.get("interrupted") or rep.get("interrupted_while_writing") else 0


def cmd_recover(a: argparse.Namespace) -> int:
    from profusion_live.capture.mcap_io import recover

    r = recover(a.file, a.out, force=a.force)
    if r["output"] is None:
        raise RecordingError(f"{a.file}: nothing could be salvaged ({r['note']})")
    print(f"recovered {r['frames']} frames ({r['messages']} messages, {r['chunks']} chunks) into {r['output']}; "
          f"{r['note']}")
    return 0


def cmd_convert(a: argparse.Namespace) -> int:
    from profusion_live.capture.convert import convert_dataset

    kw = {k: v for k, v in dict(stride=a.stride, drop=a.drop, seed=a.seed, max_frames=a.max_frames,
                                depth_scale=a.depth_scale, intrinsics=a.intrinsics,
                                intrinsics_scale=a.intrinsics_scale).items() if v is not None}
    if getattr(a, "to", "mcap") == "ros2":
        from profusion_live.capture.rosbag import convert_to_ros2

        r = convert_to_ros2(a.dataset, a.out, depth_format=a.depth_format, progress=not a.quiet, **kw)
        print(f"wrote {r['output']} (rosbag2, MCAP storage): {r['frames']} frames, {r['groundtruth_poses']} "
              f"ground-truth poses, {r['bytes'] / 2**20:.1f} MiB")
        return 0
    r = convert_dataset(a.dataset, a.out, color=a.color, jpeg_quality=a.jpeg_quality,
                        chunk_size=int(a.chunk_mib * 2**20), compression=a.compression, progress=not a.quiet,
                        config_yaml=_config_yaml(a), depth_format=a.depth_format, force=a.force, **kw)
    print(f"wrote {r['output']}: {r['frames']} frames, {r['groundtruth_poses']} ground-truth poses, "
          f"{r['bytes'] / 2**20:.1f} MiB")
    return 0


def register(sub: Any) -> None:
    from profusion_live.cli.main import _add_data_args, _add_engine_args, _add_offline_args

    d = sub.add_parser("devices", help="list attached depth cameras and what each backend sees")
    d.add_argument("--json", action="store_true", help="print JSON")
    d.add_argument("--openni2-redist", help="folder with libOpenNI2.so (default: $OPENNI2_REDIST, system folders)")
    d.add_argument("--no-sdk", action="store_true", help="only scan USB (do not load the Orbbec SDK or OpenNI2)")
    d.set_defaults(func=cmd_devices)

    r = sub.add_parser("record", help="record a camera (or a replay) to MCAP (opens in Foxglove)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Writes OUT.partial, flushed about once a second, renamed to OUT on a clean stop "
                                   "(Ctrl-C or --duration). After a crash: profusion recover OUT.partial")
    r.add_argument("--out", required=True, help="output .mcap file")
    r.add_argument("--camera", default="auto",
                   help="auto | orbbec[:SERIAL] | openni2[:URI] | v4l2[:DEVICE] | replay:PATH (folder or .mcap)")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.add_argument("--max-frames", type=int, help="stop after this many frames")
    r.add_argument("--fps", type=float, help="camera frame rate; for replay: pace at this rate")
    r.add_argument("--loop", action="store_true", help="replay: start again at the end")
    r.add_argument("--fast", action="store_true", help="replay: as fast as possible instead of real time")
    r.add_argument("--align", default="sw", choices=["sw", "hw", "none"], help="orbbec: depth-to-colour alignment")
    r.add_argument("--imu", action="store_true", help="orbbec: also record accelerometer and gyro")
    r.add_argument("--calibration", metavar="PROFILE", help="camera profile used instead of the device's; with "
                   "T_color_depth in it, depth is registered to colour in software before recording")
    r.add_argument("--openni2-redist", help="folder with libOpenNI2.so (default: $OPENNI2_REDIST)")
    r.add_argument("--queue", type=int, default=32, help="writer queue length; a full queue drops frames")
    r.add_argument("--config", help="YAML config stored in the recording's metadata")
    r.add_argument("--force", action="store_true", help="overwrite an existing OUT (and OUT.partial)")
    _add_output_format(r)
    r.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="reconstruct an MCAP recording (same outputs as reconstruct)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("recording", help=".mcap recording (a .partial or truncated file replays what is readable) or a "
                                     "ROS 2 bag folder (rosbag2, MCAP or sqlite3 storage)")
    p.add_argument("--topics", help="ROS 2 bags: depth=/TOPIC,color=/TOPIC,info=/TOPIC (default: OrbbecSDK_ROS2 and "
                                    "realsense-ros names are detected, aligned depth preferred)")
    p.add_argument("--out", help="output folder (default out/<recording name>)")
    p.add_argument("--save-volume", action="store_true")
    p.add_argument("--no-mesh", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true")
    _add_data_args(p)
    _add_engine_args(p)
    _add_offline_args(p)  # --global-pass (ignored with --live)
    p.add_argument("--live", action="store_true",
                   help="run the recording through the threaded live pipeline (the regression test of `scan`)")
    try:
        from profusion_live.cli.live_cmds import add_live_options
    except ImportError:  # live pipeline unavailable: plain replay still works
        pass
    else:
        add_live_options(p)  # adds only the options replay does not already have
    p.set_defaults(func=cmd_replay)

    v = sub.add_parser("recover", help="salvage every complete chunk of a crashed recording into a clean MCAP")
    v.add_argument("file", help="recording without footer, e.g. session.mcap.partial")
    v.add_argument("--out", help="output (default: the name without .partial, or NAME.recovered.mcap)")
    v.add_argument("--force", action="store_true", help="overwrite an existing output recording")
    v.set_defaults(func=cmd_recover)

    c = sub.add_parser("convert", help="convert a dataset folder (with ground truth) to an MCAP recording or rosbag2",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Depth is written as ROS REP 118: 16UC1 millimetres by default, so data with finer "
                                   "units (TUM: 0.2 mm) is quantised to 1 mm; --depth-format float keeps it exactly "
                                   "(32FC1 metres).")
    c.add_argument("dataset", help="dataset folder (layout auto-detected)")
    c.add_argument("--out", required=True, help="output .mcap (--to mcap) or bag folder (--to ros2)")
    c.add_argument("--to", default="mcap", choices=["mcap", "ros2"],
                   help="mcap: Foxglove-protobuf recording; ros2: rosbag2 (MCAP storage, CDR) with sensor_msgs "
                        "images, camera_info, tf and ground truth as tf (needs `pip install rosbags`)")
    c.add_argument("-q", "--quiet", action="store_true")
    c.add_argument("--force", action="store_true", help="overwrite an existing OUT")
    c.add_argument("--config", help=argparse.SUPPRESS)
    _add_data_args(c)
    _add_output_format(c)
    c.set_defaults(func=cmd_convert)
