"""Reports of a regression run: JUnit XML (one test case per recording), a Markdown summary and a
self-contained HTML page (trajectory overlays, metric bars with tolerance bands, map renders; matplotlib
PNGs embedded as base64)."""
from __future__ import annotations

import base64
import html as _html
import io
import logging
import socket
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from profusion_live.regress.metrics import METRICS, Check

log = logging.getLogger(__name__)

__all__ = ["failure_lines", "html", "junit_xml", "markdown"]

KEY_METRICS = ("ate_cm", "drift_cm", "tracked", "failed", "lost", "fps", "completeness_2cm", "accuracy_2cm")


def _check(c: dict[str, Any]) -> Check:
    return Check(**c)


def failure_lines(o: dict[str, Any]) -> list[str]:
    return [_check(c).describe() for c in o.get("checks", []) if c["status"] == "fail"]


# ---------------------------------------------------------------------------------------------------- JUnit

def junit_xml(run: Any) -> str:
    """JUnit XML in the shape pytest's ``--junitxml`` writes (testsuites > testsuite > testcase with failure /
    error / skipped and system-out), readable by Jenkins, GitLab, GitHub and Azure test reporting."""
    counts = {"fail": 0, "error": 0}
    for o in run.outcomes:
        if o["status"] in counts:
            counts[o["status"]] += 1
    total_time = f"{run.wall_s:.3f}"
    root = ET.Element("testsuites", name="profusion regress", tests=str(len(run.outcomes)),
                      failures=str(counts["fail"]), errors=str(counts["error"]), time=total_time)
    ts = ET.SubElement(root, "testsuite", name=run.suite.name, errors=str(counts["error"]),
                       failures=str(counts["fail"]), skipped="0", tests=str(len(run.outcomes)), time=total_time,
                       timestamp=time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime()), hostname=socket.gethostname())
    props = ET.SubElement(ts, "properties")
    sw = run.software
    for k, v in (("profusion_version", sw.get("version")), ("git", sw.get("git")), ("mode", run.mode),
                 ("baseline", run.baseline.path), ("machine", run.machine.get("cpu"))):
        if v is not None:
            ET.SubElement(props, "property", name=k, value=str(v))
    for o in run.outcomes:
        tc = ET.SubElement(ts, "testcase", classname=f"profusion.regress.{run.suite.name}", name=o["name"],
                           time=f"{float(o.get('wall_s') or 0.0):.3f}")
        if o["status"] == "fail":
            lines = failure_lines(o)
            f = ET.SubElement(tc, "failure", message=f"regression: {'; '.join(lines)}", type="regression")
            f.text = "\n".join(lines)
        elif o["status"] == "error":
            e = ET.SubElement(tc, "error", message=o.get("error", "error"), type="error")
            e.text = o.get("traceback") or o.get("error", "")
        out = ET.SubElement(tc, "system-out")
        out.text = "\n".join([_check(c).describe() + f" -> {c['status']}" for c in o.get("checks", [])]
                             + list(o.get("notes", [])))
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# ------------------------------------------------------------------------------------------------- Markdown

def _val(o: dict[str, Any], k: str) -> str:
    v = o.get("metrics", {}).get(k)
    if v is None:
        return "–"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


_ICON = {"pass": "✅ pass", "fail": "❌ REGRESSION", "error": "💥 error", "new": "🆕 new"}


def markdown(run: Any) -> str:
    c = {"pass": 0, "fail": 0, "error": 0, "new": 0}
    for o in run.outcomes:
        c[o["status"]] += 1
    lines = [f"# Regression suite `{run.suite.name}`", "",
             f"{len(run.outcomes)} recordings: **{c['pass']} passed, {c['fail']} regressed, {c['error']} errored**"
             + (f", {c['new']} new" if c["new"] else "")
             + f" — {run.wall_s:.1f} s, {run.mode}; profusion_live {run.software.get('version')}"
             + (f" ({run.software['git']})" if run.software.get("git") else "")
             + f"; baseline `{run.baseline.path}`", ""]
    head = ["recording", "status"] + [k for k in KEY_METRICS]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for o in run.outcomes:
        lines.append("| " + " | ".join([o["name"], _ICON[o["status"]]] + [_val(o, k) for k in KEY_METRICS]) + " |")
    bad = [o for o in run.outcomes if o["status"] in ("fail", "error")]
    if bad:
        lines += ["", "## What changed", ""]
        for o in bad:
            if o["status"] == "error":
                lines.append(f"- **{o['name']}**: errored — {o.get('error')}")
            else:
                for f in failure_lines(o):
                    lines.append(f"- **{o['name']}**: {f}")
    notes = [(o["name"], n) for o in run.outcomes for n in o.get("notes", [])]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}: {t}" for n, t in notes]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------- pictures

def _fig_png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figure(w: float, h: float) -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=90)


def _plane_axes(*arrs: np.ndarray) -> tuple[int, int]:
    pts = np.concatenate([a for a in arrs if a is not None and len(a)], 0) if any(
        a is not None and len(a) for a in arrs) else np.zeros((2, 3))
    ext = pts.max(0) - pts.min(0)
    a0, a1 = sorted(np.argsort(-ext, kind="stable")[:2])
    return int(a0), int(a1)


def trajectory_png(o: dict[str, Any], res: dict[str, Any], base: dict[str, Any] | None) -> str | None:
    """Top-down overlay: the baseline's trajectory, this run's (SE(3)-aligned onto the baseline, or onto the
    ground truth where there is one) and the ground truth."""
    from profusion_live.eval.trajectory import ate
    from profusion_live.regress.baseline import trajectory_from_rows

    if res.get("status") != "ok" or len(res.get("poses", [])) == 0:
        return None
    t, P = res["timestamps"], res["poses"]
    now = P[:, :3, 3]
    gt = res.get("groundtruth")
    bt = bp = None
    if base is not None and base.get("trajectory"):
        bt, bp = trajectory_from_rows(base["trajectory"])
    ref_name = "baseline"
    A_now = np.eye(4)
    A_base = np.eye(4)
    gpos = None
    if gt is not None and o.get("has_groundtruth"):
        gt_t, gt_p = gt
        gpos = np.asarray(gt_p)[:, :3, 3]
        ref_name = "ground truth"
        try:
            A_now = ate(t, P, gt_t, gt_p).alignment
            if bt is not None and bp is not None:
                A_base = ate(bt, bp, gt_t, gt_p).alignment
        except Exception as e:  # noqa: BLE001 - unaligned is still worth a look
            log.debug("trajectory plot of %s: not aligned to the ground truth (%s)", o.get("name"), e)
        # only the part of the ground truth the run covers
        sel = (gt_t >= t.min() - 0.05) & (gt_t <= t.max() + 0.05)
        gpos = gpos[sel] if sel.any() else gpos
    elif o.get("_extra", {}).get("alignment_to_baseline") is not None:
        A_now = o["_extra"]["alignment_to_baseline"]
    now_al = now @ A_now[:3, :3].T + A_now[:3, 3]
    base_al = None if bp is None else bp[:, :3, 3] @ A_base[:3, :3].T + A_base[:3, 3]
    a0, a1 = _plane_axes(gpos if gpos is not None else base_al if base_al is not None else now_al)
    fig = _figure(4.2, 3.8)
    ax = fig.add_subplot(111)
    if gpos is not None:
        ax.plot(gpos[:, a0], gpos[:, a1], "-", color="0.2", lw=2.2, alpha=0.35, label="ground truth")
    if base_al is not None:
        ax.plot(base_al[:, a0], base_al[:, a1], "-", color="tab:blue", lw=1.6, label="baseline")
    col = "tab:red" if o["status"] in ("fail", "error") else "tab:green"
    ax.plot(now_al[:, a0], now_al[:, a1], "--", color=col, lw=1.4, label="this run")
    ax.plot(now_al[0, a0], now_al[0, a1], "o", color=col, ms=5)
    ax.set_xlabel(f"{'xyz'[a0]} [m]")
    ax.set_ylabel(f"{'xyz'[a1]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"trajectory (aligned to {ref_name})", fontsize=9)
    fig.tight_layout()
    return _fig_png(fig)


def metrics_png(o: dict[str, Any]) -> str | None:
    """One row per judged metric: the accepted range as a band (green), the limit, the baseline (black tick)
    and this run's value (bar, red when it regressed)."""
    checks = [c for c in o.get("checks", []) if c["value"] is not None or c["baseline"] is not None]
    if not checks:
        return None
    fig = _figure(5.0, 0.42 * len(checks) + 0.5)
    axs = fig.subplots(len(checks), 1, squeeze=False)[:, 0]
    for ax, c in zip(axs, checks):
        m = METRICS[c["metric"]]
        vals = [v for v in (c["value"], c["baseline"], c["limit"]) if v is not None and np.isfinite(v)]
        hi = max(vals + [1e-9]) * 1.25
        lo = min(0.0, min(vals + [0.0]))
        if c["limit"] is not None:
            if m.better == "lower":
                ax.axvspan(lo, c["limit"], color="tab:green", alpha=0.15)
                ax.axvspan(c["limit"], hi, color="tab:red", alpha=0.10)
            else:
                ax.axvspan(c["limit"], hi, color="tab:green", alpha=0.15)
                ax.axvspan(lo, c["limit"], color="tab:red", alpha=0.10)
            ax.axvline(c["limit"], color="tab:green", lw=1.0, ls=":")
        if c["value"] is not None and np.isfinite(c["value"]):
            col = {"fail": "tab:red", "pass": "tab:green"}.get(c["status"], "0.55")
            ax.barh([0], [c["value"] - lo], left=lo, height=0.55, color=col)
        if c["baseline"] is not None:
            ax.plot([c["baseline"]] * 2, [-0.45, 0.45], color="k", lw=2.0)
        ax.set_xlim(lo, hi)
        ax.set_ylim(-0.5, 0.5)
        ax.set_yticks([])
        ax.tick_params(axis="x", labelsize=6, pad=1)
        v = "–" if c["value"] is None else f"{c['value']:.3g}"
        ax.text(-0.01, 0.5, f"{c['metric']} ({m.unit}) {v}", transform=ax.transAxes, ha="right", va="center",
                fontsize=7, color="tab:red" if c["status"] == "fail" else "k")
    fig.subplots_adjust(left=0.42, right=0.98, top=0.98, bottom=0.06, hspace=1.1)
    return _fig_png(fig)


def map_png(o: dict[str, Any], res: dict[str, Any]) -> str | None:
    """The new map seen from above the first camera: sampled surface points with their colours (shaded by
    normal) and, beside it, coloured by their distance to the baseline's map."""
    from profusion_live.eval.plots import _K_from, default_view

    mp = res.get("map")
    if res.get("status") != "ok" or mp is None or len(mp["points"]) == 0:
        return None
    P = np.asarray(mp["points"], np.float64)
    W, H = 360, 270
    K = _K_from(None, W, H)
    T = default_view(P, K, W, H)
    q = (P - T[:3, 3]) @ T[:3, :3]
    z = q[:, 2]
    ok = z > 1e-3
    u = K[0, 0] * q[ok, 0] / z[ok] + K[0, 2]
    v = K[1, 1] * q[ok, 1] / z[ok] + K[1, 2]
    order = np.argsort(-z[ok])  # far to near: near points paint last
    N = np.asarray(mp["normals"], np.float64)[ok]
    view = (T[:3, 3] - P[ok])
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
    shade = 0.35 + 0.65 * np.abs(np.sum(N * view, axis=1))
    rgb = np.clip(np.asarray(mp["colors"], np.float64)[ok] / 255.0 * shade[:, None], 0, 1)
    dist = o.get("_extra", {}).get("map_distances")
    panels = 2 if dist is not None else 1
    fig = _figure(3.6 * panels, 3.0)
    s = max(1.5, 14000.0 / max(1, len(P)))
    ax = fig.add_subplot(1, panels, 1)
    ax.scatter(u[order], v[order], c=rgb[order], s=s * 2.2, marker="s", linewidths=0)
    ax.set_title("map now (colour)", fontsize=9)
    if dist is not None:
        ax2 = fig.add_subplot(1, panels, 2)
        dcm = np.asarray(dist, np.float64)[ok] * 100
        sc = ax2.scatter(u[order], v[order], c=np.clip(dcm[order], 0, 5), cmap="inferno_r", vmin=0, vmax=5,
                         s=s * 2.2, marker="s", linewidths=0)
        cb = fig.colorbar(sc, ax=ax2, fraction=0.046, pad=0.02)
        cb.set_label("cm to baseline map", fontsize=7)
        cb.ax.tick_params(labelsize=6)
        ax2.set_title("distance to baseline", fontsize=9)
    for a in fig.axes[:panels]:
        a.set_xlim(0, W)
        a.set_ylim(H, 0)
        a.set_aspect("equal")
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    return _fig_png(fig)


# ------------------------------------------------------------------------------------------------------ HTML

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.4em;margin-bottom:.2em} .sub{color:#666;margin-bottom:1em}
table{border-collapse:collapse;font-size:.85em} td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}
th{background:#f4f4f4} td.n{text-align:left}
.pass{color:#127a2a;font-weight:600} .fail{color:#c01818;font-weight:700} .error{color:#a05a00;font-weight:700}
.new{color:#245aa8;font-weight:600}
section{border:1px solid #ddd;border-radius:6px;margin:1.2em 0;padding:.6em 1em}
section.fail{border-color:#e59a9a;background:#fff8f8} section.error{border-color:#e5c29a;background:#fffaf3}
.row{display:flex;flex-wrap:wrap;gap:10px;align-items:flex-start} img{max-width:100%}
ul.f{color:#c01818;margin:.3em 0} pre{background:#f6f6f6;padding:.5em;overflow:auto;font-size:.8em;max-height:20em}
"""


def html(run: Any) -> str:
    esc = _html.escape
    c = {"pass": 0, "fail": 0, "error": 0, "new": 0}
    for o in run.outcomes:
        c[o["status"]] += 1
    sw = run.software
    parts = [(f"<!DOCTYPE html><html><head><meta charset='utf-8'>"
              f"<title>profusion regress: {esc(run.suite.name)}</title><style>{_CSS}</style></head><body>"),
             f"<h1>Regression suite <code>{esc(run.suite.name)}</code></h1>",
             f"<div class='sub'>{len(run.outcomes)} recordings: <span class='pass'>{c['pass']} passed</span>, "
             f"<span class='fail'>{c['fail']} regressed</span>, <span class='error'>{c['error']} errored</span>"
             + (f", <span class='new'>{c['new']} new</span>" if c["new"] else "")
             + f" &middot; {run.wall_s:.1f} s, {esc(run.mode)} &middot; profusion_live {esc(str(sw.get('version')))}"
             + (f" ({esc(sw['git'])})" if sw.get("git") else "")
             + f" &middot; {esc(str(run.machine.get('cpu')))}"
             + f" &middot; baseline <code>{esc(str(run.baseline.path))}</code></div>",
             "<table><tr><th>recording</th><th>status</th>" + "".join(f"<th>{k}</th>" for k in KEY_METRICS) + "</tr>"]
    for o in run.outcomes:
        parts.append(f"<tr><td class='n'><a href='#{esc(o['name'])}'>{esc(o['name'])}</a></td>"
                     f"<td class='{o['status']}'>{o['status']}</td>"
                     + "".join(f"<td>{esc(_val(o, k))}</td>" for k in KEY_METRICS) + "</tr>")
    parts.append("</table>")
    severity = {"error": 0, "fail": 1, "new": 2, "pass": 3}
    for o in sorted(run.outcomes, key=lambda o: severity[o["status"]]):  # what needs a look comes first
        res = run.results.get(o["name"], {})
        base = run.baseline.entry(o["name"])
        parts.append(f"<section id='{esc(o['name'])}' class='{o['status']}'><h2>{esc(o['name'])} "
                     f"<span class='{o['status']}'>{o['status']}</span></h2>"
                     f"<div class='sub'>{esc(o['path'])} ({o['kind']}{', live pipeline' if o.get('live') else ''})"
                     f" &middot; config {o['config_hash']} &middot; {float(o.get('wall_s') or 0):.1f} s</div>")
        if o["status"] == "error":
            parts.append(f"<p class='error'>{esc(o.get('error', ''))}</p><pre>{esc(o.get('traceback', ''))}</pre>")
        fl = failure_lines(o)
        if fl:
            parts.append("<ul class='f'>" + "".join(f"<li>{esc(x)}</li>" for x in fl) + "</ul>")
        if o.get("notes"):
            parts.append("<div class='sub'>" + "<br>".join(esc(n) for n in o["notes"]) + "</div>")
        imgs = []
        for alt, fn, args in (("trajectory overlay", trajectory_png, (o, res, base)),
                              ("metrics with tolerance bands", metrics_png, (o,)),
                              ("map render", map_png, (o, res))):
            try:
                png = fn(*args)
            except Exception as e:  # noqa: BLE001 - a picture must never lose the report
                png = None
                imgs.append(f"<div class='sub'>{alt}: not drawn ({esc(type(e).__name__)}: {esc(str(e))})</div>")
            if png:
                imgs.append(f"<img alt='{alt}' title='{alt}' src='data:image/png;base64,{png}'>")
        parts.append("<div class='row'>" + "".join(imgs) + "</div></section>")
    parts.append("</body></html>")
    return "\n".join(parts)
