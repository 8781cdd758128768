"""A regression run: tasks from a suite, the runner, verdicts against the baseline, reports, baseline update."""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.regress.baseline import Baseline, machine_info, same_machine, software_info, trajectory_from_rows
from profusion_live.regress.metrics import (
    DRIFT_METRICS,
    GT_METRICS,
    MAP_METRICS,
    METRICS,
    decode_points,
    drift,
    judge,
    map_quality,
    metrics_from_report,
    tolerance_for,
)
from profusion_live.regress.runner import Task, config_for, config_hash, cpu_share, execute
from profusion_live.regress.suite import RecordingSpec, Suite
from profusion_live.util import atomic_write

log = logging.getLogger(__name__)

__all__ = ["RunOptions", "SuiteRun", "evaluate", "make_tasks", "outcome_counts", "run_suite"]


@dataclass
class RunOptions:
    jobs: int | None = 1
    """0: in this process; N >= 1: N local worker processes (each with cores / N OpenMP threads). With
    ``ray="local"``: the CPUs of the Ray started here (None: all cores)."""
    ray: str | None = None
    """None: local; "local": a Ray started here; an address: that cluster."""
    ship_data: bool = False
    threads: int | None = None
    """OpenMP threads per worker (default: the cores divided by ``jobs``; 1 on Ray)."""
    timeout: float | None = None
    live: bool = False
    """Replay every recording through the live pipeline (as ``replay --live``)."""
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    map_points: int = 10000
    mesh: bool = True
    return_files: tuple[str, ...] = ("trajectory.txt", "report.json", "config.yaml")


@dataclass
class SuiteRun:
    suite: Suite
    outcomes: list[dict[str, Any]]
    results: dict[str, dict[str, Any]]
    baseline: Baseline
    out_dir: Path
    wall_s: float
    mode: str
    software: dict[str, Any]
    machine: dict[str, Any]

    @property
    def exit_code(self) -> int:
        return 1 if any(o["status"] in ("fail", "error") for o in self.outcomes) else 0


def outcome_counts(outcomes: list[dict[str, Any]]) -> dict[str, int]:
    c = {"pass": 0, "fail": 0, "error": 0, "new": 0}
    for o in outcomes:
        c[o["status"]] = c.get(o["status"], 0) + 1
    return c


def _read_gt(spec: RecordingSpec) -> Any:
    if spec.groundtruth is None or spec.groundtruth is False:
        return spec.groundtruth
    from profusion_live.eval.trajectory import read_tum

    return read_tum(Path(spec.groundtruth))


def make_tasks(suite: Suite, out_dir: Path, opts: RunOptions) -> tuple[list[Task], dict[str, str]]:
    """One task per recording (configs resolved and validated here, before any worker starts); and the config
    hash of each."""
    jobs = opts.jobs or 0
    threads = opts.threads or (1 if opts.ray else cpu_share(jobs if jobs > 0 else 1))
    tasks, hashes = [], {}
    for spec in suite.recordings:
        cfg = config_for(spec, opts.overrides)
        d = cfg.to_dict()
        hashes[spec.name] = config_hash(d)
        intr_yaml = None
        if opts.ship_data and cfg.data.intrinsics and Path(cfg.data.intrinsics).is_file():
            intr_yaml = Path(cfg.data.intrinsics).read_text()
        tasks.append(Task(name=spec.name, path=str(spec.path), kind=spec.kind, config=d,
                          out_dir=str(out_dir / "runs" / spec.name), live=opts.live or spec.live,
                          groundtruth=_read_gt(spec), map_points=opts.map_points, threads=threads, mesh=opts.mesh,
                          return_files=opts.return_files if opts.ship_data else (), intrinsics_yaml=intr_yaml))
    return tasks, hashes


def evaluate(spec: RecordingSpec, res: dict[str, Any], base: dict[str, Any] | None, cfg_hash: str,
             same_mach: bool) -> dict[str, Any]:
    """Metrics and checks of one recording against its baseline entry (or None)."""
    o: dict[str, Any] = {"name": spec.name, "path": str(spec.path), "kind": spec.kind, "config_hash": cfg_hash,
                         "live": bool(res.get("live", False)), "notes": [], "checks": [], "metrics": {},
                         "wall_s": res.get("wall_s", 0.0), "has_groundtruth": False}
    if res.get("status") != "ok":
        o.update(status="error", error=res.get("error", "unknown error"), traceback=res.get("traceback", ""))
        return o
    rep = res["report"]
    m = metrics_from_report(rep)
    if spec.groundtruth is False:
        for k in GT_METRICS:
            m.pop(k, None)
    has_gt = "ate_cm" in m
    o["has_groundtruth"] = has_gt
    base_metrics = (base or {}).get("metrics", {})
    extra: dict[str, Any] = {}
    if base is not None and base.get("trajectory"):
        bt, bp = trajectory_from_rows(base["trajectory"])
        try:
            dr = drift(res["timestamps"], res["poses"], bt, bp)
            m["drift_cm"], m["drift_rot_deg"] = dr["drift_cm"], dr["drift_rot_deg"]
            extra["alignment_to_baseline"] = dr["alignment"]
        except Exception as e:  # noqa: BLE001 - e.g. too few poses: a drift check with no value fails
            o["notes"].append(f"drift not computed: {e}")
    if base is not None and base.get("map") and res.get("map") is not None:
        q = map_quality(res["map"], decode_points(base["map"]))
        extra["map_distances"] = q.pop("_dist_now", None)
        m.update(q)
    o["metrics"] = m
    o["_extra"] = extra
    if base is not None and base.get("config_hash") != cfg_hash:
        o["notes"].append("configuration changed since the baseline")
    if base is not None and base.get("frames") not in (None, rep.get("frames")):
        o["notes"].append(f"frames {rep.get('frames')} vs {base.get('frames')} in the baseline")
    checks = []
    for name in METRICS:
        tol = tolerance_for(name, spec.tolerances)
        b: float | None = base_metrics.get(name)
        note = ""
        if name in DRIFT_METRICS:
            b = 0.0 if base is not None and base.get("trajectory") else None
            if has_gt and not spec.tolerances.get(name):
                tol = {**tol, "judge": False}
                note = "ground truth judged instead"
        elif name in MAP_METRICS:
            b = (0.0 if name == "accuracy_mean_cm" else 1.0) if base is not None and base.get("map") else None
        elif name == "fps" and base is not None and not same_mach:
            tol = {**tol, "judge": False}
            note = "baseline measured on another machine"
        if name not in m and b is None:
            continue
        checks.append(judge(name, m.get(name), b, tol, note).as_dict())
    o["checks"] = checks
    if any(c["status"] == "fail" for c in checks):
        o["status"] = "fail"
    elif base is None and not any(c["status"] == "pass" for c in checks):
        o["status"] = "new"
        o["notes"].append("no baseline for this recording yet (--update-baseline records one)")
    else:
        o["status"] = "pass"
    return o


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _write_shipped(res: dict[str, Any], out: Path) -> None:
    files = res.pop("files", None) or {}
    if files:
        for n, b in files.items():
            atomic_write(out / n, b)


def run_suite(suite: Suite, out_dir: str | Path, *, baseline: str | Path | None = None,
              options: RunOptions | None = None, update_baseline: bool = False, reports: bool = True,
              on_start: Callable[[str, int], None] | None = None,
              on_done: Callable[[dict[str, Any]], None] | None = None) -> SuiteRun:
    """Replay ``suite``, judge every recording against ``baseline`` and write the reports into ``out_dir``
    (``results.json``, ``junit.xml``, ``summary.md``, ``report.html``; per recording ``runs/NAME/``)."""
    opts = options or RunOptions()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = Baseline.load_or_empty(baseline)
    tasks, hashes = make_tasks(suite, out, opts)
    mode = (f"ray ({opts.ray}{', data shipped' if opts.ship_data else ''})" if opts.ray
            else ("in-process" if (opts.jobs or 0) <= 0 else f"{opts.jobs} local worker(s)"))
    log.info("suite %s: %d recording(s), %s%s", suite.name, len(tasks), mode,
             f", {tasks[0].threads} OpenMP thread(s) each" if tasks and ((opts.jobs or 0) > 0 or opts.ray) else "")
    t0 = time.perf_counter()
    results = execute(tasks, jobs=opts.jobs, ray_address=opts.ray, ship_data=opts.ship_data, timeout=opts.timeout,
                      on_start=on_start, on_done=on_done)
    wall = time.perf_counter() - t0
    mach = machine_info()
    same = same_machine(base.doc.get("machine"), mach)
    outcomes = []
    for spec, task in zip(suite.recordings, tasks):
        res = results.get(spec.name) or {"status": "error", "error": "no result (runner lost the task)"}
        res["live"] = task.live
        if res.get("status") == "ok":
            _write_shipped(res, Path(task.out_dir))
        entry = base.entry(spec.name)
        o = evaluate(spec, res, entry, hashes[spec.name], same_machine(entry.get("machine"), mach) if entry else same)
        o["out_dir"] = task.out_dir
        outcomes.append(o)
    run = SuiteRun(suite, outcomes, results, base, out, wall, mode, software_info(), mach)
    if reports:
        write_reports(run, baseline)
    if update_baseline:
        if baseline is None:
            from profusion_live.errors import ConfigError

            raise ConfigError("--update-baseline needs --baseline FILE")
        names = base.update(suite.name, outcomes, results)
        prev = base.save(baseline)
        kept = [o["name"] for o in outcomes if o["name"] not in names]
        log.info("baseline %s updated for %d recording(s)%s%s", baseline, len(names),
                 f"; previous kept as {prev}" if prev else "",
                 f"; errored, old entry kept: {', '.join(kept)}" if kept else "")
    return run


def write_reports(run: SuiteRun, baseline: str | Path | None) -> dict[str, Path]:
    from profusion_live.regress import report

    out = run.out_dir
    doc = {"suite": run.suite.name, "source": str(run.suite.source), "baseline": str(baseline) if baseline else None,
           "mode": run.mode, "wall_s": round(run.wall_s, 3), "software": run.software, "machine": run.machine,
           "counts": outcome_counts(run.outcomes), "outcomes": _jsonable(run.outcomes)}
    paths = {"results": out / "results.json", "junit": out / "junit.xml", "markdown": out / "summary.md",
             "html": out / "report.html"}
    atomic_write(paths["results"], json.dumps(doc, indent=1) + "\n")
    atomic_write(paths["junit"], report.junit_xml(run))
    atomic_write(paths["markdown"], report.markdown(run))
    atomic_write(paths["html"], report.html(run))
    return paths
