"""Timing harness for benchmarks: medians over repeated runs, ratios, a Markdown table."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class Row:
    """One measured line: ``seconds`` is the median of ``runs`` timings."""

    group: str
    name: str
    seconds: float
    runs: int
    baseline: str | None = None
    note: str = ""
    ratio: float | None = field(default=None)


def median_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def fill_ratios(rows: list[Row]) -> None:
    """``ratio`` = row time / its baseline row's time (same group), >1 means slower."""
    by_name = {(r.group, r.name): r for r in rows}
    for r in rows:
        if r.baseline is not None and (r.group, r.baseline) in by_name:
            r.ratio = r.seconds / by_name[(r.group, r.baseline)].seconds


def markdown(rows: list[Row], header: str) -> str:
    lines = [
        header,
        "",
        "| group | measurement | median | runs | ratio | notes |",
        "|---|---|---:|---:|---:|---|",
    ]
    for r in rows:
        ratio = f"{r.ratio:.2f}× {r.baseline}" if r.ratio is not None else ""
        t = f"{r.seconds * 1000:.1f} ms" if r.seconds < 1 else f"{r.seconds:.2f} s"
        lines.append(f"| {r.group} | {r.name} | {t} | {r.runs} | {ratio} | {r.note} |")
    return "\n".join(lines) + "\n"
