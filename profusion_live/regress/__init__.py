"""Recordings as regression tests: ``profusion regress SUITE --baseline baseline.json``.

A suite (:mod:`.suite`: a folder of recordings or a YAML manifest) is replayed recording by recording
(:mod:`.runner`: in this process, in local worker processes or on Ray), each run is measured and judged
against the baseline (:mod:`.metrics`, :mod:`.baseline`), and the verdicts are written as JUnit XML,
Markdown and an HTML page (:mod:`.report`). :mod:`.pytest_plugin` turns a suite into pytest test cases.
"""
from profusion_live.regress.core import RunOptions, SuiteRun, run_suite
from profusion_live.regress.suite import RecordingSpec, Suite, SuiteError, load_suite

__all__ = ["RecordingSpec", "RunOptions", "Suite", "SuiteError", "SuiteRun", "load_suite", "run_suite"]
