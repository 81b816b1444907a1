"""Freed memory reused by the next arrays (:mod:`slscan.allocator`), in a process of its own."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import resource
import numpy as np
from slscan.allocator import reuse_freed_memory

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):  # as a decode does: full-size arrays written, then freed
        arrays = [np.ones(1 << 20) for _ in range(6)]  # 8 MB each
        del arrays
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

default = faults()
assert reuse_freed_memory()
faults()  # the first round after it takes the pages once
print(default, faults())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_arrays_are_reused_without_page_faults():
    """After :func:`reuse_freed_memory`, 30 arrays of 8 MB written and freed in turn take
    (almost) no page faults: the pages of the first round are used again. With glibc's
    defaults the same rounds fault pages in again (reported, not asserted: it depends on the
    machine's huge pages)."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True
    )
    default, reused = map(int, out.stdout.split())
    print(f"page faults for 30 × 8 MB: {default} with glibc's defaults, {reused} reused")
    assert reused <= 100  # 30 × 2048 pages of 4 KB without reuse


THREADS_PROBE = """
import resource, threading
import numpy as np
from slscan.allocator import reuse_freed_memory

assert reuse_freed_memory()

def resident_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20

def on_a_thread():  # as the frame readers and the frame-order check do
    arrays = [np.ones(1 << 19) for _ in range(10)]  # 4 MB each, written
    del arrays

start = resident_mb()
worker = threading.Thread(target=on_a_thread)
worker.start()
worker.join()
arrays = [np.ones(1 << 19) for _ in range(10)]  # the same 40 MB again, on the main thread
print(start, resident_mb())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_memory_freed_on_another_thread_is_reused():
    """After :func:`reuse_freed_memory`, 40 MB freed on a second thread are reused by the
    main thread's next 40 MB (one malloc arena for all threads): the process grows by 40 MB,
    not 80 MB as with an arena per thread, which keeps what its thread freed."""
    out = subprocess.run(
        [sys.executable, "-c", THREADS_PROBE], capture_output=True, text=True, timeout=120,
        check=True,
    )  # fmt: skip
    start, end = map(float, out.stdout.split())
    assert 38 <= end - start <= 55, (start, end)
