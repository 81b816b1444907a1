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

import functools
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any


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
    _numba_prepared = True
    blas = "scipy.linalg.cython_blas"
    if blas in sys.modules or "numba.np.arraymath" in sys.modules:
        return
    sys.modules[blas] = None  # type: ignore[assignment]  # importing it raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules[blas]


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
