"""Compiled (Numba) first pass of the Gray frame-order check
(:func:`slscan.decode.frame_order.check_gray_order`): over every second line of one axis's
frames, read in their own type from the capture's stack, the lit, clean and usable masks,
the observed codes and each pair's count of complementarity violations, with the NumPy
check's float32 arithmetic (the same masks and counts), instead of a float32 copy of 22
frames and a dozen frame-sized temporaries (0.2 s and 150 MB of a 1280×1024 decode
command)."""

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

    Returns ``(lit, clean, usable, code, off_counts, n_judged)``: masks h×w; the observed
    codes (h×w int32: bit ``bits − 1 − b`` set where pair ``b``'s pattern is brighter than
    its inverse, 0 where unlit); per pair, the judged pixels (lit, white below 0.98) whose
    pattern + inverse is more than 0.7 of the contrast from white + black (``bits`` int64);
    and the number of judged pixels."""
    _, H, W = stack.shape
    h = (H + 1) // 2 if along == 1 else H
    w = W if along == 1 else (W + 1) // 2
    lit = np.zeros((h, w), np.bool_)
    clean = np.zeros((h, w), np.bool_)
    usable = np.zeros((h, w), np.bool_)
    code = np.zeros((h, w), np.int32)
    line_off = np.zeros((h, bits), np.int64)
    line_judged = np.zeros(h, np.int64)
    step_y = 2 if along == 1 else 1
    step_x = 1 if along == 1 else 2
    for y in prange(h):
        # Bit planes outer, pixels inner (one frame's line at a time): the inner loops
        # vectorise, where a pixel's 22 frames one after another did not (2.7× slower).
        sy = y * step_y
        white = np.empty(w, np.float32)
        black = np.empty(w, np.float32)
        margin = np.empty(w, np.float32)
        limit = np.empty(w, np.float32)
        judged = np.zeros(w, np.bool_)
        n_weak = np.zeros(w, np.int32)
        white_line = stack[0, sy]
        black_line = stack[1, sy]
        n_judged = 0
        for x in range(w):
            white[x] = np.float32(white_line[x * step_x]) * scale
            black[x] = np.float32(black_line[x * step_x]) * scale
            contrast = white[x] - black[x]
            lit[y, x] = contrast > min_lit
            judged[x] = lit[y, x] and white[x] < np.float32(0.98)
            n_judged += np.int64(judged[x])
            margin[x] = np.float32(edge_margin) * contrast
            limit[x] = np.float32(0.7) * contrast
        line_judged[y] = n_judged
        for b in range(bits):
            p_line = stack[first + 2 * b, sy]
            q_line = stack[first + 2 * b + 1, sy]
            n_off = 0
            for x in range(w):
                p = np.float32(p_line[x * step_x]) * scale
                q = np.float32(q_line[x * step_x]) * scale
                diff = p - q
                n_weak[x] += np.int32(abs(diff) < margin[x])
                code[y, x] = (code[y, x] << 1) | np.int32(lit[y, x] and diff > 0)
                n_off += np.int64(judged[x] and abs(p + q - white[x] - black[x]) > limit[x])
            line_off[y, b] = n_off
        for x in range(w):
            on = lit[y, x]
            clean[y, x] = on and n_weak[x] == 0
            usable[y, x] = on and n_weak[x] <= 1
    off_counts = np.zeros(bits, np.int64)
    for y in range(h):
        for b in range(bits):
            off_counts[b] += line_off[y, b]
    return lit, clean, usable, code, off_counts, line_judged.sum()


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
order_planes = deferring_interrupts(order_planes)
