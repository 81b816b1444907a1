"""The suite's handling of a test that crashes its worker (:mod:`worker_crashes`): the
crashing thread's stack printed at the end, one rerun in a fresh process, and a run that
still fails where the crash repeats or a test fails otherwise."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

CONFTEST = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
import pytest
from worker_crashes import (
    pytest_runtest_logreport, pytest_sessionfinish, pytest_terminal_summary,
    record_worker_crashes,
)

@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    record_worker_crashes(config)
"""

TESTS = """
import ctypes
from pathlib import Path

def test_fine():
    assert True

def test_crashes():
    flag = Path(__file__).with_name("crashed_once")
    if {always} or not flag.exists():
        flag.write_text("")
        ctypes.string_at(0)  # a segmentation fault

def test_fails():
    assert {fails} is False
"""


def _run(folder: Path, always: bool, fails: bool) -> subprocess.CompletedProcess:
    folder.mkdir()
    (folder / "conftest.py").write_text(CONFTEST)
    (folder / "test_crash.py").write_text(TESTS.format(always=always, fails=fails))
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-n", "1", "-p", "no:cacheprovider", "."],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize(
    ("always", "fails", "status", "verdict"),
    [
        (False, False, 0, "passed when run again in a fresh process"),
        (True, False, 1, "failed when run again in a fresh process"),
        (False, True, 1, None),  # another failure: no rerun, the run fails
    ],
)
def test_a_crashed_worker_shows_its_stack_and_reruns_once(tmp_path, always, fails, status, verdict):
    run = _run(tmp_path / "suite", always, fails)
    out = run.stdout
    assert run.returncode == status, out[-3000:]
    assert "crashed while running 'test_crash.py::test_crashes'" in out
    # The crashing thread's stack, at the end of the log, with the test's own frame.
    summary = out[out.index("worker crashes: the fault handler's stacks") :]
    assert "Fatal Python error: Segmentation fault" in summary
    current = summary[summary.index("Current thread") :]
    assert 'test_crash.py", line 12 in test_crashes' in current.splitlines()[2]
    if verdict is None:
        assert "run again" not in out
    else:
        assert f"crashed: test_crash.py::test_crashes; {verdict}" in summary
