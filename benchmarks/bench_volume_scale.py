#!/usr/bin/env python3
"""Memory, FPS and completeness vs scene size (issue #19): our dense grid, our sparse volume and
Open3D's VoxelBlockGrid on the same synthetic multi-room walks.

Scenes: ``profusion synth --scene rooms`` storeys of 5 x 5 m (2 x 2 rooms), 10 x 10 m (2 x 2) and
20 x 20 m (3 x 3), each walked through every room at 1 m/s (30 fps, raw depth, 640x480 unless
``--width/--height``); rendered once into ``--data`` and reused.

Every run is a fresh subprocess (``--worker``) that streams the frames from disk and reports:

- ``peak MiB``: the process's peak resident memory while fusing (``VmHWM`` of ``/proc/self/status``,
  reset through ``/proc/self/clear_refs`` once the frames' reader is open) minus its resident memory
  just before the volume is made: what the volume, the tracker and the fusion take; the mesh
  extraction's peak is reported apart (``mesh MiB``, on top of the same baseline);
- ``volume MiB``: the bytes the volume holds (dense: the whole grid; sparse: pool + brick table;
  Open3D: the hash map's capacity x 8^3 voxels x 20 bytes, its float32 tsdf / weight / colour);
- ``FPS``: frames / seconds spent in fusion (``gt`` poses: ``integrate`` only) or in tracking + fusion
  (``tracked``: ``Reconstruction.step``), decoding excluded for every method alike;
- ``compl. 5 cm``: share of the ground-truth surface *seen by the walk* (reference mesh samples within
  5 cm of a back-projected depth pixel) that lies within 5 cm of the extracted mesh; ``in dense box``: the
  same over the part the dense grid covers (the dense grid is fitted to the storey when it needs at most
  ``--dense-max-gib``, else it is the largest full-height square around the first camera within that), each
  method's mesh samples there thinned to one count (:func:`box_completeness`).

The speed targets on the shared *real* sequences (FPS, RO G lookups/s, dense vs sparse) are measured by
``benchmarks/bench_sparse.py`` (``--e2e``).

    python benchmarks/bench_volume_scale.py --quick              # small + medium, 2 cm, 320x240, GT poses
    python benchmarks/bench_volume_scale.py --voxel 0.02 0.01    # all sizes, both voxel sizes
    python benchmarks/bench_volume_scale.py --sizes large --voxel 0.01 --methods sparse open3d dense
    python benchmarks/bench_volume_scale.py --sizes small medium --reps 3     # FPS: median of 3 interleaved runs
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIZES: dict[str, tuple[tuple[float, float], tuple[int, int]]] = {
    "small": ((5.0, 5.0), (2, 2)),
    "medium": ((10.0, 10.0), (2, 2)),
    "large": ((20.0, 20.0), (3, 3)),
}
METHODS = ("dense", "sparse", "open3d")
O3D_BYTES_PER_VOXEL = 4 + 4 + 12  # float32 tsdf, weight, rgb
MIB = 2.0 ** 20


# ---------------------------------------------------------------------- memory of this process
def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not permitted."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------- which volumes exist
def dense_box(bounds_lo: np.ndarray, bounds_hi: np.ndarray, cam0: np.ndarray, voxel: float,
              max_gib: float, margin: float = 0.16) -> tuple[np.ndarray, tuple[int, int, int], bool]:
    """Origin and dims of the dense grid: the storey's bounds (+ ``margin``) when that fits ``max_gib``, else the
    largest full-height square footprint around the first camera that does. Returns (origin, dims, covers_all)."""
    from profusion_live.fusion.volume import BYTES_PER_VOXEL

    lo, hi = bounds_lo - margin, bounds_hi + margin
    dims = np.ceil((hi - lo) / voxel / 8).astype(int) * 8
    if float(np.prod(dims.astype(float))) * BYTES_PER_VOXEL <= max_gib * 2 ** 30:
        return lo, (int(dims[0]), int(dims[1]), int(dims[2])), True
    nz = int(dims[2])
    side = int(np.sqrt(max_gib * 2 ** 30 / BYTES_PER_VOXEL / nz) // 8) * 8
    side = max(8, side)
    ext = side * voxel
    origin = np.array([cam0[0] - ext / 2, cam0[1] - ext / 2, lo[2]])
    return origin, (side, side, nz), False


# ---------------------------------------------------------------------- data
def make_sequence(size: str, data: Path, width: int, height: int, seed: int, speed: float) -> Path:
    """The whole walk through storey ``size`` at ``speed`` (rendered once; ``--max-frames`` cuts it when read)."""
    from profusion_live.synth import generate_sequence
    from profusion_live.synth.rooms import make_rooms
    from profusion_live.synth.trajectory import walk_frames

    extent, rooms = SIZES[size]
    out = data / f"rooms_{size}_s{seed}_{width}x{height}_v{speed:g}" / "seq"
    if (out / "synth.json").is_file():
        return out
    scene = make_rooms(seed, extent, rooms)
    n = walk_frames(scene, seed, speed)
    t0 = time.perf_counter()
    print(f"rendering {size} ({extent[0]:g} x {extent[1]:g} m, {n} frames, {width}x{height}) into {out} ...",
          flush=True)
    generate_sequence(out, scene=scene, motion="walk", n_frames=n, width=width, height=height, seed=seed,
                      overwrite=True)
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def reference_points(seq: Path, depth_max: float, density: float, max_frames: int | None = None) -> np.ndarray:
    """Samples of the reference mesh the walk (its first ``max_frames``) saw, cached beside the sequence."""
    cache = seq.parent / f"ref_points_d{density:g}_z{depth_max:g}_n{max_frames or 'all'}.npy"
    if cache.is_file():
        return np.load(cache)
    from profusion_live.datasets import open_dataset
    from profusion_live.eval.reconstruction import sample_points, visible_points
    from profusion_live.util import import_open3d

    o3d = import_open3d()
    m = o3d.io.read_triangle_mesh(str(seq / "reference_mesh.ply"))
    area = float(m.get_surface_area())
    pts = sample_points(m, n_points=int(min(4e6, area * density)), seed=0)
    frames = list(open_dataset(seq, stride=5, max_frames=-(-max_frames // 5) if max_frames else None))
    vis = visible_points(pts, frames, [f.T_world_cam_gt for f in frames], depth_max=depth_max, tol=0.05, step=4)
    np.save(cache, vis)
    return vis


# ---------------------------------------------------------------------- one run (subprocess)
def worker(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    from profusion_live.datasets import open_dataset
    from profusion_live.eval.reconstruction import sample_points

    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(int(spec.get("threads") or torch.get_num_threads()))
    ds = open_dataset(spec["seq"])
    it = iter(ds)
    first = next(it)
    method, voxel, trunc, dmax = spec["method"], float(spec["voxel"]), float(spec["trunc"]), float(spec["depth_max"])
    n_frames = int(spec.get("max_frames") or len(ds))
    peak_ok = _reset_peak()
    base_kib = _status_kib("VmRSS")
    out: dict[str, Any] = {"peak_reset": peak_ok}
    t_proc = 0.0
    n = 0
    pose0 = first.T_world_cam_gt
    cam0 = pose0[:3, 3]

    def frames():
        yield first
        yield from it

    if method == "open3d":
        from profusion_live.geometry import inv_se3
        from profusion_live.synth import DEPTH_SCALE
        from profusion_live.util import import_open3d

        o3d = import_open3d()
        o3c = o3d.core
        dev = o3c.Device("CPU:0")
        vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=8, block_count=1000, device=dev)  # grows by itself
        K = o3c.Tensor(first.intrinsics.K, o3c.float64)
        mult = trunc / voxel
        for f in frames():
            if n >= n_frames:
                break
            # uint16 at the PNGs' 1/5000 m (the same depth values we fuse) + uint8 colour
            d = o3d.t.geometry.Image(o3c.Tensor(np.round(f.depth * DEPTH_SCALE).astype(np.uint16)))
            c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.color, dtype=np.uint8)))
            E = o3c.Tensor(inv_se3(f.T_world_cam_gt), o3c.float64)
            t0 = time.perf_counter()
            bc = vbg.compute_unique_block_coordinates(d, K, E, DEPTH_SCALE, dmax, mult)
            vbg.integrate(bc, d, c, K, K, E, DEPTH_SCALE, dmax, mult)
            t_proc += time.perf_counter() - t0
            n += 1
        out["peak_kib"] = _status_kib("VmHWM") - base_kib
        hm = vbg.hashmap()
        out["volume_bytes"] = int(hm.capacity()) * 512 * O3D_BYTES_PER_VOXEL
        out["blocks"] = int(hm.size())
        _reset_peak()
        t0 = time.perf_counter()
        lm = vbg.extract_triangle_mesh(weight_threshold=1.0).to_legacy()  # as ours: every observed voxel
        out["mesh_s"] = time.perf_counter() - t0
        out["mesh_peak_kib"] = _status_kib("VmHWM") - base_kib
        out["mesh_vertices"], out["mesh_faces"] = len(lm.vertices), len(lm.triangles)
        pts = sample_points(lm, n_points=int(spec["n_points"]), seed=1) if len(lm.triangles) else np.zeros((0, 3))
    else:
        from profusion_live.fusion.volume import TSDFVolume

        if spec["poses"] == "gt":
            if method == "dense":
                vol = TSDFVolume(tuple(spec["dims"]), voxel, np.asarray(spec["origin"]), trunc, depth_max=dmax)
            else:
                vol = TSDFVolume.around_camera((64, 64, 64), voxel, (0.5, 0.5, 0.5), pose0, trunc=trunc,
                                               depth_max=dmax, sparse=True)      # grows as the walk goes
            for f in frames():
                if n >= n_frames:
                    break
                t0 = time.perf_counter()
                vol.integrate(f.depth, f.color, f.intrinsics, f.T_world_cam_gt)
                t_proc += time.perf_counter() - t0
                n += 1
        else:
            from profusion_live.config import load_config
            from profusion_live.eval.trajectory import ate
            from profusion_live.pipeline.reconstruct import Reconstruction

            vo: dict[str, Any] = {"voxel_size": voxel, "trunc": trunc, "depth_max": dmax, "storage": method}
            if method == "dense":
                ext = np.asarray(spec["dims"]) * voxel
                vo.update(dims=tuple(spec["dims"]),
                          first_cam=tuple(float(v) for v in (cam0 - np.asarray(spec["origin"])) / ext))
            cfg = load_config().with_overrides(volume=vo)   # sparse: the default window, growing
            rec = Reconstruction(cfg, ds.layout, first_pose=pose0)
            vol = rec.volume
            for f in frames():
                if n >= n_frames:
                    break
                t0 = time.perf_counter()
                rec.step(f)
                t_proc += time.perf_counter() - t0
                n += 1
            rec.close()
            rep = rec.report()
            t, p = rec.trajectory()
            gt = ds.groundtruth()
            a = ate(t, p, *gt)
            out.update(ate_cm=a.rmse_m * 100, ro_glookups_s=rep["ro_lookups_per_s"] / 1e9,
                       tracked=rep["tracked"], failed=rep["failed"] + rep["lost"])
        out["peak_kib"] = _status_kib("VmHWM") - base_kib
        out["volume_bytes"] = int(vol.memory_bytes)
        out["origin"], out["dims"] = [float(v) for v in vol.origin], [int(v) for v in vol.dims]
        _reset_peak()
        t0 = time.perf_counter()
        mesh = vol.extract_mesh()
        out["mesh_s"] = time.perf_counter() - t0
        out["mesh_peak_kib"] = _status_kib("VmHWM") - base_kib
        out["mesh_vertices"], out["mesh_faces"] = len(mesh.vertices), len(mesh.faces)
        pts = sample_points(mesh, n_points=int(spec["n_points"]), seed=1) if len(mesh.faces) else np.zeros((0, 3))
    out.update(frames=n, proc_s=t_proc, fps=n / max(t_proc, 1e-9), base_mib=base_kib / 1024)
    np.save(spec["points_out"], pts.astype(np.float32))
    return out


def run_worker(spec: dict[str, Any], timeout: float) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], capture_output=True, text=True,
                       env=env, timeout=timeout, cwd=str(ROOT), check=False)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"error": " | ".join(tail)}
    return json.loads(p.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------- main
def completeness(pts: np.ndarray, ref: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None) -> tuple[float, float]:
    from profusion_live.eval.reconstruction import reconstruction_metrics

    if box is not None:
        lo, hi = box
        ref = ref[np.all((ref >= lo) & (ref <= hi), axis=1)]
    if len(ref) == 0:
        return float("nan"), float("nan")
    m = reconstruction_metrics(pts, ref, thresholds=(0.05,))
    return m["completeness"]["5cm"], m["accuracy_mean_cm"]


def _merge_reps(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from repeated runs: median FPS / RO rate / ATE with their ranges, the largest peak."""
    ok = [x for x in rs if "error" not in x]
    row = dict(ok[0] if ok else rs[0])
    if ok:
        fps = [x["fps"] for x in ok]
        row.update(fps=float(np.median(fps)), fps_min=min(fps), fps_max=max(fps), reps=len(ok),
                   peak_kib=max(x["peak_kib"] for x in ok))
        for k in ("ate_cm", "ro_glookups_s"):
            if all(k in x for x in ok):
                v = [x[k] for x in ok]
                row.update({k: float(np.median(v)), k + "_min": min(v), k + "_max": max(v)})
    return row


def box_completeness(runs: list[dict[str, Any]], ref: np.ndarray, box: tuple[np.ndarray, np.ndarray],
                     seed: int = 0) -> None:
    """``compl5_dense_box`` of each run: its mesh samples inside the dense grid's box, thinned to the count of
    the run with the fewest there, against the reference inside it (each run samples its whole mesh with the
    same count: a dense grid covering part of the storey would otherwise be sampled more densely there)."""
    lo, hi = box
    inside = {}
    for r in runs:
        if "error" not in r:
            p = np.load(r["points_out"])
            inside[id(r)] = p[np.all((p >= lo) & (p <= hi), axis=1)]
    if not inside:
        return
    n = min(len(p) for p in inside.values())
    for r in runs:
        if id(r) in inside:
            p = inside[id(r)]
            p = p[np.random.default_rng(seed).choice(len(p), n, replace=False)] if len(p) > n else p
            r["compl5_dense_box"], _ = completeness(p, ref, box)
            r["box_samples"] = int(n)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="small + medium, 2 cm, 320x240, GT poses")
    ap.add_argument("--sizes", nargs="*", default=None, choices=list(SIZES))
    ap.add_argument("--voxel", nargs="*", type=float, default=None, help="voxel sizes (m); default 0.02")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    ap.add_argument("--poses", nargs="*", default=None, choices=["gt", "tracked"],
                    help="ground-truth poses and/or our tracker (default both; --quick: gt)")
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--speed", type=float, default=1.0, help="walking speed (m/s): sets the frame count")
    ap.add_argument("--max-frames", type=int, default=None, help="cut every walk to this many frames")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depth-max", type=float, default=8.0)
    ap.add_argument("--dense-max-gib", type=float, default=2.0, help="memory cap of the dense grid")
    ap.add_argument("--density", type=float, default=2000.0, help="surface samples per m^2 for completeness")
    ap.add_argument("--data", default=os.environ.get("PF_SCALE_DATA", "/tmp/pf_volume_scale"),
                    help="where the rendered walks are kept")
    ap.add_argument("--json", help="also write all results to this JSON file")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    ap.add_argument("--reps", type=int, default=1,
                    help="runs of each method, interleaved; FPS = their median (min-max shown), the rest from run 1")
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(json.loads(a.worker))))
        return 0
    sizes = a.sizes or (["small", "medium"] if a.quick else list(SIZES))
    voxels = a.voxel or [0.02]
    poses = a.poses or (["gt"] if a.quick else ["gt", "tracked"])
    width, height = a.width or (320 if a.quick else 640), a.height or (240 if a.quick else 480)
    methods = list(a.methods)
    from profusion_live import ops

    print(f"kernels: {ops.backend()}; {width}x{height}, walk {a.speed:g} m/s, depth <= {a.depth_max:g} m, "
          f"dense cap {a.dense_max_gib:g} GiB")
    data = Path(a.data)
    rows: list[dict[str, Any]] = []
    for size in sizes:
        seq = make_sequence(size, data, width, height, a.seed, a.speed)
        meta = json.loads((seq / "synth.json").read_text())
        X, Y, H = meta["scene"]["size"]
        lo, hi = np.zeros(3), np.array([X, Y, H])
        ref = reference_points(seq, a.depth_max, a.density, a.max_frames)
        gt_rows = [ln.split() for ln in (seq / "groundtruth.txt").read_text().splitlines() if ln[:1] not in ("#", "")]
        cam0 = np.array([float(v) for v in gt_rows[0][1:4]])
        n_pts = int(min(4e6, a.density * 2 * (X * Y + (X + Y) * H)))
        for voxel in voxels:
            trunc = max(0.03, 4 * voxel)
            origin, dims, covers = dense_box(lo, hi, cam0, voxel, a.dense_max_gib)
            dbox = (origin, origin + np.asarray(dims) * voxel)
            for pose_kind in poses:
                runs: dict[str, list[dict[str, Any]]] = {}
                for rep, method in [(k, m) for k in range(max(1, a.reps)) for m in methods]:
                    if method == "open3d" and pose_kind == "tracked":
                        continue                   # Open3D integrates at our GT poses only
                    if method == "dense" and pose_kind == "tracked" and not covers:
                        continue                   # a grid that does not hold the storey cannot track the walk
                    spec = {"seq": str(seq), "method": method, "poses": pose_kind, "voxel": voxel, "trunc": trunc,
                            "depth_max": a.depth_max, "origin": [float(v) for v in origin], "dims": list(dims),
                            "n_points": n_pts, "max_frames": a.max_frames,
                            "points_out": str(seq.parent / f"pts_{method}_{pose_kind}_{voxel:g}.npy")}
                    t0 = time.perf_counter()
                    r = run_worker(spec, a.timeout)
                    r.update(size=size, extent=f"{X:g} x {Y:g} m", voxel=voxel, method=method, poses=pose_kind,
                             dense_covers=covers, wall_s=time.perf_counter() - t0)
                    if "error" not in r:
                        pts = np.load(spec["points_out"])
                        r["compl5"], r["acc_cm"] = completeness(pts, ref, None)
                    r["rep"], r["points_out"] = rep, spec["points_out"]
                    runs.setdefault(method, []).append(r)
                    _print_row(r)
                box_completeness([x for rs in runs.values() for x in rs], ref, dbox)
                rows += [_merge_reps(rs) for rs in runs.values()]
    print()
    print(table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _rng(r: dict[str, Any], k: str) -> str:
    """``median (min-max)`` of a repeated figure, or the figure."""
    v = r.get(k)
    if v is None:
        return "-"
    if r.get("reps", 1) > 1 and k + "_min" in r:
        return f"{v:.2f} ({r[k + '_min']:.2f}-{r[k + '_max']:.2f})"
    return f"{v:.2f}"


def _print_row(r: dict[str, Any]) -> None:
    if "error" in r:
        print(f"  {r['size']} {r['voxel'] * 100:g} cm {r['method']} {r['poses']}: ERROR {r['error']}", flush=True)
        return
    print(f"  {r['size']} {r['voxel'] * 100:g} cm {r['method']} {r['poses']}: {r['frames']} frames, "
          f"peak {r['peak_kib'] / 1024:.0f} MiB, volume {r['volume_bytes'] / MIB:.0f} MiB, "
          f"mesh {r['mesh_peak_kib'] / 1024:.0f} MiB ({r['mesh_vertices']} vertices, {r['mesh_faces']} faces), "
          f"{r['fps']:.1f} FPS, "
          f"compl5 {r['compl5']:.3f}, run {r['wall_s']:.0f} s", flush=True)


def table(rows: list[dict[str, Any]]) -> str:
    names = {"dense": "ours dense", "sparse": "ours sparse", "open3d": "Open3D VoxelBlockGrid"}
    out = [("| scene | frames | voxel | poses | method | peak MiB | volume MiB | mesh MiB | FPS | x dense | "
            "compl. 5 cm | in dense box | acc. cm | ATE cm | RO G/s |"),
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    dense_fps = {(r["size"], r["voxel"], r["poses"]): r["fps"] for r in rows
                 if r["method"] == "dense" and r.get("dense_covers") and "error" not in r}
    for r in rows:
        m = names[r["method"]] + ("" if r["method"] != "dense" or r["dense_covers"] else " (part)")
        d = dense_fps.get((r["size"], r["voxel"], r["poses"]))
        ratio = r["fps"] / d if d and "fps" in r else None
        fps = (f"{r['fps']:.1f}" if r.get("reps", 1) < 2
               else f"{r['fps']:.1f} ({r['fps_min']:.1f}-{r['fps_max']:.1f})")
        if "error" in r:
            out.append(f"| {r['extent']} | - | {r['voxel'] * 100:g} cm | {r['poses']} | {m} | error: "
                       f"{r['error'][:80]} ||||||||||")
            continue
        out.append(f"| {r['extent']} | {r['frames']} | {r['voxel'] * 100:g} cm | {r['poses']} | {m} | "
                   f"{r['peak_kib'] / 1024:.0f} | {r['volume_bytes'] / MIB:.0f} | {_fmt(r['mesh_peak_kib'] / 1024, '.0f')} | "
                   f"{fps} | {_fmt(ratio, '.2f')} | {_fmt(r['compl5'], '.3f')} | {_fmt(r.get('compl5_dense_box'), '.3f')} | "
                   f"{_fmt(r['acc_cm'], '.2f')} | {_rng(r, 'ate_cm')} | {_rng(r, 'ro_glookups_s')} |")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
