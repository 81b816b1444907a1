"""Compiled (Numba) sensor model of :meth:`slscan.simulate.radiometry.SensorModel.capture`:
electrons → shot and read noise → ADC counts in one pass over the pixels instead of five
full-size NumPy temporaries, with the same float32 arithmetic and the same random draws."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def noisy_counts(mean, shot, noise, read, dn_per_electron, max_dn, out):  # pragma: no cover
    """Fill ``out`` (uint8/uint16, flat) with ``clip(rint(e·g), 0, max_dn)`` where
    ``e = mean + sqrt(mean)·shot`` (mean electrons only, where ``shot`` has one element)
    plus ``noise·read`` (where ``noise`` has one value per pixel); all flat float32."""
    with_shot = shot.shape[0] == mean.shape[0]
    with_noise = noise.shape[0] == mean.shape[0]
    for i in prange(mean.shape[0]):
        e = mean[i] + np.sqrt(mean[i]) * shot[i] if with_shot else mean[i]
        if with_noise:
            e += noise[i] * read
        dn = np.rint(e * dn_per_electron)
        out[i] = min(max(dn, np.float32(0.0)), max_dn)


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
noisy_counts = deferring_interrupts(noisy_counts)
