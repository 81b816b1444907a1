"""Compiled (Numba) first pass of the Gray frame-order check
(:func:`slscan.decode.frame_order.check_gray_order`): over every second line of one axis's
frames, read in their own type from the capture's stack, the lit, clean and usable masks,
the bit planes and each pair's complementarity violations, with the NumPy check's float32
arithmetic (the same masks), instead of a float32 copy of 22 frames and a dozen
frame-sized temporaries (0.2 s and 150 MB of a 1280×1024 decode command)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def order_planes(
    stack, scale, first, bits, along, min_lit, edge_margin
):  # pragma: no cover - compiled
    """For the frames ``first, first + 1, …`` (pattern, inverse per bit, most significant
    first) of ``stack`` (N×H×W, white at 0, black at 1; values × ``scale`` in [0, 1]), on
    every second row (``along`` 1) or column (``along`` 0):

    Returns ``(lit, clean, usable, planes, off, judged)``: masks h×w, bit planes bits×h×w
    (uint8: pattern brighter than its inverse), and per pixel the pairs whose pattern +
    inverse is more than 0.7 of the contrast from white + black (``off`` bits×h×w, bool)
    and whether the pixel counts for that relation (lit, white below 0.98)."""
    _, H, W = stack.shape
    h = (H + 1) // 2 if along == 1 else H
    w = W if along == 1 else (W + 1) // 2
    lit = np.zeros((h, w), np.bool_)
    clean = np.zeros((h, w), np.bool_)
    usable = np.zeros((h, w), np.bool_)
    judged = np.zeros((h, w), np.bool_)
    planes = np.zeros((bits, h, w), np.uint8)
    off = np.zeros((bits, h, w), np.bool_)
    step_y = 2 if along == 1 else 1
    step_x = 1 if along == 1 else 2
    for y in prange(h):
        sy = y * step_y
        for x in range(w):
            sx = x * step_x
            white = np.float32(stack[0, sy, sx]) * scale
            black = np.float32(stack[1, sy, sx]) * scale
            contrast = white - black
            if not contrast > min_lit:
                continue
            lit[y, x] = True
            judged[y, x] = white < np.float32(0.98)
            margin = np.float32(edge_margin) * contrast
            limit = np.float32(0.7) * contrast
            n_weak = 0
            for b in range(bits):
                p = np.float32(stack[first + 2 * b, sy, sx]) * scale
                q = np.float32(stack[first + 2 * b + 1, sy, sx]) * scale
                diff = p - q
                if abs(diff) < margin:
                    n_weak += 1
                if diff > 0:
                    planes[b, y, x] = 1
                off[b, y, x] = abs(p + q - white - black) > limit
            clean[y, x] = n_weak == 0
            usable[y, x] = n_weak <= 1
    return lit, clean, usable, planes, off, judged


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
order_planes = deferring_interrupts(order_planes)
