"""A minimal progress bar on stderr for long work (rendering, decoding many views)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable


def progress_bar(label: str, width: int = 30) -> Callable[[int, int], None]:
    """A callback ``(done, total)`` that draws ``label [#####.....] done/total eta`` on stderr.

    On a terminal it redraws one line; elsewhere (logs, CI) it prints at most ~10 lines.
    """
    start = time.monotonic()
    tty = sys.stderr.isatty()
    last_decile = [-1]

    def update(done: int, total: int) -> None:
        frac = done / total if total else 1.0
        elapsed = time.monotonic() - start
        eta = elapsed / done * (total - done) if done else 0.0
        bar = "#" * round(frac * width) + "." * (width - round(frac * width))
        line = f"{label} [{bar}] {done}/{total} {elapsed:5.1f}s eta {eta:4.1f}s"
        if tty:
            end = "\n" if done >= total else ""
            print(f"\r{line}", end=end, file=sys.stderr, flush=True)
        else:
            decile = int(frac * 10)
            if decile != last_decile[0] or done >= total:
                last_decile[0] = decile
                print(line, file=sys.stderr, flush=True)

    return update


def stage_progress() -> Callable[[str, int, int], None]:
    """A callback ``(stage, done, total)`` drawing one :func:`progress_bar` per named stage."""
    bars: dict[str, Callable[[int, int], None]] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if stage not in bars:
            bars[stage] = progress_bar(stage)
        bars[stage](done, total)

    return progress
