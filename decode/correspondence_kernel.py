"""Compiled (Numba) end of a decode (:func:`slscan.decode.correspondence.assemble`): NaN
outside the mask and the confidence from σ in one parallel pass instead of six full-size
temporaries. Import fails cleanly where Numba is missing; the NumPy version is then used."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True, error_model="numpy")
def finish(mask, u, v, sigma_u, sigma_v, sigma_ref):  # pragma: no cover - compiled
    """In place: ``u``, ``v``, ``sigma_u``, ``sigma_v`` (H×W float32) NaN where ``mask`` is
    off; returns the confidence ``sigma_ref / (sigma_ref + σ)`` with σ the larger finite σ
    of the two axes (0 where neither is finite)."""
    H, W = mask.shape
    conf = np.empty((H, W), np.float32)
    nan = np.float32(np.nan)
    ref = np.float32(sigma_ref)
    zero = np.float32(0.0)
    for y in prange(H):
        for x in range(W):
            # Selects and unconditional stores, not a branch on the mask: the loop
            # vectorises (1.3 MP, 2 threads: 7.2 → 1.8 ms with a speckled mask).
            m = mask[y, x]
            su = sigma_u[y, x]
            sv = sigma_v[y, x]
            s = su if np.isnan(sv) else (sv if np.isnan(su) else max(su, sv))
            c = zero if np.isnan(s) else ref / (ref + s)
            u[y, x] = u[y, x] if m else nan
            v[y, x] = v[y, x] if m else nan
            sigma_u[y, x] = su if m else nan
            sigma_v[y, x] = sv if m else nan
            conf[y, x] = c if m else zero
    return conf


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
finish = deferring_interrupts(finish)
