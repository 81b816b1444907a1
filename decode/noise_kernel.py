"""Compiled (Numba) sampling of :func:`slscan.decode.noise.noise_from_pairs`: the levels and
squared residuals of the clearly lit or dark pixels of each pattern/inverse pair, read from
the capture's integer stack, in the NumPy version's order and float32 arithmetic, with each
level's integer code (a stable sort by that code is a stable sort by the level, and NumPy
sorts 16-bit integers by radix: 1 ms instead of 7 for 200 000 floats); and the binned,
trimmed means :func:`slscan.decode.noise.fit_noise_model` regresses, from those samples, with
NumPy's quantile and summation order replicated (the same model to the last bit)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def pair_samples(pairs, white, black, scale, n_pairs, stride):  # pragma: no cover - compiled
    """``(levels, residuals, codes)`` (float64, float64, uint16) over every ``stride``-th
    pixel of each axis: per pair ``b`` < ``n_pairs`` of ``pairs`` (2k×H×W, pattern first),
    where ``|p − q| > contrast / 2``, the bright samples then the dark ones of those pixels
    (row-major): ``(max(p, q) − white)²`` at the level of ``max(p, q)`` and ``white``
    together, ``(min(p, q) − black)²`` at that of ``min(p, q)`` and ``black`` (see
    :func:`slscan.decode.noise.noise_from_pairs`)."""
    _, H, W = pairs.shape
    # The sum of two camera values, halved where it would overflow 16 bits.
    shift = 1 if 2.0 / np.float64(scale) > 65535.5 else 0
    unit = np.float64(scale) * (0.5 if shift == 0 else 1.0)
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
                hi = max(pairs[2 * b, yy, xx], pairs[2 * b + 1, yy, xx])
                lo = min(pairs[2 * b, yy, xx], pairs[2 * b + 1, yy, xx])
                code_hi = (np.int64(hi) + np.int64(np.rint(wh / scale))) >> shift
                code_lo = (np.int64(lo) + np.int64(np.rint(bl / scale))) >> shift
                levels[k] = np.float64(code_hi) * unit
                residuals[k] = np.float64(bright)
                codes[k] = np.uint16(code_hi)
                levels[k + n_b] = np.float64(code_lo) * unit
                residuals[k + n_b] = np.float64(dark)
                codes[k + n_b] = np.uint16(code_lo)
                k += 1
    return levels, residuals, codes


@njit(inline="always")
def _block_sum(a, lo, n):  # pragma: no cover - compiled
    """NumPy's sum of ``a[lo : lo + n]`` for n ≤ 128: eight running sums, then the rest."""
    if n < 8:
        s = 0.0
        for i in range(lo, lo + n):
            s += a[i]
        return s
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        s += a[lo + i]
        i += 1
    return s


@njit
def _pairwise_sum(a, lo, n):  # pragma: no cover - compiled
    """``np.sum(a[lo : lo + n])`` to the last bit: NumPy's pairwise summation (halves rounded
    down to a multiple of 8, blocks of at most 128), walked with a stack of its own (a cached
    kernel that calls a recursive function crashes when Numba loads it from its cache)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    start = np.empty(64, np.int64)  # the halves being summed, outermost first
    size = np.empty(64, np.int64)
    left = np.empty(64, np.float64)  # each one's left sum, once done
    right_next = np.zeros(64, np.bool_)
    start[0], size[0] = lo, n
    depth = 1
    total = 0.0
    while depth > 0:
        top = depth - 1
        if size[top] > 128:  # descend into its left half
            half = size[top] // 2
            half -= half % 8
            right_next[top] = True
            start[depth], size[depth], right_next[depth] = start[top], half, False
            depth += 1
            continue
        total = _block_sum(a, start[top], size[top])
        depth -= 1
        while depth > 0:  # hand the sum up: a left half starts its right one
            up = depth - 1
            if right_next[up]:
                left[up] = total
                right_next[up] = False
                half = size[up] // 2
                half -= half % 8
                start[depth], size[depth] = start[up] + half, size[up] - half
                right_next[depth] = False
                depth += 1
                break
            total = left[up] + total
            depth -= 1
    return total


@njit(inline="always")
def _virtual_index(n, q):  # pragma: no cover - compiled
    """Where ``np.quantile`` (linear method) looks for quantile ``q`` of ``n`` sorted values,
    computed as NumPy does."""
    return n * q + (1.0 + q * -1.0) - 1.0


@njit(inline="always")
def _lerp(a, b, t):  # pragma: no cover - compiled
    """NumPy's quantile interpolation between neighbours ``a ≤ b`` (from ``b`` above t = ½)."""
    d = b - a
    return b - d * (1.0 - t) if t >= 0.5 else a + d * t


@njit
def _sift_down(heap, i, t):  # pragma: no cover - compiled
    """Restore the min-heap ``heap[:t]`` below entry ``i``."""
    while True:
        smallest = i
        left = 2 * i + 1
        if left < t and heap[left] < heap[smallest]:
            smallest = left
        if left + 1 < t and heap[left + 1] < heap[smallest]:
            smallest = left + 1
        if smallest == i:
            return
        heap[i], heap[smallest] = heap[smallest], heap[i]
        i = smallest


@njit
def _trimmed_mean(values, keep):  # pragma: no cover - compiled
    """``values[values <= np.quantile(values, keep)].mean()`` to the last bit: the two order
    statistics the quantile interpolates are the smallest two of the top ``n − ⌊index⌋``
    values, kept in a min-heap (about 1 % of a bin for keep = 0.99, one comparison for most
    values, where a selection of the whole bin moved them all)."""
    n = values.size
    vi = _virtual_index(n, keep)
    if vi >= n - 1:
        cut = values.max()
    else:
        below = int(np.floor(vi))
        t = n - below
        heap = values[:t].copy()
        for i in range(t // 2 - 1, -1, -1):
            _sift_down(heap, i, t)
        for j in range(t, n):
            if values[j] > heap[0]:
                heap[0] = values[j]
                _sift_down(heap, 0, t)
        second = heap[1] if t < 3 else min(heap[1], heap[2])
        cut = _lerp(heap[0], second, vi - np.floor(vi))
    kept = np.empty(n, np.float64)
    k = 0
    for j in range(n):
        if values[j] <= cut:
            kept[k] = values[j]
            k += 1
    return _pairwise_sum(kept, 0, k) / k


@njit
def _even_sample(n, m):  # pragma: no cover - compiled
    """``np.linspace(0, n − 1, m).astype(np.int64)``, element for element."""
    step = (n - 1) / (m - 1)
    out = np.empty(m, np.int64)
    for k in range(m):
        out[k] = np.int64(np.float64(k) * step + 0.0)
    out[m - 1] = n - 1
    return out


@njit(inline="always")
def _sorted_value(pos, run_end, run_x):  # pragma: no cover - compiled
    """The level at position ``pos`` of the samples sorted by code: that of the run of
    equal codes holding it (runs end at ``run_end``, exclusive)."""
    return run_x[np.searchsorted(run_end, pos, side="right")]


@njit(parallel=True, cache=True)
def binned_levels(
    levels, residuals, codes, max_samples, quantiles, keep, min_count, trim_factor
):  # pragma: no cover - compiled
    """The bins of :func:`slscan.decode.noise.fit_noise_model` from samples with integer
    ``codes`` (uint16) whose ``levels`` are a non-decreasing function of the code: at most
    ``max_samples`` evenly spaced samples, stably sorted by code, cut at the ``quantiles`` of
    their levels; per bin of ``min_count`` samples or more, its median level and the mean of
    its residuals at or below their ``keep`` quantile, divided by ``trim_factor`` (NaN for
    smaller bins).

    Sorted by code, the levels are runs of one value each, so the bins are found from the
    code histogram and only the residuals are moved. Returns ``(ok, medians, means,
    residuals sorted)``; ``ok`` is False, and the rest empty, where the levels are not such
    a function of the codes (the caller then sorts the levels themselves)."""
    n = levels.size
    empty = np.empty(0, np.float64)
    pick = _even_sample(n, max_samples) if n > max_samples else np.arange(n)
    m = pick.size
    count = np.zeros(65536, np.int64)
    level_of = np.empty(65536, np.float64)
    for k in range(m):
        c = np.int64(codes[pick[k]])
        x = levels[pick[k]]
        if count[c] == 0:
            level_of[c] = x
        elif level_of[c] != x:
            return False, empty, empty, empty
        count[c] += 1
    n_runs = 0
    for c in range(65536):
        n_runs += count[c] > 0
    run_end = np.empty(n_runs, np.int64)
    run_x = np.empty(n_runs, np.float64)
    next_slot = np.empty(65536, np.int64)
    j = 0
    total = 0
    for c in range(65536):
        if count[c] > 0:
            if j > 0 and level_of[c] < run_x[j - 1]:
                return False, empty, empty, empty
            next_slot[c] = total
            total += count[c]
            run_end[j] = total
            run_x[j] = level_of[c]
            j += 1
    # The stable sort by code, for the residuals only.
    ys = np.empty(m, np.float64)
    for k in range(m):
        c = np.int64(codes[pick[k]])
        ys[next_slot[c]] = residuals[pick[k]]
        next_slot[c] += 1
    n_bins = quantiles.size - 1
    starts = np.empty(n_bins + 1, np.int64)
    starts[0] = 0
    starts[n_bins] = m
    for b in range(1, n_bins):
        vi = _virtual_index(m, quantiles[b])
        if vi >= m - 1:
            edge = run_x[n_runs - 1]
        else:
            below = np.floor(vi)
            i = np.int64(below)
            a = _sorted_value(i, run_end, run_x)
            edge = _lerp(a, _sorted_value(i + 1, run_end, run_x), vi - below)
        # The first sample at or above the edge starts the first run at or above it.
        r = np.searchsorted(run_x, edge, side="left")
        starts[b] = m if r == n_runs else (0 if r == 0 else run_end[r - 1])
    medians = np.full(n_bins, np.nan)
    means = np.full(n_bins, np.nan)
    for b in prange(n_bins):
        lo, hi = starts[b], starts[b + 1]
        if hi - lo >= min_count:
            mid = (lo + hi) // 2
            upper = _sorted_value(mid, run_end, run_x)
            if (hi - lo) % 2:
                medians[b] = upper
            else:
                medians[b] = 0.5 * (_sorted_value(mid - 1, run_end, run_x) + upper)
            means[b] = _trimmed_mean(ys[lo:hi], keep) / trim_factor
    return True, medians, means, ys


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
pair_samples, binned_levels = deferring_interrupts(pair_samples, binned_levels)
