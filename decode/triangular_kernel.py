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

from ..compiled import deferring_interrupts
from .gray_kernel import gray_bits_row, gray_decode

VALID = np.uint8(1)


@njit(parallel=True, cache=True, error_model="numpy")
def ratio_axis(
    stack, scale, first, bits, steps, a, b, pitch, size, max_offset, sigma_scale, floor,
    max_misfit, max_sigma, noise_a, noise_b, min_contrast,
):  # fmt: skip  # pragma: no cover - compiled
    """One axis: Gray bits at frames ``first, first + 2, …`` (pattern, inverse), then
    ``steps`` triangular frames; ``a``, ``b`` (2N × N) the regions' linear models
    (:func:`slscan.decode.triangular.region_models`). Returns the projector coordinate and
    its σ (H×W float32) and flags: VALID where the pixel is lit and unsaturated, fits the
    model within the misfit allowed, unwraps consistently onto the projector and has
    σ ≤ ``max_sigma``."""
    _, H, W = stack.shape
    x_out = np.empty((H, W), np.float32)
    sigma_out = np.empty((H, W), np.float32)
    flags = np.zeros((H, W), np.uint8)
    n_reg = 2 * steps
    norm = np.empty(n_reg, np.float64)
    for rho in range(n_reg):
        norm[rho] = np.sum(b[rho] ** 2)
    tri0 = first + 2 * bits
    a32 = np.float32(noise_a)
    b32 = np.float32(noise_b)
    for y in prange(H):
        code = np.zeros(W, np.int64)
        samples = np.empty((steps, W), np.float32)
        inv_c = np.empty(W, np.float32)
        var_sum = np.zeros(W, np.float32)
        saturated = np.zeros(W, np.bool_)
        best_s = np.zeros(W, np.float64)
        best_r = np.full(W, np.inf)
        num = np.empty(W, np.float64)
        pos_s = np.empty(W, np.float64)
        resid = np.empty(W, np.float64)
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
            # Each region's least-squares position and residual, as row vectors (an inner
            # loop over the steps would not vectorise).
            for rho in range(n_reg):
                lo, hi = rho / n_reg, (rho + 1) / n_reg
                num[:] = 0.0
                for k in range(steps):
                    ak, bk = a[rho, k], b[rho, k]
                    for x in range(W):
                        num[x] += bk * (samples[k, x] - ak)
                for x in range(W):
                    pos_s[x] = min(max(num[x] / norm[rho], lo), hi)
                resid[:] = 0.0
                for k in range(steps):
                    ak, bk = a[rho, k], b[rho, k]
                    for x in range(W):
                        e = samples[k, x] - ak - bk * pos_s[x]
                        resid[x] += e * e
                for x in range(W):
                    better = resid[x] < best_r[x]
                    best_s[x] = pos_s[x] if better else best_s[x]
                    best_r[x] = resid[x] if better else best_r[x]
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
