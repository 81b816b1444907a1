"""Compiled (Numba) assembly of the direct light-transport matrix
(:meth:`slscan.simulate.renderer.VirtualRig._precompute`): for every camera pixel, its
sub-sample hit points put on the exact float64 camera rays, projected into the projector,
split over the texels of the lookup (nearest, or bilinear with weights normalised over the
texels inside the image), duplicates summed and the row written in CSR order. Replaces the
NumPy gathers and SciPy's COO → CSR conversion of 36 entries per pixel (20 s of a 27 s
precompute at 1280×1024), with the same matrix up to float rounding.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts

MAX_ENTRIES = 64  # per camera pixel: up to 4 texels for each of up to 16 samples, unmerged
GRID = 64  # texels of a pixel's merge box: samples whose lookups fit it merge by index


@njit(inline="always")
def _unit(dx, dy):  # pragma: no cover - compiled
    """The unit vector along (dx, dy, 1)."""
    norm = np.sqrt(dx * dx + dy * dy + 1.0)
    return dx / norm, dy / norm, 1.0 / norm


@njit(inline="always")
def _slope(i, offset, centre, focal):  # pragma: no cover - compiled
    """The exact ray's slope along one image axis through coordinate ``i + offset`` (for
    x: ``(x + ox − cx) / fx``)."""
    return (i + offset - centre) / focal


@njit(inline="always")
def _exact_ray(x, y, ox, oy, cam):  # pragma: no cover - compiled
    """Unit direction of the exact float64 ray through image point (x + ox, y + oy)."""
    return _unit(_slope(x, ox, cam[2], cam[0]), _slope(y, oy, cam[3], cam[1]))


@njit(inline="always")
def _corner_weight(corner, fu, fv):  # pragma: no cover - compiled
    """Bilinear weight of a lookup's corner 0–3 (column step ``corner % 2``, row step
    ``corner // 2``) at fractional position (fu, fv)."""
    dc, dr = corner % 2, corner // 2
    return (fu if dc else 1 - fu) * (fv if dr else 1 - fv)


@njit(inline="always")
def _weight_inside(c0, r0, fu, fv, Wp, Hp):  # pragma: no cover - compiled
    """The bilinear weight of a lookup at texel corner (``c0``, ``r0``) that falls on the
    projector's ``Wp × Hp`` texels (each corner's share is divided by it: the light of a
    lookup past the edge goes to the texels inside)."""
    total = 0.0
    for corner in range(4):
        if 0 <= c0 + corner % 2 < Wp and 0 <= r0 + corner // 2 < Hp:
            total += _corner_weight(corner, fu, fv)
    return total


@njit(inline="always")
def _pixel_entries(
    along, values, ray_x, ray_y, y, x, KR, Kt, Wp, Hp, bilinear, count_only,
    tex, val, su, sv, sk, grid, seen,
):  # pragma: no cover - compiled  # fmt: skip
    """The merged (texel, value per channel) entries of camera pixel (y, x), sorted by texel,
    into ``tex``/``val``; returns their count (only the count with ``count_only``). The
    sub-samples' rays are ``(ray_x[k, x], ray_y[k, y], 1)``; ``su``, ``sv``, ``sk`` (one per
    sample), ``grid`` (GRID×C) and ``seen`` (GRID) are scratch.

    A pixel's samples lie within a texel or two of each other, except across a depth edge:
    their lookups are merged in a box of at most GRID texels (cell = texel, so no search and
    no sort: the box's cells are in texel order), otherwise by :func:`_merge_by_search`. Both
    add a texel's shares in the same order (sample, then corner): the same sums."""
    n_samples = along.shape[0]
    channels = val.shape[1]
    # The samples' projector coordinates, and the box of the lookups' first corners.
    m = 0
    c_lo, c_hi, r_lo, r_hi = np.inf, -np.inf, np.inf, -np.inf
    for k in range(n_samples):
        if not values[k, y, x, 0] > 0:
            continue
        # The exact ray of the sub-pixel; Mitsuba's float32 hit distance along it.
        dx, dy, dz = _unit(ray_x[k, x], ray_y[k, y])
        t = along[k, y, x]
        px, py, pz = t * dx, t * dy, t * dz
        uw = KR[0, 0] * px + KR[0, 1] * py + KR[0, 2] * pz + Kt[0]
        vw = KR[1, 0] * px + KR[1, 1] * py + KR[1, 2] * pz + Kt[1]
        ww = KR[2, 0] * px + KR[2, 1] * py + KR[2, 2] * pz + Kt[2]
        u, v = uw / ww, vw / ww
        su[m], sv[m], sk[m] = u, v, k
        m += 1
        c0 = np.floor(u) if bilinear else np.floor(u + 0.5)
        r0 = np.floor(v) if bilinear else np.floor(v + 0.5)
        # (NaN coordinates, which no texel takes, leave the box as it is.)
        c_lo = c0 if c0 < c_lo else c_lo
        c_hi = c0 if c0 > c_hi else c_hi
        r_lo = r0 if r0 < r_lo else r_lo
        r_hi = r0 if r0 > r_hi else r_hi
    reach = 1.0 if bilinear else 0.0  # the last corner's step
    c_lo, c_hi = max(c_lo, 0.0), min(c_hi + reach, Wp - 1.0)  # texels outside take nothing
    r_lo, r_hi = max(r_lo, 0.0), min(r_hi + reach, Hp - 1.0)
    if m == 0 or c_hi < c_lo or r_hi < r_lo:
        return 0
    box_w = c_hi - c_lo + 1
    if box_w * (r_hi - r_lo + 1) > GRID:
        return _merge_by_search(values, y, x, Wp, Hp, bilinear, tex, val, su, sv, sk, m)
    bw = np.int64(box_w)
    cells = bw * np.int64(r_hi - r_lo + 1)
    seen[:cells] = False
    for i in range(m):
        k, u, v = sk[i], su[i], sv[i]
        if bilinear:
            c0, r0 = np.floor(u), np.floor(v)
            fu, fv = u - c0, v - r0
            total = 0.0 if count_only else _weight_inside(c0, r0, fu, fv, Wp, Hp)
            for corner in range(4):
                cw = _corner_weight(corner, fu, fv)
                col, row = c0 + corner % 2, r0 + corner // 2
                if cw > 0 and 0 <= col < Wp and 0 <= row < Hp:
                    cell = np.int64(row - r_lo) * bw + np.int64(col - c_lo)
                    if count_only:
                        seen[cell] = True
                    else:
                        share = (cw / total) / n_samples
                        _accumulate(grid, seen, cell, values, k, y, x, share)
        else:
            col, row = np.floor(u + 0.5), np.floor(v + 0.5)
            if 0 <= col < Wp and 0 <= row < Hp:
                cell = np.int64(row - r_lo) * bw + np.int64(col - c_lo)
                if count_only:
                    seen[cell] = True
                else:
                    _accumulate(grid, seen, cell, values, k, y, x, 1.0 / n_samples)
    n = 0
    for cell in range(cells):
        if seen[cell]:
            if not count_only:
                tex[n] = np.int64((r_lo + cell // bw) * Wp + (c_lo + cell % bw))
                for c in range(channels):
                    val[n, c] = grid[cell, c]
            n += 1
    return n


@njit(inline="always")
def _accumulate(grid, seen, cell, values, k, y, x, scale):  # pragma: no cover - compiled
    """Add sample ``k``'s light × ``scale`` to a merge-box cell (the first share sets it)."""
    for c in range(grid.shape[1]):
        share = np.float64(values[k, y, x, c]) * scale
        grid[cell, c] = grid[cell, c] + share if seen[cell] else share
    seen[cell] = True


@njit
def _merge_by_search(
    values, y, x, Wp, Hp, bilinear, tex, val, su, sv, sk, m
):  # pragma: no cover - compiled
    """:func:`_pixel_entries` for samples spread too far for a merge box: each lookup's
    texel searched among the entries so far, then the entries sorted by texel."""
    channels = val.shape[1]
    n = 0
    for i in range(m):
        k, u, v = sk[i], su[i], sv[i]
        if bilinear:
            c0, r0 = np.floor(u), np.floor(v)
            fu, fv = u - c0, v - r0
            total = _weight_inside(c0, r0, fu, fv, Wp, Hp)
            for corner in range(4):
                cw = _corner_weight(corner, fu, fv)
                col, row = c0 + corner % 2, r0 + corner // 2
                if cw > 0 and 0 <= col < Wp and 0 <= row < Hp:
                    n = _add(tex, val, n, np.int64(row * Wp + col), values, k, y, x, cw / total)
        else:
            col, row = np.floor(u + 0.5), np.floor(v + 0.5)
            if 0 <= col < Wp and 0 <= row < Hp:
                n = _add(tex, val, n, np.int64(row * Wp + col), values, k, y, x, 1.0)
    # Insertion sort by texel (a handful of entries).
    for i in range(1, n):
        j = i
        while j > 0 and tex[j - 1] > tex[j]:
            tex[j - 1], tex[j] = tex[j], tex[j - 1]
            for c in range(channels):
                val[j - 1, c], val[j, c] = val[j, c], val[j - 1, c]
            j -= 1
    return n


@njit(inline="always")
def _add(tex, val, n, texel, values, k, y, x, share):  # pragma: no cover - compiled
    """Add sample ``k``'s light on ``texel`` (its values × ``share`` / samples) to the
    entries, merging with an existing entry of the same texel."""
    scale = share / values.shape[0]
    channels = val.shape[1]
    for i in range(n):
        if tex[i] == texel:
            for c in range(channels):
                val[i, c] += np.float64(values[k, y, x, c]) * scale
            return n
    if n >= tex.shape[0]:
        return n  # never at the default settings: MAX_ENTRIES covers 16 samples × 4 texels
    tex[n] = texel
    for c in range(channels):
        val[n, c] = np.float64(values[k, y, x, c]) * scale
    return n + 1


@njit(parallel=True, cache=True)
def store_pass(planes, offset, cam, along, values, z_min, z_max):  # pragma: no cover - compiled
    """One pass's samples ``planes`` (nine H×W float32 channels: RGB radiance under white,
    hit point, normal; rays through image points (x + ox, y + oy), ``offset`` = (ox, oy))
    into the pass's ``along`` (H×W float64: the hit's distance along the exact float64 ray
    of its image point, for camera (fx, fy, cx, cy) ``cam``), ``values`` (H×W×C: the grey
    weight, the mean of RGB, then for C = 4 the RGB), and the running depth range of the
    pixel's hits in ``z_min``/``z_max`` (H×W float64; a miss counts as depth +inf)."""
    H, W = along.shape
    color = values.shape[2] > 1
    red, green, blue, hit_x, hit_y, hit_z = (
        planes[0],
        planes[1],
        planes[2],
        planes[3],
        planes[4],
        planes[5],
    )
    for y in prange(H):
        for x in range(W):
            r, g, b = red[y, x], green[y, x], blue[y, x]
            values[y, x, 0] = (r + g + b) / np.float32(3.0)
            if color:
                values[y, x, 1] = r
                values[y, x, 2] = g
                values[y, x, 3] = b
            px, py, pz = hit_x[y, x], hit_y[y, x], hit_z[y, x]
            dx, dy, dz = _exact_ray(x, y, offset[0], offset[1], cam)
            along[y, x] = np.float64(px) * dx + np.float64(py) * dy + np.float64(pz) * dz
            z = np.float64(pz) if (px != 0 or py != 0 or pz != 0) else np.inf
            z_min[y, x] = min(z_min[y, x], z)
            z_max[y, x] = max(z_max[y, x], z)


@njit(inline="always")
def _scratch(n_samples, channels):  # pragma: no cover - compiled
    """A row's scratch for :func:`_pixel_entries`: entries (texels, values), the samples'
    coordinates and indices, the merge box's cells and their flags."""
    return (
        np.empty(MAX_ENTRIES, np.int64),
        np.empty((MAX_ENTRIES, channels), np.float64),
        np.empty(n_samples, np.float64),
        np.empty(n_samples, np.float64),
        np.empty(n_samples, np.int64),
        np.empty((GRID, channels), np.float64),
        np.empty(GRID, np.bool_),
    )


@njit(parallel=True, cache=True, error_model="numpy")
def transport_csr(
    along, values, offsets, cam, KR, Kt, Wp, Hp, bilinear
):  # pragma: no cover - compiled
    """CSR arrays (indptr int64, indices int32, data nnz×C float32) of the transport matrix
    from ``along`` (S×H×W float64: each sub-sample's hit distance along its exact ray, from
    :func:`store_pass`), ``values`` (S×H×W×C float32 white-light radiance: the grey weight,
    0 where the sample is unlit, then for a colour camera its three channels), ``offsets``
    (S×2 sub-pixel offsets), the camera's (fx, fy, cx, cy) and the projection
    ``[u·w, v·w, w] = KR·X + Kt`` into the ``Wp×Hp`` projector."""
    n_samples, H, W, channels = values.shape
    # The sub-samples' ray slopes per column and per row (as _exact_ray's).
    ray_x = np.empty((n_samples, W))
    ray_y = np.empty((n_samples, H))
    for k in range(n_samples):
        for x in range(W):
            ray_x[k, x] = _slope(x, offsets[k, 0], cam[2], cam[0])
        for y in range(H):
            ray_y[k, y] = _slope(y, offsets[k, 1], cam[3], cam[1])
    counts = np.zeros(H * W + 1, np.int64)
    for y in prange(H):
        tex, val, su, sv, sk, grid, seen = _scratch(n_samples, channels)
        for x in range(W):
            counts[y * W + x + 1] = _pixel_entries(
                along, values, ray_x, ray_y, y, x, KR, Kt, Wp, Hp, bilinear, True,
                tex, val, su, sv, sk, grid, seen,
            )  # fmt: skip
    indptr = np.cumsum(counts)
    nnz = indptr[-1]
    indices = np.empty(nnz, np.int32)
    data = np.empty((nnz, channels), np.float32)
    for y in prange(H):
        tex, val, su, sv, sk, grid, seen = _scratch(n_samples, channels)
        for x in range(W):
            n = _pixel_entries(
                along, values, ray_x, ray_y, y, x, KR, Kt, Wp, Hp, bilinear, False,
                tex, val, su, sv, sk, grid, seen,
            )  # fmt: skip
            start = indptr[y * W + x]
            for i in range(n):
                indices[start + i] = tex[i]
                for c in range(channels):
                    data[start + i, c] = val[i, c]
    return indptr, indices, data


@njit(parallel=True, cache=True)
def transport_product(indptr, indices, data, emitted, ambient):  # pragma: no cover - compiled
    """``T @ emitted + ambient`` for the CSR transport matrix ``T`` (``indptr``, ``indices``,
    float32 ``data``), float32 ``emitted`` (one value per projector texel) and ``ambient``
    (one value per camera pixel): SciPy's row sums in the same order, rows in parallel."""
    n_rows = indptr.shape[0] - 1
    out = np.empty(n_rows, np.float32)
    for i in prange(n_rows):
        total = np.float32(0.0)
        # Unsigned indices: Numba guards a signed index against negative wrap-around on
        # every access, and these gathers are the whole loop (−35 % time without the guard).
        for j in range(np.uint64(indptr[i]), np.uint64(indptr[i + 1])):
            total += data[j] * emitted[np.uint32(indices[j])]
        out[i] = total + ambient[i]
    return out


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
store_pass, transport_csr, transport_product = deferring_interrupts(
    store_pass, transport_csr, transport_product
)
