"""Ctrl-C while a compiled kernel runs: one clean KeyboardInterrupt after it returns (Numba
alone fails with a SystemError for kernels that return tuples, and a long precompute could
crash the process), and the command line's one ``interrupted`` line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from slscan.compiled import deferring_interrupts

numba = pytest.importorskip("numba")


@numba.njit(parallel=True)
def _slow_pair(n):  # pragma: no cover - compiled
    out = np.empty(n)
    for i in numba.prange(n):
        total = 0.0
        for j in range(400):
            total += np.sqrt(i + j)
        out[i] = total
    return out, out


def test_ctrl_c_during_a_kernel_is_raised_when_it_returns():
    kernel = deferring_interrupts(_slow_pair)
    kernel(10)  # compiled before the clock starts
    start = time.perf_counter()
    kernel(3_000_000)
    alone = time.perf_counter() - start  # about a second
    # What the test needs of its process: Python's own handler, the signal not blocked.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    # Ctrl-C from outside, 50 ms into the kernel: a thread of this process could not send it
    # then (the kernel holds the GIL), only once the kernel had returned, a race with it. The
    # kernel starts once the sender runs, so that a slow process start cannot delay it.
    sender = subprocess.Popen(
        ["sh", "-c", f"echo ready; sleep 0.05; kill -INT {os.getpid()}"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert sender.stdout.readline() == "ready\n"
    slept = []
    start = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        kernel(3_000_000)
        slept.append(True)
        time.sleep(5)  # (had the kernel been quicker, the signal would land here)
    sender.wait(timeout=10)
    sender.stdout.close()
    assert not slept  # raised by the kernel's call: once it had run to its end
    assert time.perf_counter() - start > 0.5 * alone
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert kernel.kernel is _slow_pair


def test_ctrl_c_in_the_precompute_of_slscan_simulate(tmp_path):
    """Interrupted just after its Mitsuba passes (while the transport matrix is assembled),
    ``slscan simulate`` says ``interrupted`` in one line, exit 130, and leaves no stub."""
    out = tmp_path / "cap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slscan.pipeline.cli", "simulate", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "9/9" in line:
            proc.send_signal(signal.SIGINT)
            break
    err = "".join(lines) + proc.stderr.read()
    assert proc.wait(timeout=120) == 130, err
    assert err.strip().splitlines()[-1] == "slscan: error: interrupted", err
    assert "Traceback" not in err
    assert not out.exists()
