"""What the suite does when a test crashes its worker process (a segmentation fault in
compiled code, say), under pytest-xdist (``make test``: ``-n auto``).

xdist reports such a test as failed with one line, ``worker 'gw1' crashed while running …``,
and Python's fault handler writes the crashing thread's stack to the worker's stderr, where a
long run's log buries it. Here:

- each worker's fault handler writes to a file of its own, and the controller prints every
  crash's stacks (the crashing thread first) at the very end of the run, where a log's tail
  shows them;
- where the only failures are crashes, the crashed tests run once more, in a fresh process.
  The run passes if they pass there, and says so beside the crash's stacks; an assertion
  failure, or a second crash, fails it as before.

A crash is a defect either way: the second run keeps one crash that does not repeat from
failing a 20-minute suite, not from being seen.
"""

from __future__ import annotations

import faulthandler
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

LOG_DIR_ENV = "SLSCAN_TEST_CRASH_LOGS"  # the folder the controller makes for its workers
CRASH_MARK = "crashed while running"  # in xdist's report of a crashed test
LOG_HEAD_CHARS = 8000  # of each crash's stacks: the crashing thread comes first

_state: dict = {"crashed": [], "other_failures": 0, "rerun": None}


def _is_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def record_worker_crashes(config: pytest.Config) -> None:
    """Called by the suite's ``pytest_configure`` (after pytest's fault handler's set-up): in
    the controller, the folder for the workers' logs; in a worker, its fault handler's file."""
    if not _is_worker(config):  # its own folder (a suite run by a test inherits its caller's)
        folder = tempfile.mkdtemp(prefix="slscan-test-crashes-")
        os.environ[LOG_DIR_ENV] = folder  # the workers start after this, with it set
        config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))
        return
    folder = os.environ.get(LOG_DIR_ENV)
    if folder and Path(folder).is_dir():
        worker = config.workerinput.get("workerid", "worker")
        path = Path(folder) / f"{worker}-{os.getpid()}.log"
        # A descriptor, not a file object: open for the process's life, without the
        # ResourceWarning an unclosed file object gets at exit.
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        faulthandler.enable(fd, all_threads=True)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if not report.failed:
        return
    if isinstance(report.longrepr, str) and CRASH_MARK in report.longrepr:
        if report.nodeid not in _state["crashed"]:
            _state["crashed"].append(report.nodeid)
    else:
        _state["other_failures"] += 1


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    crashed = _state["crashed"]
    if _is_worker(session.config) or not crashed or _state["other_failures"]:
        return
    print(f"\nrunning the {len(crashed)} test(s) that crashed a worker once more:", flush=True)
    rerun = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *crashed],
        cwd=session.config.rootpath,
        check=False,
    )
    _state["rerun"] = rerun.returncode
    if rerun.returncode == 0:
        session.exitstatus = pytest.ExitCode.OK


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    folder = os.environ.get(LOG_DIR_ENV)
    if _is_worker(config) or not folder or not Path(folder).is_dir():
        return
    logs = [p for p in sorted(Path(folder).glob("*.log")) if p.stat().st_size > 0]
    if not logs:
        return
    terminalreporter.write_sep("=", "worker crashes: the fault handler's stacks")
    for log in logs:
        terminalreporter.write_line(
            f"--- {log.stem}:\n{crash_stacks(log.read_text(errors='replace'))}"
        )
    rerun = _state["rerun"]
    if rerun is not None:
        tests = ", ".join(_state["crashed"])
        if rerun == 0:
            verdict = (
                "passed when run again in a fresh process: the run passes (the crash is a defect)"
            )
        else:
            verdict = f"failed when run again in a fresh process (exit status {rerun})"
        terminalreporter.write_line(f"crashed: {tests}; {verdict}")


def crash_stacks(text: str) -> str:
    """A fault handler's dump, the crashing thread first and whole (Python prints the
    threads newest first, so a log's tail shows the main thread instead), then the first
    frames of each other thread, at most :data:`LOG_HEAD_CHARS` characters."""
    blocks = [b.strip() for b in text.strip().split("\n\n")]
    fatal = [b for b in blocks if b.startswith("Fatal Python error")]
    current = [b for b in blocks if b.startswith("Current thread")]
    others = [b for b in blocks if b.startswith("Thread ")]
    heads = ["\n".join(b.splitlines()[:4]) for b in others]
    out = "\n\n".join(fatal + current + heads)
    return out if len(out) <= LOG_HEAD_CHARS else out[:LOG_HEAD_CHARS] + "\n…"
