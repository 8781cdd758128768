"""profusion regress / batch: suites of recordings replayed as regression tests.

The suite is made here by the project itself: two synthetic sequences (``profusion synth``, 160x120,
20 frames) kept as dataset folders — one with its ground truth removed, as a user's own recording would
be — and one converted to MCAP (``profusion convert``).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import missing

from profusion_live.cli.main import main
from profusion_live.errors import ProfusionError
from profusion_live.regress import RunOptions, load_suite, run_suite
from profusion_live.regress.baseline import Baseline
from profusion_live.regress.metrics import judge, map_quality, tolerance_for
from profusion_live.regress.suite import SuiteError

ROOT = Path(__file__).resolve().parents[1]
XSD = Path(__file__).with_name("data") / "junit.xsd"
W, H, N = 160, 120, 20
VOLUME = {"voxel_size": 0.02, "dims": [160, 128, 160], "grow": False}  # the extent the baselines were made with
# timings depend on the machine's load, not on the code: reported, never judged in these tests
NO_FPS = {"fps": {"judge": False}}


def _manifest(path: Path, entries: list, name: str = "mini") -> Path:
    doc = {"name": name, "defaults": {"config": {"volume": VOLUME}, "tolerances": NO_FPS}, "recordings": entries}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def suite_dir(tmp_path_factory) -> Path:
    from profusion_live.capture.convert import convert_dataset
    from profusion_live.synth import generate_sequence

    d = tmp_path_factory.mktemp("regress_suite")
    rec = d / "recordings"
    rec.mkdir()
    generate_sequence(rec / "room", scene_seed=0, motion="smooth", n_frames=N, width=W, height=H)
    generate_sequence(d / "src_orbit", scene_seed=1, motion="smooth", n_frames=N, width=W, height=H)
    convert_dataset(d / "src_orbit", rec / "orbit.mcap")
    try:  # the same recording as a ROS 2 bag (rosbags is in the test extra), for the batch test
        from profusion_live.capture.convert import convert_to_ros2

        convert_to_ros2(d / "src_orbit", d / "bags" / "orbit_bag")
    except ImportError:
        pass
    generate_sequence(rec / "handheld", scene_seed=2, motion="shake", n_frames=N, width=W, height=H)
    (rec / "handheld" / "groundtruth.txt").unlink()  # a user's recording: no ground truth, judged by drift
    _manifest(d / "suite.yaml", ["recordings/room", "recordings/orbit.mcap", {"path": "recordings/handheld"}])
    # the planted regressions: RO all but disabled on orbit, corrupted intrinsics (focal length +25 %) on handheld
    fx, fy, cx, cy = map(float, (rec / "handheld" / "calibration.txt").read_text().split())
    bad = {"image_width": W, "image_height": H, "camera_matrix": {
        "rows": 3, "cols": 3, "data": [fx * 1.25, 0.0, cx, 0.0, fy * 1.25, cy, 0.0, 0.0, 1.0]},
        "distortion_model": "plumb_bob", "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}
    (d / "bad_intrinsics.yaml").write_text(yaml.safe_dump(bad))
    _manifest(d / "planted.yaml", ["recordings/room",
                                   {"path": "recordings/orbit.mcap", "config": {"tracking": {"iterations": 1}}},
                                   {"path": "recordings/handheld", "intrinsics": "bad_intrinsics.yaml"}])
    return d


@pytest.fixture(scope="module")
def baseline(suite_dir, tmp_path_factory):
    """The accepted state: the suite run with --jobs 1 and --update-baseline."""
    out = tmp_path_factory.mktemp("regress_base")
    base = out / "baseline.json"
    run = run_suite(load_suite(suite_dir / "suite.yaml"), out / "report", baseline=base,
                    options=RunOptions(jobs=1), update_baseline=True)
    assert [o["status"] for o in run.outcomes] == ["new"] * 3, [o.get("error") for o in run.outcomes]
    return base, run


def _need(module: str):
    """An optional test dependency (in the ``test`` extra): skip without it, fail under CI=true."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        missing(f"{module} is not installed (pip install -e '.[test]')")


def _comparable(outcomes) -> dict:
    """Verdicts and every measured value except the timings."""
    return {o["name"]: (o["status"], {c["metric"]: (c["status"], c["value"]) for c in o["checks"]
                                      if c["metric"] != "fps"}) for o in outcomes}


# ------------------------------------------------------------------------------------------- pure logic

def test_judge_rule_abs_rel_limits_and_direction():
    t = tolerance_for("ate_cm")  # abs 0.5 cm, rel 25 %
    assert judge("ate_cm", 1.4, 1.0, t).status == "pass"
    assert judge("ate_cm", 1.6, 1.0, t).status == "fail"
    c = judge("ate_cm", 3.9, 3.0, t)  # rel wins: limit 3.75
    assert c.status == "fail" and c.limit == pytest.approx(3.75)
    assert judge("ate_cm", 0.9, 1.0, {**t, "max": 0.8}).status == "fail"  # hard limit without baseline change
    assert judge("ate_cm", 0.5, None, {**t, "max": 0.8}).status == "pass"
    assert judge("ate_cm", 0.5, None, t).status == "new"
    assert judge("tracked", 17, 20, tolerance_for("tracked")).status == "fail"  # higher is better: 20 - 1
    assert judge("tracked", 19, 20, tolerance_for("tracked")).status == "pass"
    assert judge("tracked", 5, 20, {**tolerance_for("tracked"), "judge": False}).status == "info"
    assert judge("drift_cm", None, 0.0, tolerance_for("drift_cm")).status == "fail"  # lost the value: regression


def test_map_quality_same_surface_sampled_twice_and_shifted():
    from profusion_live.regress.metrics import sample_map

    # a 2 m x 2 m wall as two triangles, plus a box-like second wall
    V = np.array([[0, 0, 2], [2, 0, 2], [2, 2, 2], [0, 2, 2], [0, 0, 0], [0, 2, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5], [0, 5, 4]])
    a = sample_map(V, F, None, n_points=4000, seed=0)
    b = sample_map(V, F, None, n_points=4000, seed=1)  # the same surface, other points
    q = map_quality(a, b)
    assert q["completeness_2cm"] >= 0.99 and q["accuracy_2cm"] >= 0.99 and q["accuracy_mean_cm"] < 0.1
    assert map_quality(a, a)["completeness_2cm"] == 1.0
    shifted = sample_map(V + [0, 0, 0.03], F, None, n_points=4000, seed=1)
    q = map_quality(shifted, a)  # the wall at z=2 moved 3 cm (the other wall slides in its own plane)
    assert q["completeness_2cm"] < 0.6 and q["completeness_5cm"] == 1.0
    assert 1.0 < q["accuracy_mean_cm"] < 3.0
    half = sample_map(V, F[:2], None, n_points=2000, seed=0)  # one wall missing
    q = map_quality(half, a)
    assert 0.4 < q["completeness_5cm"] < 0.6 and q["accuracy_2cm"] >= 0.99


def test_suite_errors_are_one_clear_line(tmp_path, suite_dir):
    with pytest.raises(SuiteError, match="does not exist"):
        load_suite(tmp_path / "nope.yaml")
    bad = tmp_path / "s.yaml"
    bad.write_text("recordings: [{path: x.mcap}]\n")
    with pytest.raises(SuiteError, match="x.mcap does not exist"):
        load_suite(bad)
    bad.write_text(f"recordings: [{{path: {suite_dir}/recordings/room, strid: 2}}]\n")
    with pytest.raises(SuiteError, match="unknown key.*strid"):
        load_suite(bad)
    bad.write_text(f"recordings: [{{path: {suite_dir}/recordings/room, tolerances: {{ate: {{abs: 1}}}}}}]\n")
    with pytest.raises(SuiteError, match="unknown metric 'ate'"):
        load_suite(bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SuiteError, match="holds no recording"):
        load_suite(tmp_path / "empty")
    assert main(["regress", str(tmp_path / "empty"), "--baseline", str(tmp_path / "b.json")]) == 1


def test_folder_suite_and_manifest_options(suite_dir):
    s = load_suite(suite_dir / "recordings")
    assert [(r.name, r.kind) for r in s.recordings] == [("handheld", "folder"), ("orbit", "mcap"), ("room", "folder")]
    p = load_suite(suite_dir / "planted.yaml")
    orbit = {r.name: r for r in p.recordings}["orbit"]
    assert orbit.config == {"volume": VOLUME, "tracking": {"iterations": 1}}
    assert {r.name: r for r in p.recordings}["handheld"].data["intrinsics"].endswith("bad_intrinsics.yaml")


# --------------------------------------------------------------------------------------- end to end

def test_baseline_records_version_config_machine_and_update_keeps_old(baseline, suite_dir, tmp_path):
    base, run = baseline
    doc = json.loads(base.read_text())
    assert doc["software"]["version"] and doc["machine"]["cpu_count"] and doc["machine"]["cpu"]
    assert set(doc["recordings"]) == {"room", "orbit", "handheld"}
    e = doc["recordings"]["room"]
    assert len(e["config_hash"]) == 16 and len(e["trajectory"]) == N and e["map"]["n"] == 10000
    assert "ate_cm" in e["metrics"] and "ate_cm" not in doc["recordings"]["handheld"]["metrics"]
    # updating again is atomic and keeps the previous file
    copy = tmp_path / "b.json"
    copy.write_text(base.read_text())
    b = Baseline.load(copy)
    b.update("mini", [o for o in run.outcomes], {n: {**r} for n, r in run.results.items()})
    prev = b.save(copy)
    assert prev == tmp_path / "b.prev.json" and prev.read_text() == base.read_text()
    assert Baseline.load(copy).doc["updated"]


@pytest.fixture(scope="module")
def planted(baseline, suite_dir, tmp_path_factory):
    """The suite with the planted regressions, through the CLI with --jobs 1."""
    import contextlib
    import io

    base, _ = baseline
    out = tmp_path_factory.mktemp("regress_planted")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["regress", str(suite_dir / "planted.yaml"), "--baseline", str(base), "--out", str(out / "r"),
                   "--jobs", "1", "--junit", str(out / "ci" / "junit.xml")])
    return rc, out, buf.getvalue()


def test_planted_regressions_are_caught_and_named(planted):
    rc, out, printed = planted
    assert rc == 1
    res = json.loads((out / "r" / "results.json").read_text())
    by = {o["name"]: o for o in res["outcomes"]}
    assert by["room"]["status"] == "pass"
    assert by["orbit"]["status"] == "fail" and by["handheld"]["status"] == "fail"
    failed = {n: {c["metric"] for c in by[n]["checks"] if c["status"] == "fail"} for n in ("orbit", "handheld")}
    assert "ate_cm" in failed["orbit"]  # ground truth: judged by ATE
    assert "drift_cm" in failed["handheld"] and not failed["handheld"] & {"ate_cm", "rot_deg"}  # no ground truth
    assert re.search(r"orbit\s+FAIL\s+.*ate_cm", printed) and re.search(r"handheld\s+FAIL\s+.*drift_cm", printed)
    assert re.search(r"room\s+PASS", printed)
    md = (out / "r" / "summary.md").read_text()
    assert "**orbit**: ate_cm" in md and "**handheld**: drift_cm" in md
    assert (out / "ci" / "junit.xml").read_text() == (out / "r" / "junit.xml").read_text()
    _validate_junit(out / "r" / "junit.xml")
    _html_checks(out / "r" / "report.html", {"room": "pass", "orbit": "fail", "handheld": "fail"})


def test_html_report_renders_in_headless_chromium(planted, tmp_path):
    """The page opens in a real browser and the pictures are drawn (skipped where no Chromium is installed;
    ``apt-get install chromium`` on Debian)."""
    import shutil

    import cv2

    exe = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if exe is None:
        pytest.skip("no headless Chromium on this machine")
    _, out, _ = planted
    shot = tmp_path / "shot.png"
    subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--screenshot={shot}",
                    "--window-size=1100,1400", (out / "r" / "report.html").resolve().as_uri()],
                   capture_output=True, timeout=180, check=False)
    im = cv2.imread(str(shot))
    assert im is not None and im.shape[:2] == (1400, 1100)
    # the failing recording comes first: its red header band and the plots below it (many distinct colours)
    body = im[500:1400]
    assert len(np.unique(body.reshape(-1, 3) // 16, axis=0)) > 40
    red = (im[..., 2] > 150) & (im[..., 1] < 90) & (im[..., 0] < 90)
    assert red[200:1400].sum() > 500  # the regressed bars and the failure list


def test_local_parallel_and_ray_give_the_same_verdicts_as_one_job(planted, baseline, suite_dir, tmp_path):
    ray = _need("ray")
    base, _ = baseline
    _, out, _ = planted
    one = json.loads((out / "r" / "results.json").read_text())["outcomes"]
    suite = load_suite(suite_dir / "planted.yaml")
    two = run_suite(suite, tmp_path / "j2", baseline=base, options=RunOptions(jobs=2))
    assert {r["threads"] for r in two.results.values()} == {max(1, len(os.sched_getaffinity(0)) // 2)}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_suite(suite, tmp_path / "ray", baseline=base, options=RunOptions(ray="local", ship_data=True))
    finally:
        ray.shutdown()
    want = _comparable(one)
    assert want["room"][0] == "pass" and want["orbit"][0] == "fail"
    assert _comparable(two.outcomes) == want
    assert _comparable(on_ray.outcomes) == want
    assert (tmp_path / "ray" / "runs" / "orbit" / "trajectory.txt").read_text() == \
        (out / "r" / "runs" / "orbit" / "trajectory.txt").read_text()  # shipped back from the Ray worker


def _html_checks(path: Path, statuses: dict) -> None:
    import base64

    import cv2

    page = path.read_text()
    for name, st in statuses.items():
        m = re.search(rf"<section id='{name}' class='{st}'>(.*?)</section>", page, re.DOTALL)
        assert m, f"no {st} section for {name}"
        imgs = re.findall(r"<img alt='([^']+)'[^>]*src='data:image/png;base64,([^']+)'", m.group(1))
        assert [a for a, _ in imgs] == ["trajectory overlay", "metrics with tolerance bands", "map render"]
        for _, b in imgs:
            im = cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), cv2.IMREAD_COLOR)
            assert im is not None and im.shape[0] > 100 and im.std() > 10  # a real picture, not a blank
        if st == "fail":
            assert "<ul class='f'>" in m.group(1)


def test_killed_worker_is_reported_as_errored(baseline, suite_dir, tmp_path):
    base, _ = baseline

    def kill_orbit(name: str, pid: int) -> None:
        if name == "orbit":
            os.kill(pid, signal.SIGKILL)

    run = run_suite(load_suite(suite_dir / "suite.yaml"), tmp_path / "k", baseline=base,
                    options=RunOptions(jobs=2), on_start=kill_orbit)
    by = {o["name"]: o for o in run.outcomes}
    assert by["orbit"]["status"] == "error" and "SIGKILL" in by["orbit"]["error"]
    assert by["room"]["status"] == "pass" and by["handheld"]["status"] == "pass"
    for n in ("room", "handheld"):  # the same recording replayed again: no drift, the same map
        assert by[n]["metrics"]["drift_cm"] == 0.0 and by[n]["metrics"]["completeness_2cm"] == 1.0
    assert run.exit_code == 1
    xml = (tmp_path / "k" / "junit.xml").read_text()
    assert re.search(r'<testcase [^>]*name="orbit"[^>]*>\s*<error message="worker process killed by SIGKILL"', xml)
    _validate_junit(tmp_path / "k" / "junit.xml")


def test_a_recording_past_the_timeout_is_errored(baseline, suite_dir, tmp_path):
    base, _ = baseline
    run = run_suite(load_suite(suite_dir / "suite.yaml").select(["room"]), tmp_path / "t", baseline=base,
                    options=RunOptions(jobs=1, timeout=0.2))
    o = run.outcomes[0]
    assert o["status"] == "error" and "timed out after 0.2 s" in o["error"] and run.exit_code == 1


def _validate_junit(path: Path) -> None:
    xmlschema = _need("xmlschema")
    schema = xmlschema.XMLSchema(str(XSD))
    errors = list(schema.iter_errors(str(path)))
    assert not errors, str(errors[0])


def test_junit_has_pytest_shape_and_validates(baseline, tmp_path):
    """pytest's own --junitxml output is the reference: it validates against the schema, and ours uses the same
    elements and attributes."""
    xmlschema = _need("xmlschema")
    import xml.etree.ElementTree as ET

    t = tmp_path / "ref"
    t.mkdir()
    (t / "test_ref.py").write_text("import pytest\n\ndef test_ok():\n    pass\n\ndef test_bad():\n    assert 0\n\n"
                                   "@pytest.fixture\ndef broken():\n    raise RuntimeError('x')\n\n"
                                   "def test_err(broken):\n    pass\n\ndef test_skip():\n    pytest.skip('no')\n")
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--junitxml", "ref.xml",
                    "-o", "junit_family=xunit2", "test_ref.py"], cwd=t, capture_output=True, timeout=120, check=False)
    ref = t / "ref.xml"
    schema = xmlschema.XMLSchema(str(XSD))
    assert schema.is_valid(str(ref))
    ours = baseline[1].out_dir / "junit.xml"
    _validate_junit(ours)

    def shape(p: Path) -> set:
        out = set()
        for el in ET.parse(p).iter():
            out |= {(el.tag, a) for a in el.attrib if el.tag != "property"}
        return out

    ref_shape = shape(ref)
    assert {("testcase", "classname"), ("testsuite", "failures"), ("testsuites", "name")} <= ref_shape
    assert shape(ours) <= ref_shape | {("testsuites", "tests"), ("testsuites", "failures"), ("testsuites", "errors"),
                                       ("testsuites", "time"), ("failure", "type"), ("error", "type")}


def test_pytest_plugin_turns_the_suite_into_test_cases(baseline, suite_dir, tmp_path):
    base, _ = baseline
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    from importlib.metadata import entry_points

    # installed (pip install -e .): the pytest11 entry point loads the plugin; else it is named with -p
    installed = any(ep.value.startswith("profusion_live.regress") for ep in entry_points(group="pytest11"))
    plugin = [] if installed else ["-p", "profusion_live.regress.pytest_plugin"]
    r = subprocess.run([sys.executable, "-m", "pytest", *plugin, "-q",
                        "-p", "no:cacheprovider", "--profusion-suite", str(suite_dir / "planted.yaml"),
                        "--profusion-baseline", str(base), "-k", "room or orbit", "--junitxml", "j.xml"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.search(r"1 failed, 1 passed", r.stdout), r.stdout
    assert re.search(r"FAILED .*orbit.*ate_cm", r.stdout), r.stdout
    _validate_junit(tmp_path / "j.xml")


def test_batch_reconstructs_the_selected_recordings_through_the_live_pipeline(suite_dir, tmp_path):
    out = tmp_path / "batch"
    assert main(["batch", str(suite_dir / "recordings"), "--out", str(out), "--jobs", "0", "--only", "orbit",
                 "--live", "--voxel-size", "0.02", "--dims", "160", "128", "160"]) == 0
    for n in ("orbit",):
        assert {"trajectory.txt", "mesh.ply", "config.yaml", "report.json"} <= {p.name for p in (out / n).iterdir()}
    assert not (out / "room").exists() and not (out / "handheld").exists()
    rep = json.loads((out / "orbit" / "report.json").read_text())
    assert rep["live"]["processed"] == N and rep["ate"]["rmse_cm"] < 2.0  # replay mode: every frame, in order
    if not (suite_dir / "bags" / "orbit_bag").is_dir():
        missing("rosbags is not installed (pip install -e '.[test]')")
    assert main(["batch", str(suite_dir / "bags"), "--out", str(out), "--jobs", "0", "--voxel-size", "0.02",
                 "--dims", "160", "128", "160"]) == 0  # a folder suite holding a ROS 2 bag
    bag = json.loads((out / "orbit_bag" / "report.json").read_text())
    assert bag["recording"]["format"] == "rosbag2" and bag["ate"]["rmse_cm"] == pytest.approx(rep["ate"]["rmse_cm"])
    with pytest.raises(ProfusionError, match="needs --ray"):
        from profusion_live.regress.runner import execute

        execute([], ship_data=True)
