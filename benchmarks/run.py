"""Run the benchmarks and write ``benchmarks/RESULTS.md`` (``make bench``).

Usage: ``python benchmarks/run.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_accuracy  # noqa: E402
import bench_acquisition  # noqa: E402
import bench_calibration  # noqa: E402
import bench_dataset  # noqa: E402
import bench_decode  # noqa: E402
import bench_merge  # noqa: E402
import bench_registration  # noqa: E402
import bench_render  # noqa: E402
import bench_speed  # noqa: E402
import bench_triangulate  # noqa: E402
from harness import fill_ratios, markdown  # noqa: E402

# Timing benchmarks return rows of a shared table; accuracy benchmarks return Markdown lines.
BENCHMARKS = {
    "render": bench_render,
    "speed": bench_speed,
    "decode": bench_decode,
    "triangulate": bench_triangulate,
    "accuracy": bench_accuracy,
    "calibration": bench_calibration,
    "registration": bench_registration,
    "merge": bench_merge,
    "dataset": bench_dataset,
    "acquisition": bench_acquisition,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller settings")
    parser.add_argument("--only", choices=sorted(BENCHMARKS), nargs="*")
    args = parser.parse_args()
    shutil.rmtree(HERE / "out", ignore_errors=True)
    # As the command line does: freed arrays' pages reused, not faulted in again (see
    # slscan.allocator; the library's and its peers' rows alike, all in this process).
    from slscan.allocator import reuse_freed_memory

    reuse_freed_memory()
    rows, sections = [], []
    for name in args.only or BENCHMARKS:
        print(f"benchmark {name} ...", file=sys.stderr, flush=True)
        result = BENCHMARKS[name].run(quick=args.quick)
        if result and isinstance(result[0], str):
            sections.append("\n".join(result) + "\n")
        else:
            rows += result
    fill_ratios(rows)
    header = (
        "# slscan benchmarks\n\n"
        f"Measured {time.strftime('%Y-%m-%d')} on {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; medians of repeated runs; `python benchmarks/"
        f"run.py{' --quick' if args.quick else ''}`. Ratios divide a row's time by the named "
        "row's time (above 1: slower)."
    )
    table = markdown(rows, header) if rows else header + "\n"
    text = table + "".join("\n" + sec for sec in sections)
    # A partial run (--only) writes its own file and leaves the full table as it is.
    name = "RESULTS.md" if not args.only else f"RESULTS-{'-'.join(args.only)}.md"
    (HERE / name).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
