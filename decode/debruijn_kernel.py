"""Compiled (Numba) kernel for the De Bruijn decoder's dynamic-programming alignment
(:meth:`slscan.decode.debruijn.DeBruijn._align`): the same recurrences and backtrack, one
camera row at a time in a few row-sized buffers, where the NumPy version keeps an
``edges × rows × symbols`` table (the decode benchmark: 0.4 s of a 0.6 s one-shot decode at
640×512). Import fails cleanly where Numba is missing; the NumPy version is then used.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True)
def align_rows(vecs, counts, expected, taken, threshold, bonus, passes):  # pragma: no cover
    """Arguments and result as ``DeBruijn._align`` (``vecs`` R×m×3 float32, ``counts`` R,
    ``expected`` N×3 float32, ``taken`` R×m int64; ``threshold``, ``bonus`` float32), run
    ``passes`` times (each pass aligns the edges the previous ones left), rows in parallel."""
    R, m = vecs.shape[0], vecs.shape[1]
    N = expected.shape[0]
    # The projected edges' distinct change vectors (a few dozen among hundreds of edges):
    # an observed edge's similarity is computed once per distinct vector.
    symbol = np.empty(N, np.int64)
    distinct = np.empty((N, 3), np.float32)
    K = 0
    for j in range(N):
        symbol[j] = -1
        for d in range(K):
            if (
                distinct[d, 0] == expected[j, 0]
                and distinct[d, 1] == expected[j, 1]
                and distinct[d, 2] == expected[j, 2]
            ):
                symbol[j] = d
                break
        if symbol[j] < 0:
            distinct[K] = expected[j]
            symbol[j] = K
            K += 1
    # Each symbol's projected edges in increasing order (CSR): an observed edge like one
    # symbol only visits that symbol's edges.
    first = np.zeros(K + 1, np.int64)
    for j in range(N):
        first[symbol[j] + 1] += 1
    first = np.cumsum(first)
    members = np.empty(N, np.int64)
    fill = first[:K].copy()
    for j in range(N):
        members[fill[symbol[j]]] = j
        fill[symbol[j]] += 1
    out = taken.copy()
    by_axis = np.ascontiguousarray(distinct[:K].T)  # 3×K: the similarities vectorise
    for r in prange(R):
        S = np.empty((m + 1, N + 1), np.float32)
        chained = np.zeros((m + 1, N + 1), np.bool_)
        M = np.empty(N + 1, np.float32)
        used = np.zeros(N, np.bool_)
        dsim = np.empty(K, np.float32)
        heads = np.empty((2, K), np.int64)
        cand = np.empty((2, N), np.int64)
        value = np.empty(N, np.float32)
        for _ in range(passes):
            _align_row(
                vecs, counts, by_axis, symbol, first, members, out, threshold, bonus,
                r, S, chained, M, used, dsim, heads, cand, value,
            )  # fmt: skip
    return out


@njit(inline="always")
def _align_row(
    vecs,
    counts,
    distinct,
    symbol,
    first,
    members,
    out,
    threshold,
    bonus,
    r,
    S,
    chained,
    M,
    used,
    dsim,
    heads,
    cand,
    value,
):  # pragma: no cover - compiled
    """One pass of the alignment of row ``r``, in place in ``out`` (on entry: the edges
    already taken, ``>= 0``); ``distinct`` holds the distinct symbols' vectors as columns
    (3×K); the rest are the row's work buffers.

    The NumPy recurrences, kept sparse: ``M`` (best score with edge i matched to j) is
    −inf except at the few projected edges an observed edge resembles, so only those are
    updated, and ``S[i + 1]`` is ``max(S[i], running max of M)`` (``S[i]`` never decreases
    along j). The same values, the same ties. ``chained`` is not cleared between passes:
    the backtrack reads it only at the cells it takes as matches, and each of those is a
    candidate of the same pass (it exceeds both its left and upper neighbour, so the running
    maximum rose at its column), written there."""
    m = vecs.shape[1]
    N = symbol.shape[0]
    K = distinct.shape[1]
    ninf = np.float32(-np.inf)
    used[:] = False
    for i in range(m):
        if out[r, i] >= 0:
            used[out[r, i]] = True
    S[0, :] = 0.0
    M[:] = ninf
    n_prev = 0
    prev = 0
    # Edge slots past the row's last never match: their rows of S would repeat row n, and
    # the backtrack from (m, N) would walk left and up through them onto the path from
    # (n, N) — so they are not filled and the backtrack starts there.
    n = min(counts[r], m)
    for i in range(n):
        cur = 1 - prev
        n_cur = 0
        if out[r, i] < 0:
            v0, v1, v2 = vecs[r, i, 0], vecs[r, i, 1], vecs[r, i, 2]
            for d in range(K):
                dot = v0 * distinct[0, d] + v1 * distinct[1, d] + v2 * distinct[2, d]
                dsim[d] = dot - threshold
            alike = 0
            like = -1
            for d in range(K):
                positive = dsim[d] > 0
                alike += positive
                like = max(like, d if positive else -1)
            if alike == 1:  # the usual case: that symbol's edges, in order
                for k in range(first[like], first[like + 1]):
                    n_cur = _candidate(
                        members[k], dsim[like], i, cur, n_cur, M, S, used, bonus, cand, value,
                        chained,
                    )  # fmt: skip
            elif alike > 1:  # the alike symbols' edges merged in order (K-way, K small)
                n_heads = 0
                for d in range(K):
                    if dsim[d] > 0:
                        heads[0, n_heads] = first[d]
                        heads[1, n_heads] = first[d + 1]
                        n_heads += 1
                while True:
                    pick = -1
                    j_min = N
                    for h in range(n_heads):
                        if heads[0, h] < heads[1, h] and members[heads[0, h]] < j_min:
                            j_min = members[heads[0, h]]
                            pick = h
                    if pick < 0:
                        break
                    heads[0, pick] += 1
                    n_cur = _candidate(
                        j_min, dsim[symbol[j_min]], i, cur, n_cur, M, S, used, bonus, cand, value,
                        chained,
                    )  # fmt: skip
        for t in range(n_prev):
            M[cand[prev, t] + 1] = ninf
        for t in range(n_cur):
            M[cand[cur, t] + 1] = value[t]
        # Between candidates the running maximum is constant: plain copies and maxima
        # (unsigned indices: no wraparound test, so that both loops vectorise).
        start = 0
        best = ninf
        for t in range(n_cur + 1):
            stop = cand[cur, t] + 1 if t < n_cur else N + 1
            if best == ninf:
                for j in range(np.uint64(start), np.uint64(stop)):
                    S[i + 1, j] = S[i, j]
            else:
                for j in range(np.uint64(start), np.uint64(stop)):
                    S[i + 1, j] = max(S[i, j], best)
            if t < n_cur:
                best = max(best, value[t])
            start = stop
        prev, n_prev = cur, n_cur
    i, j = n, N
    in_chain = False
    for _ in range(n + N):
        if not (i > 0 and j > 0):
            break
        s = S[i, j]
        go_left = (not in_chain) and s == S[i, j - 1]
        go_up = (not in_chain) and (not go_left) and s == S[i - 1, j]
        take = not go_left and not go_up
        if take:
            out[r, i - 1] = j - 1
        in_chain = take and chained[i, j]
        if go_left or take:
            j -= 1
        if go_up or take:
            i -= 1


@njit(inline="always")
def _candidate(j, s, i, cur, n_cur, M, S, used, bonus, cand, value, chained):  # pragma: no cover
    """Observed edge ``i`` as a match of projected edge ``j`` (similarity ``s`` above the
    threshold), unless ``j`` is taken: its score, fresh or continuing a match of edge
    ``i − 1`` to ``j − 1``, appended to the candidates. Returns their new count."""
    if used[j]:
        return n_cur
    chain = M[j] + bonus
    fresh = S[i, j]
    cand[cur, n_cur] = j
    value[n_cur] = s + max(chain, fresh)
    chained[i + 1, j + 1] = chain > fresh
    return n_cur + 1


@njit(cache=True)
def median_level(samples, lsb, rank):  # pragma: no cover - compiled
    """For ``samples`` (flat, finite, ≥ 0) quantised in levels of ``lsb``: the level of the
    ``rank``-th smallest sample, ``round(s / lsb)`` in float64, which is the rank-th smallest
    level (rounding keeps the order), from a histogram of the levels instead of a partial
    sort; then how many samples lie below ``lower`` and below ``upper`` (float32), the two
    bounds :func:`slscan.decode.debruijn._noise_from_samples` derives from that level.
    Returns ``(level, below_lower, below_upper)`` with the bounds given as functions of the
    level: ``lower = (level − 0.5)·lsb`` (none below where the level is 0), ``upper =
    (level + 0.5)·lsb``."""
    n = samples.shape[0]
    largest = np.float32(0.0)
    for i in range(n):
        largest = max(largest, samples[i])
    top = np.int64(np.rint(np.float64(largest) / lsb))  # the top level: rounding keeps order
    counts = np.zeros(top + 1, np.int64)
    for i in range(n):
        counts[np.int64(np.rint(np.float64(samples[i]) / lsb))] += 1
    level = 0
    seen = counts[0]
    while seen <= rank:
        level += 1
        seen += counts[level]
    lower = np.float32((level - 0.5) * lsb)
    upper = np.float32((level + 0.5) * lsb)
    below_lower = 0
    below_upper = 0
    for i in range(n):
        below_lower += samples[i] < lower
        below_upper += samples[i] < upper
    return level, (below_lower if level > 0 else 0), below_upper


@njit(inline="always")
def _reflect(i, n):  # pragma: no cover - compiled
    """SciPy's ``reflect`` boundary (d c b a | a b c d | d c b a) for index ``i`` of ``n``."""
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(parallel=True, cache=True)
def row_edges(img, full, window, min_edge, channels, levels):  # pragma: no cover - compiled
    """The per-row part of ``DeBruijn.decode`` up to the alignment, with its float32
    arithmetic: ``img`` (H×W×3 uint8/uint16/float32) over ``full`` (full scale) as ``rgb``;
    each channel's minimum and maximum over ``window`` px along the row (SciPy's
    ``minimum_filter1d``/``maximum_filter1d``, reflected at the ends); the colour edges of
    ``DeBruijn._edges`` and the samples of :func:`~slscan.decode.debruijn.pixel_noise`.

    Returns ``(rgb, low, high, white, xs, vecs, den, counts, noise_samples, level_counts)``:
    ``xs``, ``vecs``, ``den`` (the parabola's second difference) per edge slot (H×m, NaN /
    0 / 0 where a row has fewer edges), ``counts`` per row, and the noise samples (the
    absolute neighbour differences of every channel where the pattern is lit), flat — or,
    with ``levels`` > 0 (8-bit frames: 256), instead of them (empty) how many of them each
    row has at each camera level (H×levels int32), counted from the frame's integers: the
    level of a sample, ``round(s / lsb)``, is the difference of its two integers (float32
    rounding moves ``s`` by far less than half a level), so the samples' median follows
    from these counts exactly, without writing 3.7 M samples and reading them twice."""
    H, W, _ = img.shape
    rgb = np.empty((H, W, 3), np.float32)
    low = np.empty((H, W, 3), np.float32)
    high = np.empty((H, W, 3), np.float32)
    white = np.empty((H, W), np.float32)
    e = np.zeros((H, max(W - 1, 1)), np.float32)
    peak = np.zeros((H, max(W - 1, 1)), np.bool_)
    counts = np.zeros(H, np.int64)
    lit_counts = np.zeros(H + 1, np.int64)
    level_counts = np.zeros((H if levels > 0 else 0, max(levels, 0)), np.int32)
    before = window // 2
    for y in prange(H):
        for x in range(W):
            for c in range(3):
                rgb[y, x, c] = np.float32(img[y, x, c]) / full
            white[y, x] = max(max(rgb[y, x, 0], rgb[y, x, 1]), rgb[y, x, 2])
        # Sliding minimum and maximum by van Herk / Gil–Werman: within blocks of ``window``
        # of the reflected row, running extremes forward (g) and backward (h); a window
        # spans at most two blocks: min(h[start], g[end]). Three operations per pixel
        # whatever the window (81 px by default).
        L = W + window - 1
        ext = np.empty((L, 3), np.float32)
        g_lo = np.empty((L, 3), np.float32)
        g_hi = np.empty((L, 3), np.float32)
        h_lo = np.empty((L, 3), np.float32)
        h_hi = np.empty((L, 3), np.float32)
        for i in range(L):
            source = _reflect(i - before, W)
            for c in range(3):
                ext[i, c] = rgb[y, source, c]
        # Block by block (no division per pixel: that was two thirds of this kernel's time),
        # the three channels' six running extremes side by side in registers: six
        # independent chains instead of one through memory.
        for b0 in range(0, L, window):
            b1 = min(b0 + window, L)
            lo0, lo1, lo2 = ext[b0, 0], ext[b0, 1], ext[b0, 2]
            hi0, hi1, hi2 = lo0, lo1, lo2
            for i in range(b0, b1):
                lo0, lo1, lo2 = min(lo0, ext[i, 0]), min(lo1, ext[i, 1]), min(lo2, ext[i, 2])
                hi0, hi1, hi2 = max(hi0, ext[i, 0]), max(hi1, ext[i, 1]), max(hi2, ext[i, 2])
                g_lo[i, 0], g_lo[i, 1], g_lo[i, 2] = lo0, lo1, lo2
                g_hi[i, 0], g_hi[i, 1], g_hi[i, 2] = hi0, hi1, hi2
            lo0, lo1, lo2 = ext[b1 - 1, 0], ext[b1 - 1, 1], ext[b1 - 1, 2]
            hi0, hi1, hi2 = lo0, lo1, lo2
            for i in range(b1 - 1, b0 - 1, -1):
                lo0, lo1, lo2 = min(lo0, ext[i, 0]), min(lo1, ext[i, 1]), min(lo2, ext[i, 2])
                hi0, hi1, hi2 = max(hi0, ext[i, 0]), max(hi1, ext[i, 1]), max(hi2, ext[i, 2])
                h_lo[i, 0], h_lo[i, 1], h_lo[i, 2] = lo0, lo1, lo2
                h_hi[i, 0], h_hi[i, 1], h_hi[i, 2] = hi0, hi1, hi2
        for x in range(W):
            for c in range(3):
                low[y, x, c] = min(h_lo[x, c], g_lo[x + window - 1, c])
                high[y, x, c] = max(h_hi[x, c], g_hi[x + window - 1, c])
        lit = 0
        for x in range(W - 1):
            d0 = rgb[y, x + 1, 0] - rgb[y, x, 0]
            d1 = rgb[y, x + 1, 1] - rgb[y, x, 1]
            d2 = rgb[y, x + 1, 2] - rgb[y, x, 2]
            e[y, x] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            span_max = max(
                max(high[y, x + 1, 0] - low[y, x + 1, 0], high[y, x + 1, 1] - low[y, x + 1, 1]),
                high[y, x + 1, 2] - low[y, x + 1, 2],
            )
            if span_max > np.float32(0.1):
                lit += 1
                if levels > 0:
                    for c in range(3):
                        jump = abs(np.int64(img[y, x + 1, c]) - np.int64(img[y, x, c]))
                        level_counts[y, jump] += 1
        lit_counts[y + 1] = 3 * lit
        n = 0
        for x in range(1, W - 2):
            ok = e[y, x] >= e[y, x - 1] and e[y, x] > e[y, x + 1]
            if ok and x >= 2 and x <= W - 4:
                ok = e[y, x] >= e[y, x - 2] and e[y, x] > e[y, x + 2]
            if not ok:
                continue
            # The step across the blurred edge, each channel against its local range.
            w0 = rgb[y, x + 2, 0] - rgb[y, x - 1, 0]
            w1 = rgb[y, x + 2, 1] - rgb[y, x - 1, 1]
            w2 = rgb[y, x + 2, 2] - rgb[y, x - 1, 2]
            step = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            r0 = abs(w0) / (np.float32(0.01) + (high[y, x + 1, 0] - low[y, x + 1, 0]))
            r1 = abs(w1) / (np.float32(0.01) + (high[y, x + 1, 1] - low[y, x + 1, 1]))
            r2 = abs(w2) / (np.float32(0.01) + (high[y, x + 1, 2] - low[y, x + 1, 2]))
            if step >= min_edge and max(max(r0, r1), r2) >= np.float32(0.4):
                peak[y, x] = True
                n += 1
        counts[y] = n
    m = max(counts.max(), 1) if H else 1
    xs = np.full((H, m), np.nan, np.float32)
    vecs = np.zeros((H, m, 3), np.float32)
    den = np.zeros((H, m), np.float32)
    starts = np.cumsum(lit_counts)
    samples = np.empty(starts[-1] if levels <= 0 else 0, np.float32)
    for y in prange(H):
        k = starts[y]
        for x in range(W - 1 if levels <= 0 else 0):
            span_max = max(
                max(high[y, x + 1, 0] - low[y, x + 1, 0], high[y, x + 1, 1] - low[y, x + 1, 1]),
                high[y, x + 1, 2] - low[y, x + 1, 2],
            )
            if span_max > np.float32(0.1):
                for c in range(3):
                    samples[k] = abs(rgb[y, x + 1, c] - rgb[y, x, c])
                    k += 1
        slot = 0
        for x in range(1, W - 2):
            if not peak[y, x]:
                continue
            # Parabola through the gradient magnitude around the peak.
            e0, e1, e2 = e[y, x - 1], e[y, x], e[y, x + 1]
            d = e0 - np.float32(2.0) * e1 + e2
            offset = np.float32(0.0)
            if d < 0:
                offset = np.float32(0.5) * (e0 - e2) / d
            offset = min(max(offset, np.float32(-0.5)), np.float32(0.5))
            xs[y, slot] = np.float32(np.float64(x) + 0.5 + np.float64(offset))
            den[y, slot] = d
            v0 = (rgb[y, x + 2, 0] - rgb[y, x - 1, 0]) / (
                np.float32(0.01) + (high[y, x + 1, 0] - low[y, x + 1, 0])
            )
            v1 = (rgb[y, x + 2, 1] - rgb[y, x - 1, 1]) / (
                np.float32(0.01) + (high[y, x + 1, 1] - low[y, x + 1, 1])
            )
            v2 = (rgb[y, x + 2, 2] - rgb[y, x - 1, 2]) / (
                np.float32(0.01) + (high[y, x + 1, 2] - low[y, x + 1, 2])
            )
            if channels == 2:
                v2 = np.float32(0.0)
            norm = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            vecs[y, slot, 0] = v0 / norm
            vecs[y, slot, 1] = v1 / norm
            vecs[y, slot, 2] = v2 / norm
            slot += 1
    return rgb, low, high, white, xs, vecs, den, counts, samples, level_counts


@njit(parallel=True, cache=True)
def interpolate_rows(
    xs, match, edge_sigma, rgb, low, high, colors, stripe, channels, min_run
):  # pragma: no cover - compiled
    """``DeBruijn._keep_runs``, ``_interpolate`` (with ``_curvature``) and the decoder's
    row-to-row agreement, row by row with their arithmetic (float32, float64 where NumPy
    promotes): ``xs``, ``match``, ``edge_sigma`` (H×m) per edge slot, the frame ``rgb`` and
    its local ``low``/``high`` (H×W×3), the stripes' binary ``colors`` (S×3 int64), the
    stripe width in projector px. Returns ``u`` and ``sigma`` (H×W float32, NaN where not
    decoded)."""
    H, m = match.shape
    W = rgb.shape[1]
    u = np.full((H, W), np.nan, np.float32)
    sigma = np.full((H, W), np.nan, np.float32)
    sw32 = np.float32(stripe)
    for y in prange(H):
        # Runs of at least min_run consecutive matches (one skipped edge allowed between).
        kept = np.full(m, -1, np.int64)
        length = np.zeros(m, np.int64)
        for i in range(m):
            if match[y, i] < 0:
                continue
            link = i > 0 and match[y, i - 1] >= 0 and match[y, i] - match[y, i - 1] == 1
            length[i] = length[i - 1] + 1 if link else 1
        for i in range(m - 2, -1, -1):
            if match[y, i + 1] >= 0 and match[y, i] >= 0 and match[y, i + 1] - match[y, i] == 1:
                length[i] = length[i + 1]
        for i in range(m):
            if match[y, i] >= 0 and length[i] >= min_run:
                kept[i] = match[y, i]
        for i in range(m - 1):
            a, b = kept[i], kept[i + 1]
            if a < 0 or b < 0 or b - a != 1:
                continue
            x0, x1 = xs[y, i], xs[y, i + 1]
            # The stripe between the two edges must show the projected colour.
            mid = np.int64(np.rint(np.float32(0.5) * (x0 + x1)))
            mid = min(max(mid, 0), W - 1)
            same = True
            for c in range(channels):
                seen = (rgb[y, mid, c] - low[y, mid, c]) > np.float32(0.5) * (
                    high[y, mid, c] - low[y, mid, c]
                )
                if seen != (colors[a + 1, c] != 0):
                    same = False
            if not same:
                continue
            span = x1 - x0
            reach = np.int64(
                min(max(np.ceil(np.float32(10.0) / max(span, np.float32(1.0))), 1.0), 3.0)
            )
            s0, s1 = edge_sigma[y, i], edge_sigma[y, i + 1]
            curve = _segment_curvature(xs, kept, y, i, x0, x1, reach, m, sw32, max(s0, s1))
            u0 = np.float64((a + 1) * stripe) - 0.5
            px = np.float32(stripe) / span
            lo = np.int64(np.ceil(x0))
            hi = np.int64(np.floor(x1))
            for x in range(max(lo, 0), min(hi, W - 1) + 1):
                frac = (np.float64(x) - np.float64(x0)) / np.float64(span)
                bent = (np.float64(x) - np.float64(x0)) * (np.float64(x) - np.float64(x1))
                bent = bent * np.float64(curve)
                u[y, x] = np.float32(u0 + frac * stripe + bent)
                g0 = (1 - frac) * np.float64(s0)
                g1 = frac * np.float64(s1)
                edges = np.float64(px) * np.sqrt(g0**2 + g1**2)
                sigma[y, x] = np.float32(np.sqrt(edges**2 + bent**2))
    # Rows are matched independently: keep a pixel where the row above or below agrees.
    tol = np.float32(2 * stripe)
    keep = np.zeros((H, W), np.bool_)
    for y in prange(H):
        for x in range(W):
            ok = y > 0 and abs(u[y, x] - u[y - 1, x]) <= tol
            ok = ok or (y < H - 1 and abs(u[y, x] - u[y + 1, x]) <= tol)
            keep[y, x] = ok
    for y in prange(H):
        for x in range(W):
            if not keep[y, x]:
                u[y, x] = np.nan
    return u, sigma


@njit(inline="always")
def _segment_curvature(xs, kept, y, i, x0, x1, reach, m, sw32, edge_noise):  # pragma: no cover
    """``DeBruijn._curvature`` of the segment between edges ``i`` and ``i + 1`` of row
    ``y`` (0 where it cannot be estimated; the segment's own chord where one side has no
    matched edge, used only where the bend exceeds ``edge_noise``, the larger of the two
    edges' σ in camera px)."""
    a0, a1 = kept[i], kept[i + 1]
    ok_l = False
    ok_r = False
    xl = xr = x0
    ml = mr = np.int64(-1)
    if i - reach >= 0:
        ml = kept[i - reach]
        ok_l = ml >= 0 and ml < a0 and a0 - ml <= 2 * reach
        xl = xs[y, i - reach]
    if i + 1 + reach < m:
        mr = kept[i + 1 + reach]
        ok_r = mr >= 0 and mr > a1 and mr - a1 <= 2 * reach
        xr = xs[y, i + 1 + reach]
    if not (ok_l or ok_r):
        return np.float32(0.0)
    half = np.float32(0.5)
    if ok_l and ok_r:
        slope_l = np.float64(a0 - ml) * np.float64(sw32) / np.float64(x0 - xl)
        slope_r = np.float64(mr - a1) * np.float64(sw32) / np.float64(xr - x1)
        bend = 0.5 * (slope_r - slope_l) / np.float64(half * (x1 + xr) - half * (xl + x0))
    elif ok_l:
        slope_l = np.float64(a0 - ml) * np.float64(sw32) / np.float64(x0 - xl)
        slope_own = np.float64(sw32) / np.float64(x1 - x0)
        bend = 0.5 * (slope_own - slope_l) / np.float64(half * (x1 + x0) - half * (xl + x0))
    else:
        slope_own = np.float64(sw32) / np.float64(x1 - x0)
        slope_r = np.float64(mr - a1) * np.float64(sw32) / np.float64(xr - x1)
        bend = 0.5 * (slope_r - slope_own) / np.float64(half * (x1 + xr) - half * (x0 + x1))
    if not (ok_l and ok_r):
        span = x1 - x0
        noise = (sw32 / span) * edge_noise
        if abs(np.float32(0.25) * (span * span) * bend) < noise:
            return np.float32(0.0)
    if not np.isfinite(bend) or not (x1 - x0 >= np.float32(6.0)):
        return np.float32(0.0)
    return np.float32(bend)


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
align_rows, row_edges, interpolate_rows, median_level = deferring_interrupts(
    align_rows, row_edges, interpolate_rows, median_level
)
