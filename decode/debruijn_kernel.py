"""Compiled (Numba) kernel for the De Bruijn decoder's dynamic-programming alignment
(:meth:`slscan.decode.debruijn.DeBruijn._align`): the same recurrences and backtrack, one
camera row at a time in a few row-sized buffers, where the NumPy version keeps an
``edges × rows × symbols`` table (the decode benchmark: 0.4 s of a 0.6 s one-shot decode at
640×512). Import fails cleanly where Numba is missing; the NumPy version is then used.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(parallel=True, cache=True)
def align_rows(vecs, counts, expected, taken, threshold, bonus, passes):  # pragma: no cover
    """Arguments and result as ``DeBruijn._align`` (``vecs`` R×m×3 float32, ``counts`` R,
    ``expected`` N×3 float32, ``taken`` R×m int64; ``threshold``, ``bonus`` float32), run
    ``passes`` times (each pass aligns the edges the previous ones left), rows in parallel."""
    R, m = vecs.shape[0], vecs.shape[1]
    N = expected.shape[0]
    out = taken.copy()
    for r in prange(R):
        S = np.empty((m + 1, N + 1), np.float32)
        chained = np.zeros((m + 1, N + 1), np.bool_)
        M = np.empty(N + 1, np.float32)
        new_m = np.empty(N + 1, np.float32)
        used = np.zeros(N, np.bool_)
        sim = np.empty(N, np.float32)
        for _ in range(passes):
            _align_row(
                vecs, counts, expected, out, threshold, bonus, r, S, chained, M, new_m, used, sim
            )
    return out


@njit(inline="always")
def _align_row(
    vecs, counts, expected, out, threshold, bonus, r, S, chained, M, new_m, used, sim
):  # pragma: no cover - compiled
    """One pass of the alignment of row ``r``, in place in ``out`` (on entry: the edges
    already taken, ``>= 0``); the rest are the row's work buffers."""
    m = vecs.shape[1]
    N = expected.shape[0]
    ninf = np.float32(-np.inf)
    used[:] = False
    for i in range(m):
        if out[r, i] >= 0:
            used[out[r, i]] = True
    S[0, :] = 0.0
    M[:] = ninf
    chained[:, :] = False
    for i in range(m):
        ok = out[r, i] < 0 and i < counts[r]
        for j in range(N):
            s = (
                vecs[r, i, 0] * expected[j, 0]
                + vecs[r, i, 1] * expected[j, 1]
                + vecs[r, i, 2] * expected[j, 2]
            ) - threshold
            sim[j] = s if (ok and not used[j] and s > 0) else ninf
        new_m[0] = ninf
        for j in range(N):
            chain = M[j] + bonus
            fresh = S[i, j]
            new_m[j + 1] = sim[j] + max(chain, fresh)
            chained[i + 1, j + 1] = chain > fresh
        best = ninf
        for j in range(N + 1):
            M[j] = new_m[j]
            cur = max(S[i, j], M[j])
            best = max(best, cur)
            S[i + 1, j] = best
    i, j = m, N
    in_chain = False
    for _ in range(m + N):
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
