"""pytest plugin: a regression suite as parametrised test cases, one per recording.

    pytest --profusion-suite suite.yaml --profusion-baseline baseline.json [--profusion-out out/regress]

Registered through the ``pytest11`` entry point when profusion-live is installed; from a checkout that is
not installed, enable it with ``pytest -p profusion_live.regress.pytest_plugin --profusion-suite ...``.
Each test replays its recording in the pytest process (the same runner as ``profusion regress``) and fails
with the regressed metrics named; a recording without a baseline entry is skipped with the reason. The
suite's cases are added to whatever else pytest collects (run them alone with ``pytest --profusion-suite S
-k NAME`` or from an empty folder). ``--profusion-update-baseline`` records the baseline instead.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import pytest


def pytest_addoption(parser: Any) -> None:
    g = parser.getgroup("profusion", "profusion_live regression suites")
    g.addoption("--profusion-suite", metavar="SUITE", help="folder of recordings or YAML manifest to run as tests")
    g.addoption("--profusion-baseline", metavar="FILE", help="baseline JSON (profusion regress --update-baseline)")
    g.addoption("--profusion-out", metavar="DIR", default=None, help="outputs (default: pytest's tmp folder)")
    g.addoption("--profusion-update-baseline", action="store_true", help="record the baseline from this run")


class RegressionFailure(Exception):
    pass


class RecordingItem(pytest.Item):
    def __init__(self, *, spec: Any, **kw: Any) -> None:
        super().__init__(**kw)
        self.spec = spec

    def runtest(self) -> None:
        from profusion_live.regress import RunOptions, Suite, run_suite
        from profusion_live.regress.report import failure_lines

        cfg = self.config
        base = cfg.getoption("--profusion-baseline")
        out = cfg.getoption("--profusion-out")
        if out:
            out_dir = Path(out)
        else:
            factory = getattr(cfg, "_tmp_path_factory", None)
            out_dir = (factory.mktemp("profusion-regress") if factory
                       else Path(tempfile.mkdtemp(prefix="profusion-regress-")))
        update = cfg.getoption("--profusion-update-baseline")
        parent: Any = self.parent
        suite = Suite(parent.name, Path(parent.suite_path), (self.spec,))
        run = run_suite(suite, Path(out_dir), baseline=base, options=RunOptions(jobs=0), reports=False,
                        update_baseline=bool(update and base))
        o = run.outcomes[0]
        self.user_properties.extend((c["metric"], c["value"]) for c in o["checks"])
        if o["status"] == "error":
            raise RegressionFailure(f"{o['name']} errored: {o.get('error')}\n{o.get('traceback', '')}")
        if o["status"] == "fail" and not update:
            raise RegressionFailure(f"{o['name']} regressed: " + "; ".join(failure_lines(o)))
        if o["status"] == "new" and not update:
            pytest.skip(f"{o['name']}: no baseline entry (run with --profusion-update-baseline)")

    def repr_failure(self, excinfo: Any, style: Any = None) -> Any:
        if isinstance(excinfo.value, RegressionFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo)

    def reportinfo(self) -> tuple[Any, int, str]:
        return self.spec.path, 0, f"profusion recording {self.spec.name}"


class SuiteCollector(pytest.Collector):
    def __init__(self, *, suite: Any, **kw: Any) -> None:
        super().__init__(**kw)
        self.suite_obj = suite
        self.suite_path = str(suite.source)

    def collect(self) -> list[RecordingItem]:
        return [RecordingItem.from_parent(self, name=r.name, spec=r) for r in self.suite_obj.recordings]


@pytest.hookimpl(tryfirst=True)  # before -k / -m deselect
def pytest_collection_modifyitems(session: Any, config: Any, items: list[Any]) -> None:
    path = config.getoption("--profusion-suite")
    if not path:
        return
    from profusion_live.regress import load_suite

    suite = load_suite(path)
    col = SuiteCollector.from_parent(session, name=suite.name, suite=suite)
    items.extend(col.collect())
