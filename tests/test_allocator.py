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
