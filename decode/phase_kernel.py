"""Compiled (Numba) kernel of the phase-shift decoder with Gray-code unwrapping
(:meth:`slscan.decode.phase_shift.PhaseShift.decode`): the Gray code of half periods, the
least-squares phase of the N shifted frames, temporal unwrapping, the predicted σ and the
validity of one axis in one pass over the frame stack, read in its own type; rows run in
parallel. The same arithmetic as the NumPy path (which the tests hold it equal to) up to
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

MODULATED = np.uint8(1)
VALID = np.uint8(2)
TWO_PI = 2.0 * np.pi
TAN_PI_8 = np.sqrt(2.0) - 1.0
# atan(z) = z·P(z²) on |z| ≤ tan(π/8): Chebyshev least squares of atan(√t)/√t on 0 ≤ t ≤
# tan²(π/8) (400 nodes), as a power series in t; its error is below 1e-11 rad.
ATAN_P = (
    0.9999999999791286,
    -0.3333333212787793,
    0.19999885898600903,
    -0.14281639257602574,
    0.11041054140834364,
    -0.08459109066477767,
    0.047129970812168735,
)


@njit(inline="always")
def atan2(y, x):  # pragma: no cover - compiled
    """``arctan2(y, x)`` of finite float64 values to 1e-11 rad: a polynomial after reducing
    to the first octant, in selects rather than branches so that the pixel loop stays
    vectorised (1.3 M values: 3.4 ms, the library call 42 ms — 44 % of the phase kernel).
    Rounded to float32 it is the library's phase but in rare ties (195 of 4 M, by 1 ulp).
    Both zero gives 0, and −0.0 counts as +0.0 (the phase is taken modulo 2π anyway)."""
    ax, ay = abs(x), abs(y)
    hi, lo = max(ax, ay), min(ax, ay)
    a = lo / hi if hi > 0 else 0.0
    big = a > TAN_PI_8  # atan a = π/4 + atan((a − 1)/(a + 1))
    z = (a - 1.0) / (a + 1.0) if big else a
    t = z * z
    c0, c1, c2, c3, c4, c5, c6 = ATAN_P
    r = z * (c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * (c5 + t * c6))))))
    r = r + 0.25 * np.pi if big else r
    r = 0.5 * np.pi - r if ay > ax else r
    r = np.pi - r if x < 0 else r
    return -r if y < 0 else r


@njit(parallel=True, cache=True, error_model="numpy")
def gray_unwrapped_axis(
    stack, scale, first, bits, steps, period, size, max_offset, min_modulation, max_sigma,
    noise_a, noise_b,
):  # fmt: skip
    """One axis: Gray bits at frames ``first, first + 2, …`` (pattern, inverse), then
    ``steps`` phase frames. Returns the projector coordinate ``x`` and its σ (H×W float32,
    projector px) and flags: MODULATED where the fringe amplitude reaches ``min_modulation``
    with no frame saturated, VALID where also the unwrapping is consistent (the unwrapped
    position within ``max_offset`` periods of the middle of its half-period stripe), ``x``
    lies on the projector and σ ≤ ``max_sigma``."""
    _, H, W = stack.shape
    x_out = np.empty((H, W), np.float32)
    sigma_out = np.empty((H, W), np.float32)
    flags = np.zeros((H, W), np.uint8)
    delta = TWO_PI * np.arange(steps) / steps
    sin_d = np.sin(delta).astype(np.float32)
    cos_d = np.cos(delta).astype(np.float32)
    sin2_d = np.sin(2 * delta).astype(np.float32)
    cos2_d = np.cos(2 * delta).astype(np.float32)
    inv_n = np.float32(1.0 / steps)
    phase0 = first + 2 * bits
    saturation = np.float32(0.999)
    for y in prange(H):
        code = np.zeros(W, np.int64)
        s = np.zeros(W, np.float32)
        c = np.zeros(W, np.float32)
        s2 = np.zeros(W, np.float32)
        c2 = np.zeros(W, np.float32)
        offset = np.zeros(W, np.float32)
        peak = np.zeros(W, np.float32)
        gray_bits_row(stack, scale, first, bits, y, code)
        for k in range(steps):
            f = stack[phase0 + k, y]
            for x in range(W):
                value = np.float32(f[x]) * scale
                s[x] += sin_d[k] * value
                c[x] += cos_d[k] * value
                s2[x] += sin2_d[k] * value
                c2[x] += cos2_d[k] * value
                offset[x] += inv_n * value
                peak[x] = max(peak[x], value)
        for x in range(W):
            half = gray_decode(code[x], bits)
            phase = np.float32(atan2(np.float64(s[x]), np.float64(c[x])))
            if phase < 0:
                phase = np.float32(phase + np.float32(TWO_PI))
            if phase >= np.float32(TWO_PI):
                phase = np.float32(0.0)
            r2 = np.float64(s[x]) * s[x] + np.float64(c[x]) * c[x]
            modulation = np.float32((2.0 / steps) * np.sqrt(r2))
            # cos 2φ and sin 2φ from the fit itself (φ = atan2(s, c)) rather than two more
            # transcendental calls per pixel (43 → 25 ms per axis; σ within 2e-7).
            inv_r2 = 1.0 / r2 if r2 > 0 else 0.0
            cos2 = (np.float64(c[x]) * c[x] - np.float64(s[x]) * s[x]) * inv_r2
            sin2 = 2.0 * np.float64(s[x]) * c[x] * inv_r2
            weighted = 0.5 * (steps * offset[x] - (cos2 * c2[x] + sin2 * s2[x]))
            # Temporal unwrapping with the complementary half-period rule.
            frac = phase / np.float32(TWO_PI)
            k1 = half >> 1
            k2 = (half + 1) >> 1
            k = k2 if frac < 0.25 else (k2 - 1 if frac >= 0.75 else k1)
            pos = (k + np.float64(frac)) * period
            centre = (half + 0.5) * period / 2
            consistent = abs(pos - centre) <= max_offset * period
            xp = pos - 0.5
            acc = noise_a * steps / 2 + noise_b * max(np.float32(weighted), np.float32(0.0))
            sigma = np.sqrt(acc) * (2.0 / steps) / modulation * (period / TWO_PI)
            modulated = modulation >= min_modulation and peak[x] < saturation
            flag = MODULATED if modulated else np.uint8(0)
            if modulated and consistent and -0.5 < xp < size - 0.5 and sigma <= max_sigma:
                flag |= VALID
            x_out[y, x] = xp
            sigma_out[y, x] = sigma
            flags[y, x] = flag
    return x_out, sigma_out, flags


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
gray_unwrapped_axis = deferring_interrupts(gray_unwrapped_axis)
