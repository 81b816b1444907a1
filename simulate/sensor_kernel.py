"""Compiled (Numba) sensor model of :meth:`slscan.simulate.radiometry.SensorModel.capture`:
electrons → shot and read noise → ADC counts in one pass over the pixels instead of several
full-size NumPy temporaries, with the same float32 arithmetic and the same random draws."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def noisy_counts(mean, normal, shot, read, dn_per_electron, max_dn, out):  # pragma: no cover
    """Fill ``out`` (uint8/uint16, flat) with ``clip(rint(e·g), 0, max_dn)`` where
    ``e = mean + sqrt(mean + read²)·normal`` with ``shot`` noise, ``mean + read·normal``
    without (mean electrons only where ``normal`` has one element); all flat float32."""
    noisy = normal.shape[0] == mean.shape[0]
    read2 = read * read
    for i in prange(mean.shape[0]):
        e = mean[i]
        if noisy:
            sigma = np.sqrt(mean[i] + read2) if shot else np.sqrt(read2)
            e = mean[i] + sigma * normal[i]
        dn = np.rint(e * dn_per_electron)
        out[i] = min(max(dn, np.float32(0.0)), max_dn)


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
noisy_counts = deferring_interrupts(noisy_counts)
