"""Freed memory kept for the next array: how slscan's processes avoid paying for fresh pages
in every decode.

A decode allocates and frees tens of full-size arrays (1–5 MB each at 1.3 MP). With glibc's
defaults, freed blocks beyond a few MB go back to the kernel, and the next array of that size
takes one page fault per 4 KB page as it is first written: some 14 000 faults per sub-pixel
Gray decode. Each costs 0.2 µs on bare metal and up to 5 µs in a virtual machine whose
host reclaims freed memory (this project's 2-core test machine), where they were a quarter to
a third of a decode's time. :func:`reuse_freed_memory` has blocks up to 32 MB (glibc's
largest threshold) allocated from the heap and up to ``retain`` bytes of freed heap kept, so
the next decode writes pages it already owns: no faults after the first. Peak resident
memory does not grow (it is set by what is live at once); the process simply does not shrink
below it until it ends. The threads share one arena of the heap (glibc gives each thread its
own): memory freed on the frame readers' and the frame-order check's threads is then reused
by the decode on the main thread, where an arena of their own kept it (6 MB of the 1.3 MP
decode command's peak).

The command line does this for its own process. A program that decodes in a loop (a live
scanner, a dataset worker) may call it once; a library import changes nothing by itself.
"""

from __future__ import annotations

import ctypes

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
_MMAP_THRESHOLD_MAX = 32 << 20  # the largest glibc accepts on 64-bit systems

_done = False


def reuse_freed_memory(retain: int = 1 << 30) -> bool:
    """Keep up to ``retain`` bytes of freed memory for reuse (see the module's doc), in this
    process, from now on. Returns whether the allocator took the settings (False where the C
    library is not glibc: nothing changes)."""
    global _done
    if _done:
        return True
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the process runs on
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    retain = min(int(retain), 2**31 - 1)
    _done = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)) and bool(
        mallopt(_M_TRIM_THRESHOLD, retain)
    )
    if _done:  # (before threads start: the arenas of threads already running stay)
        mallopt(_M_ARENA_MAX, 1)
    return _done
