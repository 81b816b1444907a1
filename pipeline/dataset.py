"""Synthetic scan datasets on Dask: every scan of a spec, each a task writing its own capture
folder, on a local cluster, any Dask cluster by its scheduler address, or in this process.

Layout of a dataset folder::

    DIR/dataset.json       the spec (defaults filled in), its digest, the number of scans
    DIR/scan_0000/ ...     one capture folder per scan (frames, rig.yml, ground_truth.npz,
                           correspondence.npz, rangemap.npz, scan.ply — as the spec keeps)
                           and its record scan.json, written last
    DIR/index.jsonl        one row per scan: id, seed, drawn parameters, status, timing, sizes
    DIR/summary.json       counts, timing, scans per hour, peak memory per worker

Fault tolerance: a scan that raises anything but :class:`ScanFailed` (a worker killed, out of
memory, a disk error) is submitted again, at most ``retries`` times, then recorded as failed
with its error while the rest go on; Dask itself moves a dead worker's tasks to another worker.
A scan is done only when its ``scan.json`` says so, so a driver killed at any moment loses no
finished scan, and ``resume`` renders only what is missing (an unfinished capture continues
from its last frame). The scans' plans depend only on the spec, so the files are the same
whichever worker makes a scan, in whatever order.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..acquisition.capture_folder import atomic_write_bytes
from ..errors import SlscanError
from .dataset_scan import (
    ScanFailed,
    is_done,
    plan_scan,
    read_record,
    run_scan,
    scan_name,
    scan_record,
    tune_malloc,
    write_json,
    write_record,
)
from .dataset_spec import DatasetSpec, DatasetSpecError

DATASET_FILE = "dataset.json"
INDEX_FILE = "index.jsonl"
SUMMARY_FILE = "summary.json"
FORMAT = "slscan-dataset"

# Local workers run one long, compute-bound task at a time. Dask's statistical profiler (a
# stack sample every 10 ms), its 20 ms event-loop tick and its 100 ms memory monitor take the
# GIL from the task often enough to show: 16 scans took 23.3–24.2 s of task time in a worker
# with the monitors' defaults, 22.2 s with them at 1–2 s, 22.1 s in one plain process.
WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "200ms",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}

Log = Callable[[str], None]
Progress = Callable[[int, int], None]


class DatasetError(SlscanError):
    """A dataset folder or cluster that cannot be used; the message says what to do."""


def prepare_folder(spec: DatasetSpec, out: Path, resume: bool) -> None:
    """Create ``out`` for ``spec`` or check that it holds this spec's dataset (resume)."""
    if out.exists() and not out.is_dir():
        raise DatasetError(f"--out {out} is a file; give a folder for the dataset")
    marker = out / DATASET_FILE
    if marker.is_file():
        try:
            old = json.loads(marker.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise DatasetError(f"{marker} is not valid JSON: is this a dataset folder?") from None
        if not resume:
            raise DatasetError(
                f"{out} already holds a dataset; pass --resume to finish it, or choose another "
                "folder"
            )
        if not isinstance(old, dict) or old.get("digest") != spec.digest:
            raise DatasetError(
                f"cannot resume {out}: it was made from another spec (the spec's contents "
                "differ); resume with the same spec, or choose another folder"
            )
        return
    if out.is_dir() and any(out.iterdir()):
        raise DatasetError(
            f"--out {out} is not empty and holds no dataset; choose an empty or new folder"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(
            marker,
            {
                "format": FORMAT,
                "format_version": 1,
                "scans": spec.scans,
                "digest": spec.digest,
                "spec": spec.raw,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            },
        )
    except OSError as exc:
        raise DatasetError(f"cannot write the dataset to {out}: {exc.strerror}") from None


class _Index:
    """``index.jsonl``: rows appended as scans finish (a killed driver keeps them), then
    rewritten in scan order at the end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fh = open(path, "a")

    def add(self, row: dict[str, Any]) -> None:
        self.fh.write(json.dumps(row, sort_keys=True) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def rewrite(self, rows: list[dict[str, Any]]) -> None:
        self.fh.close()
        lines = [
            json.dumps(row, sort_keys=True) + "\n" for row in sorted(rows, key=lambda r: r["id"])
        ]
        atomic_write_bytes(self.path, "".join(lines).encode())


def _failed_record(plan: dict[str, Any], folder: Path, error: str, attempts: int) -> dict:
    record = scan_record(plan, folder) | {"status": "failed", "error": error, "attempts": attempts}
    if folder.is_dir():
        write_record(folder, record)
    return record


def _settle(plan, folder: Path, exc: BaseException, attempt: int, retries: int, log: Log):
    """The record of a scan whose ``attempt`` raised ``exc``, or None to try it again: a
    :class:`ScanFailed` scan has failed for good (it wrote its record); anything else is
    tried again up to ``retries`` times, then recorded as failed."""
    if isinstance(exc, ScanFailed):
        record = read_record(folder) or _failed_record(plan, folder, str(exc), attempt)
        log(f"{folder.name} failed: {record.get('error')}")
        return record
    if attempt <= retries:
        log(f"{folder.name}: {exc!r}; trying again ({attempt}/{retries})")
        return None
    log(f"{folder.name} failed after {attempt} attempts: {exc!r}")
    return _failed_record(plan, folder, repr(exc), attempt)


def generate_dataset(
    spec: DatasetSpec,
    out: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    serial: bool = False,
    resume: bool = False,
    retries: int = 2,
    memory_limit: str = "4GiB",
    progress: Progress | None = None,
    log: Log | None = None,
) -> dict[str, Any]:
    """Make every scan of ``spec`` under ``out``; returns the summary (also ``summary.json``).

    Args:
        workers: local cluster size (default: one worker per two cores, at least one).
        scheduler: a running Dask scheduler's address (``tcp://host:8786``) or scheduler file;
            its workers must see ``out`` and the spec's meshes at the same paths.
        serial: make the scans in this process, without Dask.
        resume: finish a dataset started in ``out`` with the same spec.
        retries: how often a scan that failed for a reason other than its parameters is tried
            again (a killed worker, out of memory).
        memory_limit: per local worker; Dask restarts a worker that exceeds it.
    """
    if retries < 0:
        raise DatasetError(f"--retries must be >= 0, got {retries}")
    if workers is not None and workers < 1:
        raise DatasetError(f"--workers must be at least 1, got {workers}")
    if sum([workers is not None, scheduler is not None, serial]) > 1:
        raise DatasetError("give one of --workers N, --scheduler ADDRESS and --serial")
    log = log or (lambda message: None)
    out = Path(out).resolve()
    prepare_folder(spec, out, resume)
    start = time.monotonic()
    cpu_start = _cpu_seconds()
    plans = [plan_scan(spec, i) for i in range(spec.scans)]
    folders = [out / scan_name(i, spec.scans) for i in range(spec.scans)]
    records: dict[int, dict[str, Any]] = {}
    for i, (plan, folder) in enumerate(zip(plans, folders, strict=True)):
        record = read_record(folder)
        if is_done(record, plan):
            records[i] = record
    todo = [i for i in range(spec.scans) if i not in records]
    if records:
        log(f"{len(records)} of {spec.scans} scans already done; making the other {len(todo)}")
    index = _Index(out / INDEX_FILE)
    done = [len(records)]

    def finished(i: int, record: dict[str, Any]) -> None:
        records[i] = record
        index.add(record)
        done[0] += 1
        if progress is not None:
            progress(done[0], spec.scans)

    if progress is not None:
        progress(done[0], spec.scans)
    cluster = {"workers": 1, "startup_seconds": 0.0, "shutdown_seconds": 0.0}
    try:
        if todo and serial:
            _run_serial(plans, folders, todo, retries, finished, log)
        elif todo:
            cluster = _run_dask(
                plans, folders, todo, retries, finished, log, workers, scheduler, memory_limit
            )
    finally:
        index.rewrite(list(records.values()))
    cluster["driver_cpu_seconds"] = round(_cpu_seconds() - cpu_start, 2)
    return _summarise(spec, out, records, time.monotonic() - start, len(todo), cluster, serial)


def _cpu_seconds() -> float:
    """CPU time of this process so far (with a local cluster: the driver, the scheduler and
    the nannies, which share this process; the workers are apart)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _run_serial(plans, folders, todo, retries, finished, log) -> None:
    tune_malloc()
    for i in todo:
        record, attempt = None, 0
        while record is None:
            attempt += 1
            try:
                record = run_scan(plans[i], folders[i])
            except (ScanFailed, OSError, MemoryError, RuntimeError) as exc:
                record = _settle(plans[i], folders[i], exc, attempt, retries, log)
        record["attempts"] = attempt
        finished(i, record)


def _run_dask(
    plans, folders, todo, retries, finished, log, workers, scheduler, memory_limit
) -> dict[str, Any]:
    """Make the scans on Dask; returns the number of workers and the seconds it took to
    start (or reach) the cluster."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:  # pragma: no cover - a runtime dependency
        raise DatasetError(
            "datasets need dask[distributed]: pip install 'dask[distributed]'"
        ) from None

    started = time.monotonic()
    cluster = None
    if scheduler is not None:
        kwargs = (
            {"scheduler_file": scheduler} if Path(scheduler).is_file() else {"address": scheduler}
        )
        try:
            client = Client(timeout="20s", **kwargs)
        except (OSError, TimeoutError) as exc:
            raise DatasetError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
        threads = None
    else:
        import dask

        cores = os.cpu_count() or 1
        n = workers or max(1, cores // 2)
        threads = max(1, cores // n)
        # The nanny's default environment pins BLAS to one thread and sets a malloc trim
        # threshold (see tune_malloc); a worker here has `threads` cores to itself.
        environ = {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        config = {**WORKER_CONFIG, "distributed.nanny.pre-spawn-environ": environ}
        with dask.config.set(config):
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                memory_limit=memory_limit,
                dashboard_address=":0",
                silence_logs=logging.ERROR,
            )
        client = Client(cluster)
    try:
        if not client.scheduler_info()["workers"]:
            log("waiting for a worker to join the scheduler …")
            try:
                client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                raise DatasetError(
                    f"no worker joined the Dask scheduler {scheduler} in 60 s: start workers "
                    f"with dask worker {scheduler}"
                ) from None
        from .dataset_worker import PrepareWorker

        client.register_plugin(PrepareWorker())  # workers that join later run it too
        n_workers = len(client.scheduler_info()["workers"])
        startup = time.monotonic() - started
        link = client.dashboard_link if _has_dashboard() else None
        log(
            f"Dask: {n_workers} worker(s) at {client.scheduler.address}"
            + (f"; dashboard {link}" if link else "")
        )
        attempts = dict.fromkeys(todo, 0)

        def submit(i: int):
            attempts[i] += 1
            future = client.submit(
                run_scan,
                plans[i],
                str(folders[i]),
                threads,
                key=f"{folders[i].name}-{plans[i]['digest'][:8]}-try{attempts[i]}",
                pure=False,
            )
            keys[future.key] = i
            return future

        keys: dict[str, int] = {}
        pending = as_completed([submit(i) for i in todo])
        for future in pending:
            i = keys.pop(future.key)
            if future.status == "finished":
                record = future.result()
            else:
                exc = future.exception()
                record = _settle(plans[i], folders[i], exc, attempts[i], retries, log)
                if record is None:
                    pending.add(submit(i))
                    continue
            record["attempts"] = attempts[i]
            finished(i, record)
    finally:
        closing = time.monotonic()
        client.close()
        if cluster is not None:
            cluster.close()
    return {
        "workers": n_workers,
        "startup_seconds": round(startup, 2),
        "shutdown_seconds": round(time.monotonic() - closing, 2),
    }


def _has_dashboard() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


def _summarise(
    spec: DatasetSpec,
    out: Path,
    records: dict[int, dict[str, Any]],
    wall: float,
    made: int,
    cluster: dict[str, Any],
    serial: bool,
) -> dict[str, Any]:
    ok = [r for r in records.values() if r.get("status") == "ok"]
    failed = sorted(i for i, r in records.items() if r.get("status") != "ok")
    missing = sorted(set(range(spec.scans)) - set(records))
    seconds = [r["seconds"] for r in ok if "seconds" in r]
    summary = {
        "scans": spec.scans,
        "ok": len(ok),
        "failed": len(failed),
        "failed_ids": failed,
        "missing_ids": missing,
        "made_now": made,
        "wall_seconds": round(wall, 2),
        "scans_per_hour": round(3600 * made / wall, 1) if made and wall > 0 else None,
        "median_scan_seconds": round(float(np.median(seconds)), 3) if seconds else None,
        "bytes": sum(r.get("bytes", 0) for r in ok),
        "peak_rss_mb": max((r.get("peak_rss_mb", 0) for r in ok), default=None),
        "workers": "serial" if serial else cluster["workers"],
        "cluster_startup_seconds": None if serial else cluster["startup_seconds"],
        "cluster_shutdown_seconds": None if serial else cluster["shutdown_seconds"],
        "driver_cpu_seconds": cluster["driver_cpu_seconds"],
        "median_point_error_mm": _median([r.get("point_error_mm_median") for r in ok]),
        "median_coverage": _median([r.get("coverage") for r in ok]),
    }
    write_json(out / SUMMARY_FILE, summary)
    return summary


def _median(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.median(v)), 5) if v else None


def load_spec(path: str | Path) -> DatasetSpec:
    """:meth:`DatasetSpec.load`, for the CLI."""
    return DatasetSpec.load(path)


__all__ = ["DatasetError", "DatasetSpec", "DatasetSpecError", "generate_dataset", "load_spec"]
