"""What each Dask worker of a dataset run sets up once (imports ``distributed``, so only the
dataset job imports this module)."""

from __future__ import annotations

from typing import Any

from distributed import WorkerPlugin


class PrepareWorker(WorkerPlugin):
    """Sets the worker's memory allocator up for scans (:func:`tune_malloc`), and imports
    pymeshlab, the scan task and Mitsuba on its main thread, before any task runs (so the
    imports count as the cluster's start-up, once per worker, not as a task's time).

    pymeshlab 2025.7, first imported on another thread (a Dask worker runs its tasks on
    such threads), corrupts the heap: the worker aborts when it exits with
    ``malloc_consolidate(): unaligned fastbin chunk detected``. Imported on the main thread
    first, it is then safe on any thread. ``setup`` runs on the worker's main thread.
    """

    name = "slscan-prepare-worker"

    def setup(self, worker: Any) -> None:
        import pymeshlab  # noqa: F401

        from ..simulate.variant import mitsuba
        from . import jobs  # noqa: F401
        from .dataset_scan import tune_malloc

        tune_malloc()
        mitsuba()
