"""Replay the recordings of a suite: one task per recording, in this process, in local worker processes
(``jobs``) or on a Ray cluster.

A task replays its recording through the code path of ``profusion replay`` / ``reconstruct``
(:func:`profusion_live.pipeline.reconstruct.reconstruct_dataset`, with the volume preset of the recorded
layout as ``replay`` picks it) or, with ``live``, of ``profusion replay --live`` (:func:`run_live` in replay
mode: every frame, in order). It writes the usual outputs (trajectory, mesh, config, report) and returns
what the verdict needs: the report, the trajectory and points sampled from the mesh. The computation is
deterministic and does not depend on the thread count, so the results are the same whichever way it runs
(only the timings differ).

Each worker gets its share of the cores for OpenMP (``OMP_NUM_THREADS`` set before torch is imported).
A worker that dies (killed, out of memory, segfault) or runs past the timeout marks its recording as
errored; the others go on. An exception inside a task is returned as an errored result, with its traceback.
"""
from __future__ import annotations

import io
import logging
import os
import signal
import tarfile
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from profusion_live.errors import ConfigError, ProfusionError

log = logging.getLogger(__name__)

__all__ = ["Task", "config_for", "config_from_dict", "config_hash", "cpu_share", "execute", "run_task"]

SECTIONS = ("volume", "tracking", "data")


@dataclass(frozen=True)
class Task:
    """Everything a worker needs to replay one recording (picklable; no open files)."""

    name: str
    path: str
    kind: str
    config: dict[str, Any]
    """The resolved configuration (``Config.to_dict()``)."""
    out_dir: str
    live: bool = False
    groundtruth: Any = None
    """None: the recording's own; False: none; (timestamps, poses): these."""
    map_points: int = 10000
    threads: int = 1
    mesh: bool = True
    return_files: tuple[str, ...] = ()
    """Output files whose bytes come back in the result (``--ship-data``: the worker's disk is not ours)."""
    intrinsics_yaml: str | None = None
    """With shipped data: the text of an intrinsics profile file (written beside the shipped data)."""
    extra: dict[str, Any] = field(default_factory=dict)


def cpu_share(jobs: int) -> int:
    """Threads per worker so that ``jobs`` workers share this machine's cores."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, n // max(1, jobs))


# ------------------------------------------------------------------------------------------- configuration

def _tuples(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    return v


def config_from_dict(d: dict[str, Any], base: Any = None) -> Any:
    """A Config from section dicts (``Config.to_dict()`` form, or partial overrides) over ``base`` (default:
    the packaged defaults)."""
    from profusion_live.config import load_config

    cfg = base if base is not None else load_config(None)
    for sec, vals in (d or {}).items():
        if sec not in SECTIONS:
            raise ConfigError(f"unknown config section {sec!r} (known: {', '.join(SECTIONS)})")
        if not isinstance(vals, dict):
            raise ConfigError(f"config section {sec!r} must be a mapping, got {vals!r}")
        cfg = cfg.with_overrides(**{sec: {k: _tuples(v) for k, v in vals.items()}})
    return cfg


def config_for(spec: Any, overrides: dict[str, dict[str, Any]] | None = None) -> Any:
    """The resolved Config of a suite recording: defaults, its config file, its config sections, its data
    options, then ``overrides`` (command-line flags; None values ignored)."""
    from profusion_live.config import load_config

    cfg = load_config(spec.config_file)
    cfg = config_from_dict(spec.config, cfg)
    cfg = cfg.with_overrides(data=dict(spec.data))
    for sec, vals in (overrides or {}).items():
        cfg = cfg.with_overrides(**{sec: {k: _tuples(v) for k, v in vals.items()}})
    if config_from_dict(cfg.to_dict()) != cfg:  # what travels to the workers must rebuild the same config
        raise ConfigError(f"{spec.name}: the configuration does not survive a round trip through its dict form")
    return cfg


def config_hash(cfg_dict: dict[str, Any]) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(cfg_dict, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------ one task

class _GroundTruthOverride:
    """A dataset whose ground truth is replaced (a manifest's ``groundtruth:``); everything else delegated."""

    def __init__(self, ds: Any, gt: Any) -> None:
        self._ds = ds
        self._gt = gt

    def groundtruth(self) -> Any:
        return self._gt

    def __len__(self) -> int:
        return len(self._ds)

    def __getattr__(self, k: str) -> Any:
        return getattr(self._ds, k)


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and colours of a PLY as :func:`profusion_live.fusion.mesh.write_ply` writes it."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    head = data[:end].decode("ascii", "replace").splitlines()
    nv = nf = 0
    for line in head:
        p = line.split()
        if p[:2] == ["element", "vertex"]:
            nv = int(p[2])
        elif p[:2] == ["element", "face"]:
            nf = int(p[2])
    if "binary_little_endian" not in head[1] or "property uchar red" not in head:
        raise ProfusionError(f"{path}: not a PLY written by profusion_live")
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
    off = end + len(b"end_header\n")
    v = np.frombuffer(data, vdt, nv, off)
    f = np.frombuffer(data, fdt, nf, off + nv * vdt.itemsize)
    return v["p"].astype(np.float64), f["i"].astype(np.int64), v["c"].copy()


def _replay(task: Task, out: Path) -> dict[str, Any]:
    """The replay itself, through the same functions as ``profusion replay`` / ``reconstruct`` / ``--live``."""
    from profusion_live.pipeline.reconstruct import reconstruct_dataset

    cfg = config_from_dict(task.config)
    d = cfg.data
    kw = dict(stride=d.stride, drop=d.drop, seed=d.seed, max_frames=d.max_frames, depth_scale=d.depth_scale,
              intrinsics=d.intrinsics)
    gt = task.groundtruth
    if task.live:
        from profusion_live.capture.replay import DatasetSource
        from profusion_live.cli.live_cmds import _source_layout
        from profusion_live.pipeline.live import LiveOptions, run_live

        src = DatasetSource(task.path, **kw, intrinsics_scale=d.intrinsics_scale)
        src.open()
        opts = LiveOptions(mode="replay")
        return run_live(src, out, cfg, options=opts, layout=_source_layout(src.ds), progress=False, mesh=task.mesh,
                        groundtruth=gt if gt is not None and gt is not False else None)
    if task.kind == "mcap":
        from profusion_live.capture.replay import McapDataset
        from profusion_live.cli.capture_cmds import _volume_from_source_layout

        ds: Any = McapDataset(task.path, **kw, intrinsics_scale=d.intrinsics_scale)
        ns = SimpleNamespace(voxel_size=cfg.volume.voxel_size, dims=cfg.volume.dims)
        # the volume preset `profusion replay` picks for the recorded layout
        _volume_from_source_layout(ns, ds)  # type: ignore[arg-type]
        cfg = cfg.with_overrides(volume=dict(voxel_size=ns.voxel_size, dims=tuple(ns.dims) if ns.dims else None))
        extra = {"recording": {"path": task.path, "frames_in_file": ds.frames_total, "complete": ds.walk.complete}}
    elif task.kind == "rosbag":  # as `profusion replay BAG`
        from profusion_live.capture.rosbag import RosbagDataset

        ds = RosbagDataset(task.path, **kw)
        extra = {"recording": {"path": task.path, "format": "rosbag2", "frames_in_file": ds.frames_total}}
    else:
        from profusion_live.datasets import open_dataset

        ds = open_dataset(task.path, **kw, intrinsics_scale=d.intrinsics_scale)
        extra = None
    if gt is not None and gt is not False:
        ds = _GroundTruthOverride(ds, gt)
    return reconstruct_dataset(ds, out, cfg, progress=False, mesh=task.mesh, extra=extra)


def _unpack(blob: bytes, task: Task, where: Path) -> Task:
    """Shipped data: an MCAP file's bytes or a folder as an uncompressed tar."""
    if task.kind == "mcap":
        p = where / Path(task.path).name
        p.write_bytes(blob)
    else:
        with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tf:
            tf.extractall(where, filter="data")
        p = where / Path(task.path).name
    cfg = task.config
    if task.intrinsics_yaml is not None:
        prof = where / "intrinsics.yaml"
        prof.write_text(task.intrinsics_yaml)
        cfg = {**cfg, "data": {**cfg.get("data", {}), "intrinsics": str(prof)}}
    return replace(task, path=str(p), config=cfg)


def pack(task: Task) -> bytes:
    """The bytes ``--ship-data`` sends: an MCAP file as it is, a folder as an uncompressed tar."""
    p = Path(task.path)
    if task.kind == "mcap":
        return p.read_bytes()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        tf.add(p, arcname=p.name)
    return buf.getvalue()


def run_task(task: Task, blob: bytes | None = None) -> dict[str, Any]:
    """Replay one recording; never raises (an exception becomes ``status: "error"`` with its traceback)."""
    from profusion_live.eval.trajectory import read_tum
    from profusion_live.regress.metrics import sample_map

    t0 = time.perf_counter()
    res: dict[str, Any] = {"name": task.name, "status": "error", "pid": os.getpid(), "threads": task.threads,
                           "host": os.uname().nodename}
    tmp: tempfile.TemporaryDirectory[str] | None = None
    try:
        if blob is not None:
            tmp = tempfile.TemporaryDirectory(prefix=f"profusion-regress-{task.name}-")
            task = _unpack(blob, task, Path(tmp.name))
            out = Path(tmp.name) / "out"
        else:
            out = Path(task.out_dir)
        rep = _replay(task, out)
        t, P = read_tum(out / "trajectory.txt")
        res.update(status="ok", report=rep, timestamps=t, poses=P)
        gt = task.groundtruth
        if gt is None and rep.get("ate") is not None:  # the recording's own ground truth, for the plots
            res["groundtruth"] = _own_groundtruth(task)
        elif gt is not None and gt is not False:
            res["groundtruth"] = gt
        mesh_path = out / "mesh.ply"
        if mesh_path.is_file():
            V, F, C = _read_ply(mesh_path)
            res["map"] = sample_map(V, F, C, n_points=task.map_points)
        res["files"] = {n: (out / n).read_bytes() for n in task.return_files if (out / n).is_file()}
    except BaseException as e:
        if isinstance(e, KeyboardInterrupt):
            raise
        res.update(status="error", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    finally:
        if tmp is not None:
            tmp.cleanup()
    res["wall_s"] = round(time.perf_counter() - t0, 3)
    return res


def _own_groundtruth(task: Task) -> Any:
    try:
        if task.kind in ("mcap", "rosbag"):
            from profusion_live.capture.replay import open_recording

            return open_recording(task.path).groundtruth()
        from profusion_live.datasets import open_dataset

        return open_dataset(task.path).groundtruth()
    except Exception:  # noqa: BLE001 - only for the plots
        return None


def errored(task: Task, why: str) -> dict[str, Any]:
    return {"name": task.name, "status": "error", "error": why, "traceback": "", "threads": task.threads,
            "wall_s": 0.0}


# ------------------------------------------------------------------------------------ local worker processes

def _set_threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)
    try:
        import torch

        torch.set_num_threads(n)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _worker_main(conn: Any, threads: int) -> None:
    """A local worker: set its thread share before anything imports torch, then run tasks until told to stop."""
    _set_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        conn.send(run_task(msg))


class _Worker:
    def __init__(self, ctx: Any, threads: int) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, threads), daemon=True,
                                name="profusion-regress-worker")
        self.proc.start()
        child.close()
        self.task: Task | None = None
        self.started = 0.0

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "worker process did not exit"
    if code < 0:
        try:
            return f"worker process killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"worker process killed by signal {-code}"
    return f"worker process exited with code {code}"


def _run_local(tasks: list[Task], jobs: int, threads: int, timeout: float | None,
               on_start: Callable[[str, int], None] | None,
               on_done: Callable[[dict[str, Any]], None] | None) -> dict[str, dict[str, Any]]:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = deque(tasks)
    results: dict[str, dict[str, Any]] = {}
    idle: list[_Worker] = []
    busy: list[_Worker] = []
    n_workers = min(jobs, len(tasks))

    def finish(w: _Worker, res: dict[str, Any]) -> None:
        results[res["name"]] = res
        if on_done is not None:
            on_done(res)

    try:
        idle = [_Worker(ctx, threads) for _ in range(n_workers)]
        while pending or busy:
            while idle and pending:
                w = idle.pop()
                w.task = pending.popleft()
                w.started = time.monotonic()
                try:
                    w.conn.send(w.task)
                except OSError:  # the idle worker died meanwhile: the task goes to a fresh one
                    pending.appendleft(w.task)
                    w.proc.join(1.0)
                    idle.append(_Worker(ctx, threads))
                    continue
                busy.append(w)
                log.info("%s: started on worker pid %d (%d thread(s))", w.task.name, w.proc.pid, threads)
                if on_start is not None:
                    on_start(w.task.name, int(w.proc.pid))
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=0.5)
            for w in list(busy):
                assert w.task is not None
                res = None
                if w.conn.poll():
                    try:
                        res = w.conn.recv()
                    except (EOFError, OSError):
                        res = None
                if res is not None:
                    busy.remove(w)
                    finish(w, res)
                    w.task = None
                    idle.append(w)
                    continue
                dead = not w.proc.is_alive()
                late = timeout is not None and time.monotonic() - w.started > timeout
                if dead or late:
                    if late and not dead:
                        w.proc.kill()
                    w.proc.join(5.0)
                    why = (f"timed out after {timeout:g} s (worker killed)" if late and not dead
                           else _exit_reason(w.proc.exitcode))
                    log.error("%s: %s", w.task.name, why)
                    busy.remove(w)
                    finish(w, errored(w.task, why))
                    w.conn.close()
                    if pending:
                        idle.append(_Worker(ctx, threads))
    finally:
        for w in idle + busy:
            if w in busy:
                w.proc.kill()
            w.stop()
    return results


# ---------------------------------------------------------------------------------------------------- Ray

def _ray_task(task: Task, blob: bytes | None) -> dict[str, Any]:
    _set_threads(task.threads)
    return run_task(task, blob)


def _run_ray(tasks: list[Task], address: str, jobs: int | None, threads: int, ship: bool, timeout: float | None,
             on_done: Callable[[dict[str, Any]], None] | None) -> dict[str, dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'profusion-live[ray]' (or pip install ray)") from None
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        if address in ("", "local"):
            kw["num_cpus"] = jobs if jobs else None
        else:
            kw["address"] = address
        try:
            ray.init(**kw)
        except Exception as e:
            raise ConfigError(f"could not start/connect Ray ({address or 'local'}): {type(e).__name__}: {e}") from e
        started = True
    remote = ray.remote(num_cpus=threads, max_retries=0)(_ray_task)
    results: dict[str, dict[str, Any]] = {}
    try:
        refs: dict[Any, Task] = {}
        t_start: dict[Any, float] = {}
        for t in tasks:
            blob = ray.put(pack(t)) if ship else None
            r = remote.remote(t, blob)  # type: ignore[arg-type]
            refs[r] = t
            t_start[r] = time.monotonic()
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            for r in done:
                t = refs.pop(r)
                try:
                    res = ray.get(r)
                except Exception as e:  # noqa: BLE001 - a crashed worker / a lost node marks the recording
                    res = errored(t, f"Ray task failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
                results[t.name] = res
                if on_done is not None:
                    on_done(res)
            if timeout is not None:
                for r in [r for r in refs if time.monotonic() - t_start[r] > timeout]:
                    t = refs.pop(r)
                    ray.cancel(r, force=True)
                    results[t.name] = errored(t, f"timed out after {timeout:g} s (Ray task cancelled)")
                    if on_done is not None:
                        on_done(results[t.name])
    finally:
        if started:
            ray.shutdown()
    return results


# ----------------------------------------------------------------------------------------------- front door

def execute(tasks: list[Task], *, jobs: int | None = 1, ray_address: str | None = None, ship_data: bool = False,
            timeout: float | None = None, on_start: Callable[[str, int], None] | None = None,
            on_done: Callable[[dict[str, Any]], None] | None = None) -> dict[str, dict[str, Any]]:
    """Run ``tasks``; returns ``{name: result}``. ``jobs=0``: in this process, one after the other (no crash
    isolation); ``jobs>=1``: that many local worker processes; ``ray_address``: on Ray ("local" starts one
    here with ``jobs`` CPUs). The tasks' ``threads`` is each worker's OpenMP share."""
    if ship_data and ray_address is None:
        raise ConfigError("--ship-data sends recordings through Ray's object store; it needs --ray")
    if not tasks:
        return {}
    threads = tasks[0].threads
    if ray_address is not None:
        return _run_ray(tasks, ray_address, jobs, threads, ship_data, timeout, on_done)
    jobs = jobs or 0
    if jobs <= 0:
        results = {}
        for t in tasks:
            results[t.name] = run_task(t)
            if on_done is not None:
                on_done(results[t.name])
        return results
    return _run_local(tasks, jobs, threads, timeout, on_start, on_done)
