"""Compiled (Numba) kernel for the sub-pixel stripe-edge refinement of
:mod:`slscan.decode.subpixel`: the same arithmetic, one pass per camera row, without the dozen
full-image temporaries the NumPy version needs (the decode benchmark showed those make
sub-pixel Gray decoding 4× slower than integer decoding). Import fails cleanly where Numba
is missing; the NumPy version is then used.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def refine_rows(value, mask, diffs, bits, var_d, max_span):  # pragma: no cover - compiled
    """Per row: edges between neighbours decoding to c and c+1, located at the zero crossing
    of the bit Gray code flips there; pixels between two edges interpolated. Arguments and
    results as :func:`slscan.decode.subpixel.refine_from_edges` (along axis 1)."""
    H, W = value.shape
    refined = np.empty((H, W), np.float32)
    ok = np.zeros((H, W), np.bool_)
    sigma = np.empty((H, W), np.float32)
    fallback = np.float32(np.sqrt(1.0 / 12.0))
    pos = np.empty(W, np.float64)
    bound = np.empty(W, np.float64)
    sig = np.empty(W, np.float64)
    idx = np.empty(W, np.int64)
    for y in range(H):
        for x in range(W):
            refined[y, x] = value[y, x]
            sigma[y, x] = fallback
        n = 0
        for x in range(W - 1):
            if not (mask[y, x] and mask[y, x + 1]):
                continue
            a = value[y, x]
            b = value[y, x + 1]
            if abs(a - b) != 1:
                continue
            hi = max(a, b)
            t = 0
            while ((hi >> t) & 1) == 0 and t < bits:
                t += 1
            plane = bits - 1 - t
            d0 = diffs[plane, y, x]
            d1 = diffs[plane, y, x + 1]
            if d0 * d1 >= 0:
                continue
            f = d0 / (d0 - d1)
            pos[n] = x + f
            bound[n] = hi - 0.5
            sig[n] = np.sqrt(var_d[y, x] * (1 - f) ** 2 + var_d[y, x + 1] * f * f) / abs(d0 - d1)
            idx[n] = x
            n += 1
        for k in range(n - 1):
            xl, xr = pos[k], pos[k + 1]
            bl, br = bound[k], bound[k + 1]
            span = xr - xl
            if abs(br - bl) != 1 or span <= 0 or span > max_span:
                continue
            low = min(bl, br) + 0.5
            for x in range(idx[k] + 1, idx[k + 1] + 1):
                if not mask[y, x] or value[y, x] != low:
                    continue
                w = (x - xl) / span
                refined[y, x] = bl + w * (br - bl)
                sigma[y, x] = np.sqrt(((1 - w) * sig[k]) ** 2 + (w * sig[k + 1]) ** 2) / span
                ok[y, x] = True
    return refined, ok, sigma
