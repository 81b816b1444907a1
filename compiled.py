"""How slscan runs its compiled (Numba) kernels: whether they run at all, and Ctrl-C while
they do.

Every kernel has a NumPy reference path; :func:`use_compiled` picks the kernel where Numba
imported it and ``SLSCAN_NO_NUMBA`` is unset (the tests run both and hold them equal).

Numba's parallel kernels do not stop for signals, and a SIGINT that arrives while one runs
is handled as the call returns, in the middle of boxing its result: a kernel that returns a
tuple then fails with ``SystemError: … returned a result with an exception set`` (and, in a
long precompute, can crash the process). Entry points wrapped by
:func:`deferring_interrupts` record the signal instead and raise :class:`KeyboardInterrupt`
once the kernel is done (a second or two at most), so the command line ends with its one
``interrupted`` line and keeps what it wrote.
"""

from __future__ import annotations

import atexit
import functools
import importlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

# The modules of compiled kernels (names relative to the package), built ahead of time by
# slscan.build_kernels; a kernel's helpers come from these modules only.
KERNEL_MODULES = (
    "decode.gray_kernel",
    "decode.noise_kernel",
    "decode.frame_order_kernel",
    "decode.correspondence_kernel",
    "decode.phase_kernel",
    "decode.triangular_kernel",
    "decode.debruijn_kernel",
    "triangulate.triangulation_kernel",
    "triangulate.grid_kernel",
)

_prefer_ahead = False  # set by the command line: see prefer_ahead_of_time


def prefer_ahead_of_time() -> None:
    """In this process, run the kernels compiled ahead of time (:mod:`slscan.compiled_ahead`)
    where they are built and current, instead of Numba's: a short command then never pays
    Numba's start-up (1.9 s of CPU). Called by the command line before it imports a decoder;
    ``SLSCAN_NO_AOT=1`` keeps Numba's kernels."""
    global _prefer_ahead
    _prefer_ahead = not os.environ.get("SLSCAN_NO_AOT")


def prefers_ahead_of_time() -> bool:
    """Whether this process runs the kernels built ahead of time (where they are built)."""
    if not _prefer_ahead:
        return False
    from .compiled_ahead import ahead_of_time_module

    return ahead_of_time_module(KERNEL_MODULES[0]) is not None


def runs_ahead_of_time() -> bool:
    """Whether the next kernel call runs a build made ahead of time: preferred, built, and
    Numba not started (then its parallel kernels run). Those builds run on one thread and
    release the GIL, so independent work may run beside them on a second thread."""
    return "numba" not in sys.modules and prefers_ahead_of_time()


def kernels(module: str) -> Any | None:
    """The compiled kernels of ``slscan.<module>`` (one of :data:`KERNEL_MODULES`): the
    build made ahead of time where :func:`prefer_ahead_of_time` asked for it and it is
    current, else the Numba module itself; None where neither is available (no Numba)."""
    if _prefer_ahead:
        from .compiled_ahead import ahead_of_time_module

        ahead = ahead_of_time_module(module)
        if ahead is not None:
            return ahead
    try:
        return importlib.import_module(f"{__package__}.{module}")
    except ImportError:  # pragma: no cover - depends on the environment
        return None


def kernel(module: str, name: str) -> Any | None:
    """One kernel of :func:`kernels` (None where no compiled kernels are available)."""
    found = kernels(module)
    return None if found is None else getattr(found, name)


def use_compiled(kernel: object | None) -> bool:
    """Whether a compiled kernel runs: it imported (None where Numba is missing) and
    ``SLSCAN_NO_NUMBA`` does not ask for the NumPy reference path."""
    return kernel is not None and not os.environ.get("SLSCAN_NO_NUMBA")


def deferring_interrupts(*kernels: Callable[..., Any]) -> Any:
    """The ``kernels`` (compiled functions called from Python), each wrapped so that a
    SIGINT received while it runs is raised as :class:`KeyboardInterrupt` after it returns.
    Returns one wrapper for one kernel, else a tuple of them."""
    wrapped = tuple(_deferring(k) for k in kernels)
    return wrapped[0] if len(wrapped) == 1 else wrapped


_skip_blas_probe = False  # set by the command line: see skip_numba_blas_probe
_numba_prepared = False
_prepare_lock = threading.Lock()


def skip_numba_blas_probe() -> None:
    """In this process, load Numba's array implementations without its BLAS probe (on the
    first compiled call).

    On its first compiled call in a process, Numba imports ``numba.np.arraymath``, which
    imports ``scipy.linalg`` (0.3 s, a third of a short command's start-up) only to learn
    whether ``np.dot`` and friends may call BLAS from compiled code. No slscan kernel does,
    so slscan's command line has the probe answered "no" (Numba's own answer where SciPy is
    missing) unless SciPy's BLAS is loaded already. A program that imports slscan as a
    library keeps Numba as it is: its own compiled code may use ``np.dot``.
    """
    global _skip_blas_probe
    _skip_blas_probe = True


def _prepare_numba() -> None:
    global _numba_prepared
    # The warm-up's thread and a first kernel call may both get here; the flag is set once
    # the work is done, so a kernel call waits for it rather than compiling beside it.
    with _prepare_lock:
        if _numba_prepared:
            return
        if "scipy.linalg.cython_blas" not in sys.modules:
            _load_arraymath_without_blas()
        _numba_prepared = True


def _load_arraymath_without_blas() -> None:
    if "numba.np.arraymath" in sys.modules:
        return
    import numba.np.linalg as numba_linalg

    # arraymath binds Numba's ensure_blas when it is imported and calls it once to probe;
    # a stand-in that answers "no BLAS" for that import only. Numba's own attribute is put
    # back (its linear algebra still finds SciPy), and no other thread's import of SciPy is
    # affected, which hiding scipy.linalg in sys.modules would do (the warm-up below runs
    # this on a thread beside the command's own imports).
    ensure_blas = numba_linalg.ensure_blas
    numba_linalg.ensure_blas = _no_blas
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        numba_linalg.ensure_blas = ensure_blas


def _no_blas() -> None:
    raise ImportError("slscan's kernels call no BLAS")


def drop_stale_cache(kernel_file: str, *inlined_from: str) -> None:
    """Numba keys a cached kernel on its own source file alone: a helper it inlines from
    another module (``inlined_from``) that changed leaves the old machine code in use, with
    the old helper's results. A kernel module calls this as it is imported (before its
    kernels load): where those files' sizes and times differ from the ones recorded beside
    its cache, its cache files (``__pycache__/<module>.*.nbi|nbc``) are removed, so that its
    kernels compile afresh, and the new record is written. Does nothing where the cache
    folder cannot be written (Numba then caches elsewhere, as it does for a fresh install)."""
    from pathlib import Path

    source = Path(kernel_file)
    cache = source.parent / "__pycache__"
    record = cache / f"{source.stem}.inlined"
    try:
        stamp = " ".join(
            f"{Path(f).name}:{st.st_size}:{st.st_mtime_ns}"
            for f in inlined_from
            for st in [os.stat(f)]
        )
        if record.is_file() and record.read_text() == stamp:
            return
        for stale in [*cache.glob(f"{source.stem}.*.nbi"), *cache.glob(f"{source.stem}.*.nbc")]:
            stale.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        record.write_text(stamp)
    except OSError:  # a read-only install: nothing of ours to drop
        pass


def warm_up_in_background() -> None:
    """Start Numba in a background thread: import it and load its CPU target's typing and
    lowering registries, the start-up every process pays on its first compiled call (0.9 s
    of CPU here, half of a 1280×1024 decode command's own work). A command calls this
    before it reads frames: PNG decoding releases the GIL, so the two overlap on a second
    core. Only a head start: a kernel called before it is done waits for it (Numba's
    compiler lock), and any failure here leaves the first call to do the work as before."""
    if os.environ.get("SLSCAN_NO_NUMBA") or "numba" in sys.modules:
        return
    threading.Thread(target=_warm_up, name="slscan-numba-start", daemon=True).start()


def _warm_up() -> None:
    try:
        from numba.core.compiler_lock import global_compiler_lock
        from numba.core.registry import cpu_target

        # Numba's lock order: its contexts are created (each under its own lock, which then
        # takes the compiler lock) before anything holds the compiler lock. Taking the
        # compiler lock first and creating them inside deadlocks with a thread that creates
        # a dispatcher meanwhile.
        typing_context = cpu_target.typing_context
        target_context = cpu_target.target_context
        if _skip_blas_probe:
            _prepare_numba()
        with global_compiler_lock:  # as a first compile refreshes them, never two at once
            typing_context.refresh()
            target_context.refresh()
    except Exception:  # a head start only: the first kernel call does the work then
        pass


def _deferring(kernel: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(kernel)
    def call(*args: Any) -> Any:
        if _skip_blas_probe and not _numba_prepared:
            _prepare_numba()
        # Only the main thread receives Python's signals, and only the default handler
        # raises mid-call; a handler someone else installed is left alone.
        if (
            threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
        ):
            return kernel(*args)
        received: list[int] = []
        signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
        try:
            result = kernel(*args)
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        if received:
            raise KeyboardInterrupt
        return result

    call.kernel = kernel  # type: ignore[attr-defined]  # the compiled function itself
    return call


def _record_kernel_signatures_at_exit() -> None:
    if "numba" in sys.modules:
        from pathlib import Path

        from .build_kernels import record_signatures

        record_signatures(Path(os.environ["SLSCAN_RECORD_KERNELS"]))


if os.environ.get("SLSCAN_RECORD_KERNELS"):  # a developer recording kernel_signatures.json
    atexit.register(_record_kernel_signatures_at_exit)
