"""Compiled (Numba) kernel of the triangular intensity-ratio decoder
(:meth:`slscan.decode.triangular.Triangular.decode`) (N = 2, 3, 4, 6): the half-period
Gray code, the normalised samples, the least-squares region fit, temporal unwrapping, σ and
the misfit test of one axis in one pass over the frame stack, read in its own type; rows run
in parallel. The same arithmetic as the NumPy path (which the tests hold it equal to) up to
float rounding. Import fails cleanly where Numba is missing; the NumPy path is then used.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts, drop_stale_cache
from . import gray_kernel
from .gray_kernel import gray_bits_row, gray_decode

# This module's kernels inline gray_kernel's helpers: compiled afresh when those change.
drop_stale_cache(__file__, gray_kernel.__file__)

VALID = np.uint8(1)
TIE = 1e-12  # residuals this close tie: see slscan.decode.triangular.TIE


@njit(inline="always")
def _tie_position(q, p):  # pragma: no cover - compiled
    """:func:`slscan.decode.triangular.tie_position` of one pixel."""
    m = 0.5 * (p + q + 1.0)
    across = m - 1.0 if m >= 1.0 else m
    return across if abs(p - q) > 0.5 else 0.5 * (p + q)


@njit(inline="always")
def _dot3(samples, x, c0, c1, c2):  # pragma: no cover - compiled
    """Σ c_k·samples[k, x] over the first three sample rows, in float64, k = 0, 1, 2."""
    return (
        c0 * np.float64(samples[0, x])
        + c1 * np.float64(samples[1, x])
        + c2 * np.float64(samples[2, x])
    )


@njit(inline="always")
def _dot6(samples, x, c0, c1, c2, c3, c4, c5):  # pragma: no cover - compiled
    """Σ c_k·samples[k, x] over the six sample rows, in float64, in the order k = 0 … 5 (the
    order of :func:`_dot3` for the first three: rows of zeros beyond them add exactly 0)."""
    return (
        _dot3(samples, x, c0, c1, c2)
        + c3 * np.float64(samples[3, x])
        + c4 * np.float64(samples[4, x])
        + c5 * np.float64(samples[5, x])
    )


@njit(inline="always")
def _fit_region(base, fit, num, nb, lo, hi, best_s, best_r, x):  # pragma: no cover
    """One region's least-squares position ``fit`` clamped to ``[lo, hi]`` and its residual
    ``base − 2p·num + p²·nb`` for pixel ``x`` (``base = Σs² − 2·Σa·s + Σa²``, ``fit =
    num/nb``: both shared by the regions of a line), kept in ``best_s``/``best_r`` where it
    fits better (or ties: the boundary)."""
    p = min(max(fit, lo), hi)
    r = base - 2.0 * p * num + p * p * nb
    r = max(r, 0.0)  # an exact fit can round below zero
    # Selects and unconditional stores, not branches: the loop vectorises.
    q, r0 = best_s[x], best_r[x]
    better = r < r0 - TIE
    tie = r <= r0 + TIE
    best_s[x] = p if better else (_tie_position(q, p) if tie else q)
    best_r[x] = r if better else r0


@njit(parallel=True, cache=True, error_model="numpy")
def ratio_axis(
    stack, scale, first, bits, steps, a, b, sums, span, pitch, size, max_offset,
    sigma_scale, floor, max_misfit, max_sigma, noise_a, noise_b, min_contrast,
):  # fmt: skip  # pragma: no cover - compiled
    """One axis: Gray bits at frames ``first, first + 2, …`` (pattern, inverse), then
    ``steps`` triangular frames; ``a``, ``b`` (2N × N) the regions' linear models
    (:func:`slscan.decode.triangular.region_models`) and ``sums`` their Σb², Σa², Σab
    (:func:`~slscan.decode.triangular.region_sums`, 3 × 2N); ``span`` the consecutive
    regions on one line of the models (:func:`~slscan.decode.triangular.region_span`: 2 for
    N = 4 and 6, fitted together; 1 for N = 3). Returns the projector coordinate and its σ
    (H×W float32) and flags: VALID where the pixel is lit and unsaturated, fits the model
    within the misfit allowed, unwraps consistently onto the projector and has σ ≤
    ``max_sigma``."""
    _, H, W = stack.shape
    x_out = np.empty((H, W), np.float32)
    sigma_out = np.empty((H, W), np.float32)
    flags = np.zeros((H, W), np.uint8)
    n_reg = 2 * steps
    norm, sum_aa, sum_ab = sums[0], sums[1], sums[2]
    tri0 = first + 2 * bits
    # The models padded to six patterns with zeros (the region loop is written for six).
    a6 = np.zeros((n_reg, 6))
    b6 = np.zeros((n_reg, 6))
    a6[:, :steps] = a
    b6[:, :steps] = b
    a32 = np.float32(noise_a)
    b32 = np.float32(noise_b)
    for y in prange(H):
        code = np.zeros(W, np.int64)
        samples = np.zeros((6, W), np.float32)  # rows beyond ``steps`` stay zero
        inv_c = np.empty(W, np.float32)
        var_sum = np.zeros(W, np.float32)
        saturated = np.zeros(W, np.bool_)
        best_s = np.zeros(W, np.float64)
        best_r = np.full(W, np.inf)
        sq = np.empty(W, np.float64)
        # Frames (and regions) outer, pixels inner: the inner loops vectorise.
        gray_bits_row(stack, scale, first, bits, y, code)
        for x in range(W):
            contrast = np.float32(stack[0, y, x]) * scale - np.float32(stack[1, y, x]) * scale
            inv_c[x] = np.float32(1.0) / contrast if contrast >= min_contrast else 0.0
        for k in range(steps):
            f = stack[tri0 + k, y]
            for x in range(W):
                t = np.float32(f[x]) * scale
                black = np.float32(stack[1, y, x]) * scale
                saturated[x] |= t >= np.float32(0.999)
                var_sum[x] += a32 + b32 * max(t, np.float32(0.0))
                samples[k, x] = (t - black) * inv_c[x]
        if steps > 2:
            # Each region's least-squares position and residual from two dot products per
            # pixel (Σ(s − a − b·p)² = Σ(s − a)² − 2p·Σb(s − a) + p²·Σb²), one pass over the
            # row per line of the patterns (two regions share one for even N) with six
            # samples (zeros beyond ``steps``, which add exactly nothing): the products stay
            # in registers, and the loop vectorises.
            for x in range(W):
                s0, s1, s2 = samples[0, x], samples[1, x], samples[2, x]
                sq[x] = _dot6(samples, x, s0, s1, s2, samples[3, x], samples[4, x], samples[5, x])
            for line in range(n_reg // span):
                rho = line * span
                a0, a1, a2, a3, a4, a5 = a6[rho]
                b0, b1, b2, b3, b4, b5 = b6[rho]
                nb, aa, ab = norm[rho], sum_aa[rho], sum_ab[rho]
                lo, mid, hi = rho / n_reg, (rho + 1) / n_reg, (rho + span) / n_reg
                # Regions in order (ties resolve as in the NumPy path); a line's second
                # region (even N) from the same products. Two loops, not a branch in one:
                # each vectorises. Odd N is N = 3 (three samples), even N is 4 or 6 (six,
                # the last two zero for N = 4).
                if span == 1:
                    for x in range(W):
                        base = sq[x] - 2.0 * _dot3(samples, x, a0, a1, a2) + aa
                        num = _dot3(samples, x, b0, b1, b2) - ab
                        _fit_region(base, num / nb, num, nb, lo, hi, best_s, best_r, x)
                else:
                    for x in range(W):
                        base = sq[x] - 2.0 * _dot6(samples, x, a0, a1, a2, a3, a4, a5) + aa
                        num = _dot6(samples, x, b0, b1, b2, b3, b4, b5) - ab
                        fit = num / nb
                        _fit_region(base, fit, num, nb, lo, mid, best_s, best_r, x)
                        _fit_region(base, fit, num, nb, mid, hi, best_s, best_r, x)
        for x in range(W):
            white = np.float32(stack[0, y, x]) * scale
            black = np.float32(stack[1, y, x]) * scale
            lit = white - black >= min_contrast
            half = gray_decode(code[x], bits)
            if steps == 2:
                # Regions from the Gray code's half periods: continuous, no unwrap jumps.
                ratio = min(max(0.5 * (samples[0, x] - samples[1, x] + 1.0), 0.0), 1.0)
                frac = 0.5 * ratio if (half & 1) == 0 else 1.0 - 0.5 * ratio
                misfit = abs(samples[0, x] + samples[1, x] - 1.0) / 2
                xp = ((half >> 1) + frac) * pitch - 0.5
                consistent = True
            else:
                frac = best_s[x] - np.floor(best_s[x])
                misfit = np.sqrt(best_r[x] / steps)
                # Temporal unwrapping with the complementary half-period rule.
                k1 = half >> 1
                k2 = (half + 1) >> 1
                kk = k2 if frac < 0.25 else (k2 - 1 if frac >= 0.75 else k1)
                pos = (kk + frac) * pitch
                consistent = abs(pos - (half + 0.5) * pitch / 2) <= max_offset * pitch
                xp = pos - 0.5
            ic = inv_c[x]
            black_var = a32 + b32 * max(black, np.float32(0.0))
            var_y = var_sum[x] * ic * ic + black_var * (steps * ic * ic)
            sigma = np.sqrt(pitch * pitch * var_y / sigma_scale + floor * floor)
            allowed = max_misfit + 3.0 * np.sqrt(var_y / steps)
            if (
                lit
                and white < np.float32(0.999)
                and not saturated[x]
                and consistent
                and misfit <= allowed
                and -0.5 < xp < size - 0.5
                and sigma <= max_sigma
            ):
                flags[y, x] = VALID
            x_out[y, x] = xp
            sigma_out[y, x] = sigma
    return x_out, sigma_out, flags


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
ratio_axis = deferring_interrupts(ratio_axis)
