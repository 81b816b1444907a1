"""Compiled (Numba) kernels of the Gray-code decoder (:mod:`slscan.decode.gray`): the same
arithmetic as its NumPy path, fused into one pass over the frame stack per axis, reading the
frames in their own type (uint8/uint16/float32) instead of a float32 copy and a dozen
full-size temporaries. Rows run in parallel. Import fails cleanly where Numba is missing;
the NumPy path is then used (``SLSCAN_NO_NUMBA=1`` forces it; the tests hold both equal).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts

VALID = np.uint8(1)
ON_EDGE = np.uint8(2)


@njit(inline="always")
def gray_decode(code, bits):  # pragma: no cover - compiled
    """The value of a Gray ``code`` of at most 64 ``bits``: the XOR of all its right shifts,
    in six fixed steps (shifts beyond ``bits`` add zeros). Without a loop of its own, the
    pixel loop around it vectorises (a loop until ``shift ≥ bits`` kept it scalar)."""
    value = code
    value ^= value >> 1
    value ^= value >> 2
    value ^= value >> 4
    value ^= value >> 8
    value ^= value >> 16
    value ^= value >> 32
    return value


@njit(inline="always")
def gray_bits_row(stack, scale, first, bits, y, code):  # pragma: no cover - compiled
    """Shift the signs of row ``y``'s pattern − inverse differences of the bit planes at
    frames ``first, first + 2, …`` (most significant first) into ``code`` (W int64, zeros
    on entry); pixels inner, so the loop vectorises. :func:`gray_decode` of each entry gives
    its value."""
    W = code.shape[0]
    for i in range(bits):
        p = stack[first + 2 * i, y]
        q = stack[first + 2 * i + 1, y]
        for x in range(W):
            d = np.float32(p[x]) * scale - np.float32(q[x]) * scale
            code[x] = (code[x] << 1) | np.int64(d > 0)


@njit(inline="always")
def _popcount(x):  # pragma: no cover - compiled
    """Set bits of a non-negative int32, by the parallel bit count (no loop: the pixel loop
    around it vectorises)."""
    x = x - ((x >> 1) & 0x55555555)
    x = (x & 0x33333333) + ((x >> 2) & 0x33333333)
    x = (x + (x >> 4)) & 0x0F0F0F0F
    return (x * 0x01010101) >> 24 & 0xFF


@njit(inline="always")
def _axis_row(
    stack,
    scale,
    first,
    bits,
    size,
    edge_margin,
    base,
    base_margin,
    robust,
    y,
    contrast,
    lit,
    value,
    flags,
):  # pragma: no cover - compiled
    """Row ``y`` of one encoded axis (see :func:`axis_codes`) into ``value`` (W int32) and
    ``flags`` (W uint8), from the row's white − black ``contrast`` (W float32) and whether
    each pixel is ``lit`` (W bool)."""
    W = contrast.shape[0]
    full = (1 << bits) - 1
    others = full & ~(1 << base) if base >= 0 else 0
    base_plane = bits - 1 - base
    # Bit planes outer, pixels inner: the inner loops vectorise.
    threshold = np.empty(W, np.float32)
    code = np.zeros(W, np.int32)
    partial_bit = np.zeros(W, np.int32)
    base_diff = np.zeros(W, np.float32)
    for x in range(W):
        threshold[x] = edge_margin * contrast[x]
    for i in range(bits):
        p = stack[first + 2 * i, y]
        q = stack[first + 2 * i + 1, y]
        for x in range(W):
            d = np.float32(p[x]) * scale - np.float32(q[x]) * scale
            code[x] = (code[x] << 1) | np.int32(d > 0)
            partial_bit[x] = (partial_bit[x] << 1) | np.int32(abs(d) < threshold[x])
        if i == base_plane:
            for x in range(W):
                base_diff[x] = np.float32(p[x]) * scale - np.float32(q[x]) * scale
    # Selects and non-short-circuit tests (branches kept this loop scalar: 13.8 → 9.1 ms for
    # both axes at 1.3 MP on 2 threads); the base plane's loop apart.
    if base >= 0:
        for x in range(W):
            cx = code[x]
            pb = partial_bit[x]
            cx ^= ((cx >> base) & 1) * others
            inv = np.float32(1.0) / contrast[x] if lit[x] else np.float32(0.0)
            on_edge = abs(base_diff[x]) * inv < base_margin
            # A partial base bit is the edge the XOR code's bridging handles: only it counts.
            pb = (1 << base) if (pb >> base) & 1 else pb
            _finish_code(cx, pb, bits, size, robust, lit[x], on_edge, value, flags, x)
    else:
        for x in range(W):
            cx, pb = code[x], partial_bit[x]
            _finish_code(cx, pb, bits, size, robust, lit[x], False, value, flags, x)


@njit(inline="always")
def _finish_code(cx, pb, bits, size, robust, lit, on_edge, value, flags, x):  # pragma: no cover
    """Pixel ``x``'s value from its Gray code ``cx`` and its flags: VALID where it is lit, its
    value lies below ``size`` and (``robust``) at most one bit is partial (``pb``: a bit per
    plane), the one Gray code flips towards a neighbouring value; ON_EDGE from ``on_edge``."""
    partial = _popcount(pb)
    v = gray_decode(cx, bits)
    to_next = ((v + 1) ^ ((v + 1) >> 1)) ^ cx
    to_prev = ((v - 1) ^ ((v - 1) >> 1)) ^ cx if v > 0 else 0
    edge_ok = (partial == 0) | ((partial == 1) & ((pb == to_next) | (pb == to_prev)))
    valid = lit & (edge_ok | (not robust)) & (v < size)
    value[x] = v
    flags[x] = (VALID if valid else np.uint8(0)) | (ON_EDGE if on_edge else np.uint8(0))


@njit(inline="always")
def _contrast_row(stack, scale, min_contrast, y, contrast, lit):  # pragma: no cover - compiled
    """Row ``y``'s white − black (frames 0 and 1) into ``contrast`` and whether it reaches
    ``min_contrast`` into ``lit``; returns how many do."""
    n = 0
    for x in range(contrast.shape[0]):
        c = np.float32(stack[0, y, x]) * scale - np.float32(stack[1, y, x]) * scale
        contrast[x] = c
        lit[x] = c >= min_contrast
        n += lit[x]
    return n


@njit(parallel=True, cache=True, error_model="numpy")
def axis_codes(
    stack, scale, first, bits, size, min_contrast, edge_margin, base, base_margin, robust
):  # pragma: no cover - compiled
    """One encoded axis: bits ``first, first + 2, …`` (pattern, inverse; most significant
    first) of ``stack`` (N×H×W, values × ``scale`` in [0, 1]).

    Returns the decoded projector coordinate (H×W int32); where it is valid (bool: the pixel
    is lit, white − black ≥ ``min_contrast``, its code is below ``size`` and, with
    ``robust``, at most one bit is partial, the one Gray code flips towards a neighbouring
    value); where it is on an edge of the XOR base plane (bool: ``base`` ≥ 0 keeps less than
    ``base_margin`` of the contrast); and how many pixels are lit."""
    _, H, W = stack.shape
    value = np.empty((H, W), np.int32)
    valid = np.empty((H, W), np.bool_)
    on_edge = np.empty((H, W), np.bool_)
    n_lit = 0
    for y in prange(H):
        contrast = np.empty(W, np.float32)
        lit = np.empty(W, np.bool_)
        flags = np.empty(W, np.uint8)
        n_lit += _contrast_row(stack, scale, min_contrast, y, contrast, lit)
        _axis_row(
            stack, scale, first, bits, size, edge_margin, base, base_margin, robust, y,
            contrast, lit, value[y], flags,
        )  # fmt: skip
        for x in range(W):
            valid[y, x] = (flags[x] & VALID) != 0
            on_edge[y, x] = (flags[x] & ON_EDGE) != 0
    return value, valid, on_edge, n_lit


@njit(parallel=True, cache=True, error_model="numpy")
def integer_decode(
    stack, scale, axes, min_contrast, edge_margin, base_margin, robust, sigma_ref
):  # pragma: no cover - compiled
    """The whole integer decode in one pass over the frames: per pixel the white and black
    levels, both axes' codes as :func:`axis_codes` decodes them (``axes``: one row per axis,
    ``first, bits, size, base``; bits 0 for an axis not encoded), the mask (lit and every
    encoded axis VALID, off an XOR base-plane edge), the coordinates as float32 with σ =
    1/√12 and the confidence of :func:`slscan.decode.correspondence_kernel.finish` (NaN and
    0 outside the mask; NaN everywhere for an axis not encoded).

    Returns ``(u, v, sigma_u, sigma_v, confidence, mask, white, black, n_lit)``."""
    _, H, W = stack.shape
    u = np.empty((H, W), np.float32)
    v = np.empty((H, W), np.float32)
    sigma_u = np.empty((H, W), np.float32)
    sigma_v = np.empty((H, W), np.float32)
    conf = np.empty((H, W), np.float32)
    mask = np.empty((H, W), np.bool_)
    white = np.empty((H, W), np.float32)
    black = np.empty((H, W), np.float32)
    nan = np.float32(np.nan)
    sigma = np.float32(np.sqrt(1.0 / 12.0))
    ref = np.float32(sigma_ref)
    confident = ref / (ref + sigma)
    col_bits, row_bits = axes[0, 1], axes[1, 1]
    col_base, row_base = axes[0, 3], axes[1, 3]
    n_lit = 0
    for y in prange(H):
        contrast = np.empty(W, np.float32)
        lit = np.empty(W, np.bool_)
        n_lit += _contrast_row(stack, scale, min_contrast, y, contrast, lit)
        col = np.zeros(W, np.int32)
        row = np.zeros(W, np.int32)
        # Where an axis is not encoded, its flags pass every pixel (and its coordinate is NaN).
        col_flags = np.full(W, VALID, np.uint8)
        row_flags = np.full(W, VALID, np.uint8)
        if col_bits > 0:
            _axis_row(
                stack, scale, axes[0, 0], col_bits, axes[0, 2], edge_margin, col_base,
                base_margin, robust, y, contrast, lit, col, col_flags,
            )  # fmt: skip
        if row_bits > 0:
            _axis_row(
                stack, scale, axes[1, 0], row_bits, axes[1, 2], edge_margin, row_base,
                base_margin, robust, y, contrast, lit, row, row_flags,
            )  # fmt: skip
        for x in range(W):
            white[y, x] = np.float32(stack[0, y, x]) * scale
            black[y, x] = np.float32(stack[1, y, x]) * scale
            # VALID includes lit; XOR codes drop pixels on a base-plane edge.
            ok = (col_flags[x] & row_flags[x] & VALID) != 0
            ok &= ((col_flags[x] | row_flags[x]) & ON_EDGE) == 0
            mask[y, x] = ok
            conf[y, x] = confident if ok else np.float32(0.0)
            u[y, x] = np.float32(col[x]) if ok and col_bits > 0 else nan
            v[y, x] = np.float32(row[x]) if ok and row_bits > 0 else nan
            sigma_u[y, x] = sigma if ok and col_bits > 0 else nan
            sigma_v[y, x] = sigma if ok and row_bits > 0 else nan
    return u, v, sigma_u, sigma_v, conf, mask, white, black, n_lit


@njit(inline="always")
def _index(line, i, along_rows):  # pragma: no cover - compiled
    """(y, x) of pixel ``i`` of a line, as unsigned integers: Numba guards every signed index
    against negative wrap-around, which cost a third of the refinement's time."""
    a = np.uint64(line)
    b = np.uint64(i)
    return (a, b) if along_rows else (b, a)


@njit(inline="always")
def _flipped_plane(hi, first, bits):  # pragma: no cover - compiled
    """The frame of the bit plane Gray code flips between ``hi − 1`` and ``hi``: ``hi``'s
    trailing zeros (at most ``bits``) counted from the most significant plane at ``first``."""
    t = 0
    while ((hi >> t) & 1) == 0 and t < bits:
        t += 1
    return np.uint64(first + 2 * (bits - 1 - t))


@njit(inline="always")
def _difference_variance(white, black, y, x, noise_a, noise_b):  # pragma: no cover - compiled
    """The noise variance of pixel (y, x)'s pattern − inverse difference, 2σ²(level) with
    σ² = ``noise_a + noise_b·level`` (float32) and level the pair's mean, (white + black) / 2
    (fractions of full scale), computed where an edge reads it: a whole map of it was 5 MB
    of a 1.3 MP decode's peak memory."""
    level = np.float32(0.5) * (white[y, x] + black[y, x])
    return np.float32(2.0) * (noise_a + noise_b * max(level, np.float32(0.0)))


@njit(inline="always")
def _crossing(d0, d1, var0, var1):  # pragma: no cover - compiled
    """Where a pattern − inverse difference crosses zero between two neighbours (``d0``,
    ``d1`` of opposite sign; noise variances ``var0``, ``var1``): the fraction of the way from
    the first, and its variance (px²; one square root per pixel later, not one per edge too)."""
    f = d0 / (d0 - d1)
    step = abs(d0 - d1)
    return f, (var0 * (1 - f) ** 2 + var1 * f * f) / (step * step)


@njit(inline="always")
def _fill_stretch(
    value, mask, line, along_rows, il, xl, bl, sl, i, xr, br, sr, max_span, refined, ok, sigma
):  # pragma: no cover - compiled
    """Interpolate the pixels ``il + 1 … i`` of a line between two consecutive edges (at
    positions ``xl``, ``xr``, bounds ``bl``, ``br``, variances ``sl``, ``sr``) where the
    edges bound one projector pixel less than ``max_span`` camera pixels apart, for the
    pixels decoded as that projector pixel."""
    span = xr - xl
    if abs(br - bl) != 1 or span <= 0 or span > max_span:
        return
    low = min(bl, br) + 0.5
    inv_span = 1.0 / span
    for j in range(il + 1, i + 1):
        y, x = _index(line, j, along_rows)
        if not mask[y, x] or value[y, x] != low:
            continue
        w = (j - xl) * inv_span
        refined[y, x] = bl + w * (br - bl)
        var = (1 - w) * (1 - w) * sl + w * w * sr
        sigma[y, x] = np.sqrt(var) * inv_span
        ok[y, x] = True


@njit(inline="always")
def _refine_row(
    value,
    mask,
    stack,
    scale,
    flipped,
    first,
    bits,
    white,
    black,
    noise_a,
    noise_b,
    max_span,
    y,
    refined,
    ok,
    sigma,
):  # pragma: no cover - compiled
    """:func:`refine_lines` along image row ``y`` (whose start values are written), with the
    last edge's state in scalars (registers) rather than a block's arrays."""
    W = value.shape[1]
    n_codes = flipped.shape[0]
    row_value, row_mask = value[y], mask[y]
    xl = bl = sl = 0.0
    il = 0
    seen = False
    for i in range(W - 1):
        if not (row_mask[i] and row_mask[i + 1]):
            continue
        a = row_value[i]
        b = row_value[i + 1]
        if abs(a - b) != 1:
            continue
        hi = max(a, b)
        plane = flipped[np.uint64(hi)] if hi < n_codes else _flipped_plane(hi, first, bits)
        p = stack[plane, y]
        q = stack[plane + np.uint64(1), y]
        d0 = np.float32(p[i]) * scale - np.float32(q[i]) * scale
        d1 = np.float32(p[i + 1]) * scale - np.float32(q[i + 1]) * scale
        if d0 * d1 >= 0:
            continue
        var0 = _difference_variance(white, black, y, i, noise_a, noise_b)
        var1 = _difference_variance(white, black, y, i + 1, noise_a, noise_b)
        f, sr = _crossing(d0, d1, var0, var1)
        xr = i + f
        br = hi - 0.5
        first_edge = not seen
        seen = True
        x_left, b_left, s_left, i_left = xl, bl, sl, il
        xl, bl, sl, il = xr, br, sr, i
        if not first_edge:
            _fill_stretch(
                value, mask, y, True, i_left, x_left, b_left, s_left, i, xr, br, sr, max_span,
                refined, ok, sigma,
            )  # fmt: skip


@njit(parallel=True, cache=True, error_model="numpy")
def refine_lines(
    value, mask, stack, scale, first, bits, white, black, noise_a, noise_b, max_span, along_rows
):  # pragma: no cover - compiled
    """Sub-pixel refinement of one axis, as :func:`slscan.decode.subpixel.refine_rows` but
    reading each bit's pattern − inverse difference from ``stack`` (bit planes at ``first,
    first + 2, …``) and each edge pixel's noise variance of a difference from its white and
    black levels (H×W float32, fractions of full scale) and the noise model ``noise_a +
    noise_b·level`` (:func:`_difference_variance`). Along camera rows (``along_rows``, for
    projector columns) or along camera columns; lines run in parallel.

    Returns refined coordinate (float32), refined mask and σ (float32 projector px)."""
    H, W = value.shape
    # The bit Gray code flips between v − 1 and v: v's trailing zeros, from a table (the
    # loop that counted them mispredicted a branch at most edges).
    n_codes = 1 << bits
    flipped = np.empty(n_codes, np.uint64)
    for v in range(n_codes):
        flipped[v] = _flipped_plane(v, first, bits)
    n_lines = H if along_rows else W
    length = W if along_rows else H
    # Camera columns go in blocks of adjacent columns, row by row inside a block, so that the
    # reads stay along image rows in memory; 64 columns use whole cache lines of 8-bit frames
    # (16 used a quarter of each: 29 → 25 ms on 2 threads, 41 → 33 ms on one, at 1.3 MP).
    group = 1 if along_rows else 64
    refined = np.empty((H, W), np.float32)
    ok = np.empty((H, W), np.bool_)
    sigma = np.empty((H, W), np.float32)
    fallback = np.float32(np.sqrt(1.0 / 12.0))
    a32 = np.float32(noise_a)
    b32 = np.float32(noise_b)
    n_blocks = (n_lines + group - 1) // group
    for block in prange(n_blocks):
        l0 = np.int64(block) * group  # prange's index is unsigned: mixed with i it is a float
        g_n = min(group, n_lines - l0)
        if along_rows:  # one image row: loops of its own, which vectorise (a loop of one did not)
            y = np.uint64(l0)
            for x in range(length):
                refined[y, x] = value[y, x]
                sigma[y, x] = fallback
                ok[y, x] = False
            _refine_row(
                value, mask, stack, scale, flipped, first, bits, white, black, a32, b32,
                max_span, y, refined, ok, sigma,
            )  # fmt: skip
            continue
        # Each line's pixels start as the integer decode; the stretch between two consecutive
        # edges is interpolated as soon as its second edge is found (the last edge per line).
        # Per line of the block: the last edge's position, bound and variance, and its index
        # (−1: none yet), side by side.
        last = np.empty((group, 3), np.float64)
        last_idx = np.full(group, -1, np.int64)
        for i in range(length):
            for g in range(g_n):
                y, x = _index(l0 + g, i, along_rows)
                refined[y, x] = value[y, x]
                sigma[y, x] = fallback
                ok[y, x] = False
        for i in range(length - 1):
            for g in range(g_n):
                y0, x0 = _index(l0 + g, i, along_rows)
                y1, x1 = _index(l0 + g, i + 1, along_rows)
                if not (mask[y0, x0] and mask[y1, x1]):
                    continue
                a = value[y0, x0]
                b = value[y1, x1]
                if abs(a - b) != 1:
                    continue
                hi = max(a, b)
                plane = flipped[np.uint64(hi)] if hi < n_codes else _flipped_plane(hi, first, bits)
                d0 = np.float32(stack[plane, y0, x0]) * scale - (
                    np.float32(stack[plane + np.uint64(1), y0, x0]) * scale
                )
                d1 = np.float32(stack[plane, y1, x1]) * scale - (
                    np.float32(stack[plane + np.uint64(1), y1, x1]) * scale
                )
                if d0 * d1 >= 0:
                    continue
                var0 = _difference_variance(white, black, y0, x0, a32, b32)
                var1 = _difference_variance(white, black, y1, x1, a32, b32)
                f, sr = _crossing(d0, d1, var0, var1)
                xl, bl, sl, il = last[g, 0], last[g, 1], last[g, 2], last_idx[g]
                xr = i + f
                br = hi - 0.5
                last[g, 0] = xr
                last[g, 1] = br
                last[g, 2] = sr
                last_idx[g] = i
                if il < 0:
                    continue
                _fill_stretch(
                    value, mask, l0 + g, along_rows, il, xl, bl, sl, i, xr, br, sr, max_span,
                    refined, ok, sigma,
                )  # fmt: skip
    return refined, ok, sigma


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
axis_codes, integer_decode, refine_lines = deferring_interrupts(
    axis_codes, integer_decode, refine_lines
)
