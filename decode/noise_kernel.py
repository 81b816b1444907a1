"""Compiled (Numba) sampling of :func:`slscan.decode.noise.noise_from_pairs`: the levels and
squared residuals of the clearly lit or dark pixels of each pattern/inverse pair, read from
the capture's integer stack, in the NumPy version's order and float32 arithmetic, with each
level's integer code (a stable sort by that code is a stable sort by the level, and NumPy
sorts 16-bit integers by radix: 1 ms instead of 7 for 200 000 floats)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def pair_samples(pairs, white, black, scale, n_pairs, stride):  # pragma: no cover - compiled
    """``(levels, residuals, codes)`` (float64, float64, uint16) over every ``stride``-th
    pixel of each axis: per pair ``b`` < ``n_pairs`` of ``pairs`` (2k×H×W, pattern first),
    where ``|p − q| > contrast / 2``, the white level then the black level of those pixels
    (row-major), with ``(max(p, q) − white)²`` and ``(min(p, q) − black)²``."""
    _, H, W = pairs.shape
    h = (H + stride - 1) // stride
    w = (W + stride - 1) // stride
    counts = np.zeros((n_pairs, h + 1), np.int64)
    for y in prange(h):
        for b in range(n_pairs):
            n = 0
            for x in range(w):
                p = np.float32(pairs[2 * b, y * stride, x * stride]) * scale
                q = np.float32(pairs[2 * b + 1, y * stride, x * stride]) * scale
                contrast = white[y * stride, x * stride] - black[y * stride, x * stride]
                if abs(p - q) > np.float32(0.5) * contrast:
                    n += 1
            counts[b, y + 1] = n
    starts = np.empty((n_pairs, h + 1), np.int64)
    block = np.zeros(n_pairs + 1, np.int64)
    for b in range(n_pairs):
        starts[b] = np.cumsum(counts[b])
        block[b + 1] = block[b] + 2 * starts[b, h]
    total = block[n_pairs]
    levels = np.empty(total, np.float64)
    residuals = np.empty(total, np.float64)
    codes = np.empty(total, np.uint16)
    for y in prange(h):
        for b in range(n_pairs):
            n_b = starts[b, h]
            k = block[b] + starts[b, y]
            for x in range(w):
                yy, xx = y * stride, x * stride
                p = np.float32(pairs[2 * b, yy, xx]) * scale
                q = np.float32(pairs[2 * b + 1, yy, xx]) * scale
                wh, bl = white[yy, xx], black[yy, xx]
                if not abs(p - q) > np.float32(0.5) * (wh - bl):
                    continue
                bright = (max(p, q) - wh) ** 2
                dark = (min(p, q) - bl) ** 2
                levels[k] = np.float64(wh)
                residuals[k] = np.float64(bright)
                codes[k] = np.uint16(np.rint(wh / scale))
                levels[k + n_b] = np.float64(bl)
                residuals[k + n_b] = np.float64(dark)
                codes[k + n_b] = np.uint16(np.rint(bl / scale))
                k += 1
    return levels, residuals, codes


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
pair_samples = deferring_interrupts(pair_samples)
