"""``profusion regress`` (a suite of recordings as regression tests) and ``profusion batch`` (reconstruct many)."""
from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _overrides(a: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The config sections the command line changes (``--config FILE`` and the engine flags), as overrides
    applied over every recording's own configuration."""
    from profusion_live.cli.main import _config_from_args
    from profusion_live.config import load_config

    full = _config_from_args(a).to_dict()
    default = load_config(None).to_dict()
    out: dict[str, dict[str, Any]] = {}
    for sec, vals in full.items():
        changed = {k: v for k, v in vals.items() if v != default[sec][k]}
        if changed:
            out[sec] = changed
    return out


def _options(a: argparse.Namespace) -> Any:
    from profusion_live.regress import RunOptions

    jobs = a.jobs if a.jobs is not None else (None if a.ray else 1)  # a local Ray takes every core by default
    return RunOptions(jobs=jobs, ray=a.ray, ship_data=a.ship_data, threads=a.threads, timeout=a.timeout,
                      live=getattr(a, "live", False), overrides=_overrides(a),
                      map_points=getattr(a, "map_points", 10000))


def _progress(total: int) -> Any:
    done = [0]

    def on_done(res: dict[str, Any]) -> None:
        done[0] += 1
        if res.get("status") == "ok":
            rep = res["report"]
            msg = f"{rep.get('frames')} frames, {rep.get('tracked')} tracked, {rep.get('fps', 0):.1f} FPS"
        else:
            msg = f"ERROR {res.get('error')}"
        print(f"[{done[0]}/{total}] {res['name']}: {msg} ({res.get('wall_s', 0):.1f} s)", flush=True)

    return on_done


def cmd_regress(a: argparse.Namespace) -> int:
    from profusion_live.regress import load_suite, run_suite
    from profusion_live.regress.report import failure_lines

    suite = load_suite(a.suite).select(a.only)
    out = Path(a.out) if a.out else Path("out") / "regress" / suite.name
    run = run_suite(suite, out, baseline=a.baseline, options=_options(a), update_baseline=a.update_baseline,
                    on_done=None if getattr(a, "quiet", False) else _progress(len(suite.recordings)))
    width = max(len(o["name"]) for o in run.outcomes)
    for o in run.outcomes:
        line = f"{o['name']:<{width}}  {o['status'].upper():<5}"
        if o["status"] == "error":
            line += f"  {o.get('error')}"
        elif o["status"] == "fail":
            line += "  " + "; ".join(failure_lines(o))
        print(line)
    c = {s: sum(1 for o in run.outcomes if o["status"] == s) for s in ("pass", "fail", "error", "new")}
    print(f"{len(run.outcomes)} recordings: {c['pass']} passed, {c['fail']} regressed, {c['error']} errored"
          + (f", {c['new']} new (no baseline yet)" if c["new"] else "") + f" in {run.wall_s:.1f} s ({run.mode})")
    print(f"reports: {out}/report.html {out}/summary.md {out}/junit.xml {out}/results.json")
    if a.junit:
        Path(a.junit).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "junit.xml", a.junit)
    if a.update_baseline:
        print(f"baseline {a.baseline} updated (the previous one is kept as "
              f"{Path(a.baseline).with_name(Path(a.baseline).stem + '.prev.json').name} where there was one)")
        return 0
    return run.exit_code


def cmd_batch(a: argparse.Namespace) -> int:
    from profusion_live.errors import ConfigError
    from profusion_live.regress import load_suite
    from profusion_live.regress.core import make_tasks
    from profusion_live.regress.runner import execute
    from profusion_live.util import atomic_write

    suite = load_suite(a.suite).select(a.only)
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    opts = _options(a)
    opts.return_files = ("trajectory.txt", "report.json", "config.yaml", "mesh.ply")
    tasks, _ = make_tasks(suite, out, opts)
    tasks = [t.__class__(**{**t.__dict__, "out_dir": str(out / t.name), "map_points": 1}) for t in tasks]
    results = execute(tasks, jobs=opts.jobs, ray_address=opts.ray, ship_data=opts.ship_data, timeout=opts.timeout,
                      on_done=None if getattr(a, "quiet", False) else _progress(len(tasks)))
    bad = 0
    for t in tasks:
        r = results.get(t.name, {"status": "error", "error": "no result"})
        for n, b in (r.get("files") or {}).items():
            atomic_write(Path(t.out_dir) / n, b)
        if r.get("status") != "ok":
            bad += 1
            print(f"{t.name}: ERROR {r.get('error')}")
        else:
            rep = r["report"]
            ate = rep.get("ate", {}).get("rmse_cm")
            print(f"{t.name}: {rep.get('frames')} frames, {rep.get('tracked')} tracked"
                  + (f", ATE {ate:.2f} cm" if ate is not None else "") + f" -> {t.out_dir}")
    print(f"{len(tasks) - bad} of {len(tasks)} recordings reconstructed into {out}/")
    return 1 if bad else 0


def _add_runner_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("where it runs")
    g.add_argument("--jobs", "-j", type=int,
                   help="local worker processes, each with its share of the cores for OpenMP (0: in this process; "
                        "default 1); with --ray and no ADDRESS: the CPUs of the local Ray (default: all)")
    g.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="run on Ray: without ADDRESS a local Ray started here; 'auto' or ray://HOST:PORT for a "
                        "cluster (needs pip install 'profusion-live[ray]'; recordings must be at the same path on "
                        "every node unless --ship-data)")
    g.add_argument("--ship-data", action="store_true",
                   help="with --ray: send each recording through the object store instead of reading a shared path")
    g.add_argument("--threads", type=int, help="OpenMP threads per worker (default: cores / jobs; 1 per Ray task)")
    g.add_argument("--timeout", type=float, help="seconds a recording may take before its worker is killed (errored)")
    g.add_argument("--only", nargs="+", metavar="NAME", help="run only these recordings of the suite")


def register(sub: Any) -> None:
    from profusion_live.cli.main import _add_engine_args

    r = sub.add_parser("regress", help="replay a suite of recordings as regression tests against a baseline",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Replay every recording of SUITE (a folder of recordings or a YAML manifest), "
                                   "measure trajectory error / drift, tracking, speed and map quality, judge each "
                                   "against the baseline with per-metric tolerances, and write JUnit XML, Markdown "
                                   "and HTML reports. Exit code 1 when any recording regressed or errored.")
    r.add_argument("suite", help="folder of recordings (*.mcap, dataset folders) or YAML manifest")
    r.add_argument("--baseline", required=True, help="baseline JSON (written by --update-baseline)")
    r.add_argument("--update-baseline", action="store_true",
                   help="accept this run: write it as the new baseline (atomically; the old one kept as "
                        "NAME.prev.json)")
    r.add_argument("--out", help="report folder (default out/regress/<suite name>)")
    r.add_argument("--junit", metavar="FILE", help="also copy the JUnit XML here (for CI)")
    r.add_argument("--live", action="store_true", help="replay through the threaded live pipeline (replay --live)")
    r.add_argument("--map-points", type=int, default=10000, help="points sampled from each mesh for map quality")
    _add_runner_args(r)
    _add_engine_args(r)
    r.set_defaults(func=cmd_regress)

    b = sub.add_parser("batch", help="reconstruct every recording of a suite (locally in parallel or on Ray)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Same runner as `profusion regress`, without verdicts: OUT/NAME/ gets each "
                                   "recording's trajectory.txt, mesh.ply, config.yaml and report.json.")
    b.add_argument("suite", help="folder of recordings or YAML manifest")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--live", action="store_true", help="through the threaded live pipeline")
    _add_runner_args(b)
    _add_engine_args(b)
    b.set_defaults(func=cmd_batch)


if __name__ == "__main__":  # pragma: no cover
    from profusion_live.cli.main import main

    sys.exit(main(["regress", *sys.argv[1:]]))
