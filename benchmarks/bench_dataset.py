"""Synthetic datasets: scans per hour in this process (no Dask) and on local Dask clusters of
1 and 2 workers, the scaling efficiency, and Dask's per-task overhead over calling the scan
task directly.

Every run makes the same scans (``examples/dataset-small.json`` with more scans: 320×256
camera, Gray code, phase shift and triangular codecs, the bunny, spheres and boxes) through
``slscan dataset`` as a fresh process, as a user runs it. A run's time is ``summary.json``'s
``wall_seconds`` (from the spec loaded to the index written); the cluster's start-up is
reported apart and left out of the per-task overhead.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPEC = HERE.parent / "examples" / "dataset-small.json"


def _run(spec: Path, out: Path, *mode: str) -> dict:
    """One ``slscan dataset`` run; its summary with the sum of the tasks' own times added."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "slscan.pipeline.cli", "dataset", str(spec), "--out", str(out)]
    subprocess.run([*cmd, *mode], check=True, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "index.jsonl").read_text().splitlines()]
    summary["task_seconds"] = sum(r["seconds"] for r in rows)
    summary["cluster_seconds"] = (summary.get("cluster_startup_seconds") or 0.0) + (
        summary.get("cluster_shutdown_seconds") or 0.0
    )
    return summary


MODES = {
    "serial (this process, no Dask)": ("--serial",),
    "Dask, 1 local worker": ("--workers", "1"),
    "Dask, 2 local workers": ("--workers", "2"),
}


def run(quick: bool = False) -> list[str]:
    scans, repeats = (8, 1) if quick else (16, 3)
    out = HERE / "out" / "dataset"
    out.mkdir(parents=True, exist_ok=True)
    spec = out / "spec.json"
    spec.write_text(json.dumps({**json.loads(SPEC.read_text()), "scans": scans}))
    trials: dict[str, list[dict]] = {name: [] for name in MODES}
    for _ in range(repeats):  # interleaved, so that a slow spell of the machine hits all
        for k, (name, mode) in enumerate(MODES.items()):
            trials[name].append(_run(spec, out / f"run{k}", *mode))

    def med(name: str, key: str) -> float:
        return statistics.median(t[key] for t in trials[name])

    serial = med("serial (this process, no Dask)", "wall_seconds")
    serial_tasks = med("serial (this process, no Dask)", "task_seconds")
    one_net = med("Dask, 1 local worker", "wall_seconds") - med(
        "Dask, 1 local worker", "cluster_seconds"
    )
    lines = [
        "## Datasets on Dask (`slscan dataset`)",
        "",
        f"{scans} scans of `examples/dataset-small.json` (320×256 camera, 40–48 frames each, "
        f"{os.cpu_count()} cores), medians of {repeats} interleaved runs of each; "
        "`python benchmarks/run.py --only dataset`. Wall: from the spec loaded to the index "
        "written, the cluster's start-up (workers importing slscan and Mitsuba) and shut-down "
        "included. Dask overhead per task: (wall − start-up − shut-down − serial wall) / "
        "scans, as a share of the serial time per scan; it splits into scheduling (wall − "
        "start-up − shut-down − the tasks' own time) and the tasks running slower inside a "
        "worker than in one process.",
        "",
        "| run | wall | cluster start-up + shut-down | scans/hour | per-scan median | "
        "efficiency | Dask overhead per task (scheduling; task in a worker) | driver CPU "
        "(scheduler, nannies; serial: the scans) | peak RSS per worker |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in MODES:
        wall, cluster = med(name, "wall_seconds"), med(name, "cluster_seconds")
        tasks = med(name, "task_seconds")
        workers = trials[name][0]["workers"]
        efficiency = overhead = ""
        if workers != "serial" and workers > 1:
            efficiency = f"{one_net / (wall - cluster) / workers:.0%}"
        if workers == 1:
            per_task = (wall - cluster - serial) / scans
            scheduling = (wall - cluster - tasks) / scans
            slower = (tasks - serial_tasks) / scans
            per_scan = serial / scans
            overhead = (
                f"{per_task * 1000:+.0f} ms ({per_task / per_scan:+.1%}; "
                f"{scheduling * 1000:+.0f} ms, {slower * 1000:+.0f} ms)"
            )
        lines.append(
            f"| {name} | {wall:.1f} s | {cluster:.1f} s | {3600 * scans / wall:.0f} | "
            f"{med(name, 'median_scan_seconds'):.2f} s | {efficiency} | {overhead} | "
            f"{med(name, 'driver_cpu_seconds'):.1f} s | "
            f"{max(t['peak_rss_mb'] for t in trials[name]):.0f} MB |"
        )
    lines.append("")
    lines.append(
        "Efficiency: the 1-worker time (without start-up and shut-down) over the N-worker "
        "time × N. Driver CPU: the CPU time of the `slscan dataset` process, which holds the "
        "scheduler and the nannies of a local cluster: on 2 cores it competes with a worker "
        "that renders with 2 threads. Each scan's files are identical in all three runs "
        "(tests/test_dataset.py)."
    )
    return lines


if __name__ == "__main__":
    print("\n".join(run(quick="--quick" in sys.argv)))
