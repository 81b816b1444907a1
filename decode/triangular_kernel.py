"""Compiled (Numba) kernel of the triangular intensity-ratio decoder
(:meth:`slscan.decode.triangular.Triangular.decode`) (N = 2, 3, 4, 6): the half-period
Gray code, the normalised samples, the least-squares region fit, temporal unwrapping, σ and
the misfit test of one axis in one pass over the frame stack, read in its own type; rows run
in parallel. The same arithmetic as the NumPy path (which the tests hold it equal to) up to
float rounding. Import fails cleanly where Numba is missing; the NumPy path is then used.

The region fit takes the region of least residual in one vectorised pass over a row, and
applies the NumPy path's tie rule region by region only to the pixels where two residuals
lie close enough for it to matter (:func:`_best_region`): the same results bit for bit,
twice as fast for N = 6 as the rule applied to every pixel.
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


NEAR = 4 * TIE
"""Regions whose residuals lie this close may interact through the tie rule (see
:func:`_exact_fit`): a pixel with two such regions is fitted by that rule, region by region.
Twice the band in which the rule's decisions fall, for the rounding of the residuals
(about 1e-16 of them)."""


@njit(inline="always")
def _line_models(a6, b6, sums, n_reg, span, line):  # pragma: no cover - compiled
    """Line ``line``'s model as scalars: the six a and six b (zero beyond ``steps``), Σb²,
    Σa², Σab of its first region, and its regions' bounds: lo, the boundary between its two
    regions (its end for odd N), hi. A line beyond the models' (N = 4 has four lines) gets
    Σa² = ∞: every residual on it is ∞, which neither rule ever takes."""
    rho = line * span
    if rho >= n_reg:
        return (
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            1.0, np.inf, 0.0, 0.0, 0.5, 1.0,
        )  # fmt: skip
    return (
        a6[rho, 0], a6[rho, 1], a6[rho, 2], a6[rho, 3], a6[rho, 4], a6[rho, 5],
        b6[rho, 0], b6[rho, 1], b6[rho, 2], b6[rho, 3], b6[rho, 4], b6[rho, 5],
        sums[0, rho], sums[1, rho], sums[2, rho],
        rho / n_reg, (rho + 1) / n_reg, (rho + span) / n_reg,
    )  # fmt: skip


@njit(inline="always")
def _line_fit(s0, s1, s2, s3, s4, s5, sq, model):  # pragma: no cover - compiled
    """The least-squares position on one line of the models (unclamped) and the two sums
    its residual needs: ``base = Σs² − 2·Σa·s + Σa²`` and ``num = Σb·s − Σab``, so that the
    residual at position p is ``base − 2p·num + p²·Σb²``. Products in the order k = 0 … 5
    (samples beyond ``steps`` are zero and add exactly nothing)."""
    a0, a1, a2, a3, a4, a5, b0, b1, b2, b3, b4, b5, nb, aa, ab, _, _, _ = model
    base = sq - 2.0 * (a0 * s0 + a1 * s1 + a2 * s2 + a3 * s3 + a4 * s4 + a5 * s5) + aa
    num = (b0 * s0 + b1 * s1 + b2 * s2 + b3 * s3 + b4 * s4 + b5 * s5) - ab
    return base, num, num / nb


@njit(inline="always")
def _residual(base, num, nb, p):  # pragma: no cover - compiled
    r = base - 2.0 * p * num + p * p * nb
    return max(r, 0.0)  # an exact fit can round below zero


@njit(error_model="numpy")
def _tie_position(q, p):  # pragma: no cover - compiled
    """:func:`slscan.decode.triangular.tie_position` of one pixel."""
    m = 0.5 * (p + q + 1.0)
    across = m - 1.0 if m >= 1.0 else m
    return across if abs(p - q) > 0.5 else 0.5 * (p + q)


@njit(error_model="numpy")
def _tie_rule(p, r, best_s, best_r):  # pragma: no cover - compiled
    """The NumPy path's rule for the next region, position ``p`` and residual ``r``: it
    replaces the best so far where it fits better by more than :data:`TIE`, and where it
    ties, the position becomes the boundary between the two (:func:`_tie_position`)."""
    better = r < best_r - TIE
    tie = r <= best_r + TIE
    s = p if better else (_tie_position(best_s, p) if tie else best_s)
    return s, (r if better else best_r)


@njit(inline="always")
def _samples(samples, x):  # pragma: no cover - compiled
    """Pixel ``x``'s six samples (zero beyond ``steps``) in float64, and their Σs²."""
    s0 = np.float64(samples[0, x])
    s1 = np.float64(samples[1, x])
    s2 = np.float64(samples[2, x])
    s3 = np.float64(samples[3, x])
    s4 = np.float64(samples[4, x])
    s5 = np.float64(samples[5, x])
    return s0, s1, s2, s3, s4, s5, s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3 + s4 * s4 + s5 * s5


@njit(inline="always")
def _best_step(s0, s1, s2, s3, s4, s5, sq, model, span, state):  # pragma: no cover
    """:func:`_best_region`'s step through one line: ``state`` is (position and residual
    of the best region so far, the second least residual, whether a region lies near)."""
    best_s, best_r, second, near = state
    nb, lo, mid, hi = model[12], model[15], model[16], model[17]
    base, num, fit = _line_fit(s0, s1, s2, s3, s4, s5, sq, model)
    p = min(max(fit, lo), hi)
    r = _residual(base, num, nb, p)
    if span == 2:
        near |= (fit - mid) * (fit - mid) * nb <= 4.0 * NEAR
    better = r < best_r
    second = min(second, max(best_r, r))
    return (p if better else best_s), (r if better else best_r), second, near


@njit(inline="always")
def _best_region(samples, x, models, span):  # pragma: no cover - compiled
    """Pixel ``x``'s best region by residual alone, the six lines of ``models``
    (:func:`_line_models`) in one pass with everything in registers: its position, its
    residual, and whether another region's residual lies within :data:`NEAR` of it (then
    the tie rule may give another answer: :func:`_exact_fit` decides).

    Where no two regions lie that close the tie rule's every decision is a strict "better"
    or "worse", so it ends at the region of least residual: the same position and residual,
    bit for bit. A line's two regions (even N) share its fit, and the better of them is the
    fit clamped to the whole line (the same position either region takes); the other is
    near only where the fit lies within ``√(NEAR/Σb²)`` of their boundary, tested with twice
    that margin."""
    s0, s1, s2, s3, s4, s5, sq = _samples(samples, x)
    state = (0.0, np.inf, np.inf, False)
    # Six steps written out (a loop over the tuple stays a loop, and the pixels' does not
    # vectorise).
    state = _best_step(s0, s1, s2, s3, s4, s5, sq, models[0], span, state)
    state = _best_step(s0, s1, s2, s3, s4, s5, sq, models[1], span, state)
    state = _best_step(s0, s1, s2, s3, s4, s5, sq, models[2], span, state)
    state = _best_step(s0, s1, s2, s3, s4, s5, sq, models[3], span, state)
    state = _best_step(s0, s1, s2, s3, s4, s5, sq, models[4], span, state)
    best_s, best_r, second, near = _best_step(s0, s1, s2, s3, s4, s5, sq, models[5], span, state)
    # Written as "not far" so that a NaN residual (from NaN samples) is decided exactly too.
    return best_s, best_r, near | (not (second - best_r > NEAR))


@njit(error_model="numpy")
def _exact_step(s0, s1, s2, s3, s4, s5, sq, model, span, best_s, best_r):  # pragma: no cover
    """:func:`_exact_fit`'s step through one line's regions."""
    nb, lo, mid, hi = model[12], model[15], model[16], model[17]
    base, num, fit = _line_fit(s0, s1, s2, s3, s4, s5, sq, model)
    p = min(max(fit, lo), mid)
    best_s, best_r = _tie_rule(p, _residual(base, num, nb, p), best_s, best_r)
    if span == 2:
        p = min(max(fit, mid), hi)
        best_s, best_r = _tie_rule(p, _residual(base, num, nb, p), best_s, best_r)
    return best_s, best_r


@njit(error_model="numpy")
def _exact_fit(samples, x, models, span):  # pragma: no cover - compiled
    """Pixel ``x``'s position and residual by the NumPy path's rule (:func:`_tie_rule`),
    region by region in order; its arithmetic is :func:`_best_region`'s."""
    s0, s1, s2, s3, s4, s5, sq = _samples(samples, x)
    s, r = _exact_step(s0, s1, s2, s3, s4, s5, sq, models[0], span, 0.0, np.inf)
    s, r = _exact_step(s0, s1, s2, s3, s4, s5, sq, models[1], span, s, r)
    s, r = _exact_step(s0, s1, s2, s3, s4, s5, sq, models[2], span, s, r)
    s, r = _exact_step(s0, s1, s2, s3, s4, s5, sq, models[3], span, s, r)
    s, r = _exact_step(s0, s1, s2, s3, s4, s5, sq, models[4], span, s, r)
    return _exact_step(s0, s1, s2, s3, s4, s5, sq, models[5], span, s, r)


@njit(error_model="numpy")  # its own function: inlined, it took twice as long to compile
def _fit_row(samples, inv_c, models, span, best_s, best_r):  # pragma: no cover - compiled
    """Every pixel's region fit along a row: :func:`_best_region` in one vectorised pass,
    then :func:`_exact_fit` of the pixels it marks near a tie: exact 8-bit ties (about 1 %
    of a surface's pixels), and the unlit pixels (no contrast: ``inv_c`` 0), whose samples
    are all zero and tie by the patterns' symmetry — their fit is the same for all, found
    once."""
    W = best_s.shape[0]
    near = np.empty(W, np.bool_)
    for x in range(W):
        best_s[x], best_r[x], near[x] = _best_region(samples, x, models, span)
    unlit_s, unlit_r = _exact_fit(np.zeros((6, 1), np.float32), 0, models, span)
    for x in range(W):
        if near[x]:
            if inv_c[x] == 0:
                best_s[x], best_r[x] = unlit_s, unlit_r
            else:
                best_s[x], best_r[x] = _exact_fit(samples, x, models, span)


@njit(inline="always")
def _finish(
    stack, scale, y, x, xp, consistent, misfit, saturated, var_sum, inv_c, steps, pitch,
    size, sigma_scale, floor, max_misfit, max_sigma, a32, b32, min_contrast, x_out,
    sigma_out, flags,
):  # fmt: skip  # pragma: no cover - compiled
    """Pixel ``x`` of row ``y``: its σ from the noise of its samples and its flag, stored
    with its coordinate ``xp``."""
    white = np.float32(stack[0, y, x]) * scale
    black = np.float32(stack[1, y, x]) * scale
    ic = inv_c[x]
    black_var = a32 + b32 * max(black, np.float32(0.0))
    var_y = var_sum[x] * ic * ic + black_var * (steps * ic * ic)
    sigma = np.sqrt(pitch * pitch * var_y / sigma_scale + floor * floor)
    allowed = max_misfit + 3.0 * np.sqrt(var_y / steps)
    valid = (
        (white - black >= min_contrast)
        & (white < np.float32(0.999))
        & ~saturated[x]
        & consistent
        & (misfit <= allowed)
        & (-0.5 < xp)
        & (xp < size - 0.5)
        & (sigma <= max_sigma)
    )
    flags[y, x] = VALID if valid else np.uint8(0)
    x_out[y, x] = xp
    sigma_out[y, x] = sigma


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
    tri0 = first + 2 * bits
    # The models padded to six patterns with zeros (the region fit is written for six).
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
        best_r = np.zeros(W, np.float64)
        # Frames outer, pixels inner: the inner loops vectorise.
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
            models = (
                _line_models(a6, b6, sums, n_reg, span, 0),
                _line_models(a6, b6, sums, n_reg, span, 1),
                _line_models(a6, b6, sums, n_reg, span, 2),
                _line_models(a6, b6, sums, n_reg, span, 3),
                _line_models(a6, b6, sums, n_reg, span, 4),
                _line_models(a6, b6, sums, n_reg, span, 5),
            )
            _fit_row(samples, inv_c, models, span, best_s, best_r)
        # The validity test in selects and non-short-circuit `&`, the Gray values as int32
        # (AVX2 converts no int64 to float): the pixel loops vectorise (the tail of an axis at
        # 1.3 MP on 2 threads: about 12 → 4 ms).
        if steps == 2:
            for x in range(W):
                half = np.int32(gray_decode(code[x], bits))
                # Regions from the Gray code's half periods: continuous, no unwrap jumps.
                ratio = min(max(0.5 * (samples[0, x] - samples[1, x] + 1.0), 0.0), 1.0)
                frac = 0.5 * ratio if (half & 1) == 0 else 1.0 - 0.5 * ratio
                misfit = abs(samples[0, x] + samples[1, x] - 1.0) / 2
                xp = ((half >> 1) + frac) * pitch - 0.5
                _finish(
                    stack, scale, y, x, xp, True, misfit, saturated, var_sum, inv_c, steps,
                    pitch, size, sigma_scale, floor, max_misfit, max_sigma, a32, b32,
                    min_contrast, x_out, sigma_out, flags,
                )  # fmt: skip
        else:
            for x in range(W):
                half = np.int32(gray_decode(code[x], bits))
                frac = best_s[x] - np.floor(best_s[x])
                misfit = np.sqrt(best_r[x] / steps)
                # Temporal unwrapping with the complementary half-period rule.
                k1 = half >> 1
                k2 = (half + 1) >> 1
                kk = k2 if frac < 0.25 else (k2 - 1 if frac >= 0.75 else k1)
                pos = (kk + frac) * pitch
                consistent = abs(pos - (half + 0.5) * pitch / 2) <= max_offset * pitch
                _finish(
                    stack, scale, y, x, pos - 0.5, consistent, misfit, saturated, var_sum,
                    inv_c, steps, pitch, size, sigma_scale, floor, max_misfit, max_sigma, a32,
                    b32, min_contrast, x_out, sigma_out, flags,
                )  # fmt: skip
    return x_out, sigma_out, flags


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
ratio_axis = deferring_interrupts(ratio_axis)
