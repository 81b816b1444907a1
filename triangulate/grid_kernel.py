"""Compiled (Numba) kernels of the range-map products on the pixel grid: neighbour
continuity (:func:`slscan.triangulate.outliers.continuity`), flying pixels, the sizes of
continuity components (union–find instead of a sparse graph of every pixel), the three
as one rejection (:func:`slscan.triangulate.outliers.reject_outliers_with_continuity`), normals
(:func:`slscan.triangulate.rangemap.grid_normals`), the mesh's triangles
(:func:`~slscan.triangulate.rangemap.grid_faces`), a range map's finite points and
per-pixel outputs (:meth:`~slscan.triangulate.rangemap.RangeMap.from_correspondence`) and
its PLY vertex records (:meth:`~slscan.triangulate.rangemap.RangeMap.save_ply`). The
same tests and arithmetic as the NumPy versions, which the tests hold them equal to. Import
fails cleanly where Numba is missing.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(inline="always")
def _near(ax, ay, az, bx, by, bz, fx, ratio):  # pragma: no cover - compiled
    """Whether two points (a, b; mm, NaN coordinates count as 0 apart) are closer than
    ``ratio`` pixel footprints (z / fx mm, z the nearer one's depth), without branches."""
    dx = ax - bx
    dy = ay - by
    dz = az - bz
    dist = np.sqrt(
        (dx if np.isfinite(dx) else 0.0) ** 2
        + (dy if np.isfinite(dy) else 0.0) ** 2
        + (dz if np.isfinite(dz) else 0.0) ** 2
    )
    z = min(az, bz)
    z = z if np.isfinite(z) else 0.0
    return dist <= ratio * z / fx


@njit(inline="always")
def _close(points, mask, y0, x0, y1, x1, fx, ratio):  # pragma: no cover - compiled
    """Whether pixels (y0, x0) and (y1, x1) are both valid and their points closer than
    ``ratio`` pixel footprints (:func:`_near`)."""
    if not (mask[y0, x0] and mask[y1, x1]):
        return False
    return _near(
        points[y0, x0, 0], points[y0, x0, 1], points[y0, x0, 2],
        points[y1, x1, 0], points[y1, x1, 1], points[y1, x1, 2], fx, ratio,
    )  # fmt: skip


@njit(inline="always")
def _row_planes(points, y, planes, first):  # pragma: no cover - compiled
    """Row ``y`` of an H×W×3 point map into rows ``first``, ``first + 1``, ``first + 2`` of
    ``planes`` (x, y, z): the loops over a row then read each coordinate in order, and
    vectorise (reading them interleaved, they ran one pixel at a time)."""
    for x in range(points.shape[1]):
        planes[first, x] = points[y, x, 0]
        planes[first + 1, x] = points[y, x, 1]
        planes[first + 2, x] = points[y, x, 2]


@njit(inline="always")
def _continuity(points, mask, fx, ratio):  # pragma: no cover - compiled
    """:func:`continuity`, inlined where another kernel needs it (a compiled function it
    called would keep its own parallel loops, which a build made ahead of time cannot)."""
    H, W = mask.shape
    right = np.zeros((H, W - 1), np.bool_)
    down = np.zeros((max(H - 1, 0), W), np.bool_)
    for y in prange(H):
        rows = np.empty((6, W))  # this row's x, y, z planes, then the next row's
        _row_planes(points, y, rows, 0)
        for x in range(W - 1):
            near = _near(
                rows[0, x], rows[1, x], rows[2, x], rows[0, x + 1], rows[1, x + 1],
                rows[2, x + 1], fx, ratio,
            )  # fmt: skip
            right[y, x] = mask[y, x] & mask[y, x + 1] & near
        if y < H - 1:
            _row_planes(points, y + 1, rows, 3)
            for x in range(W):
                near = _near(
                    rows[0, x], rows[1, x], rows[2, x], rows[3, x], rows[4, x], rows[5, x],
                    fx, ratio,
                )  # fmt: skip
                down[y, x] = mask[y, x] & mask[y + 1, x] & near
    return right, down


@njit(parallel=True, cache=True, error_model="numpy")
def continuity(points, mask, fx, ratio):  # pragma: no cover - compiled
    """Horizontal (H×(W−1)) and vertical ((H−1)×W) neighbour pairs both valid and closer
    than ``ratio`` pixel footprints (z / fx mm): :func:`_close` of each pair, computed for
    every pair of a row at once from its planes and the next row's."""
    return _continuity(points, mask, fx, ratio)


@njit(inline="always")
def _flying(mask, right, down):  # pragma: no cover - compiled
    """:func:`flying`, inlined where another kernel needs it (as :func:`_continuity`)."""
    H, W = mask.shape
    out = np.zeros((H, W), np.bool_)
    for y in prange(H):
        for x in range(W):
            if not mask[y, x]:
                continue
            for axis in range(2):
                n_cont = 0
                n_disc = 0
                if axis == 1:
                    if x > 0 and mask[y, x - 1]:
                        n_cont += right[y, x - 1]
                        n_disc += not right[y, x - 1]
                    if x < W - 1 and mask[y, x + 1]:
                        n_cont += right[y, x]
                        n_disc += not right[y, x]
                else:
                    if y > 0 and mask[y - 1, x]:
                        n_cont += down[y - 1, x]
                        n_disc += not down[y - 1, x]
                    if y < H - 1 and mask[y + 1, x]:
                        n_cont += down[y, x]
                        n_disc += not down[y, x]
                if n_cont == 0 and n_disc > 0:
                    out[y, x] = True
    return out


@njit(parallel=True, cache=True)
def flying(mask, right, down):  # pragma: no cover - compiled
    """Valid pixels that along x or along y have a valid neighbour they are discontinuous
    from and no neighbour they are continuous with."""
    return _flying(mask, right, down)


@njit(inline="always")
def _root(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(inline="always")
def _component_roots(mask, right, down):  # pragma: no cover - compiled
    """The union–find of :func:`component_sizes`: per pixel its run (the flat index of the
    run's first pixel), per run start its component's root, and per root the component's
    pixels in ``mask`` (``run``, ``parent``, ``size``; n-sized, 32-bit)."""
    H, W = mask.shape
    n = H * W
    if n >= 2**32:
        raise ValueError("component_sizes: more than 2**32 pixels")
    # Unsigned: every access goes through an index read from the array, and Numba guards a
    # signed one against negative wrap-around (a quarter of the time).
    run = np.empty(n, np.uint32)  # each pixel's run: the flat index of its first pixel
    parent = np.empty(n, np.uint32)  # union-find links, read and written at run starts only
    count = np.empty(n, np.int32)  # at each run's first pixel: its pixels in the mask
    width = np.uint64(W)
    for y in prange(H):
        row = np.uint64(y) * width
        start = row
        for x in range(W):
            i = row + np.uint64(x)
            start = start if x > 0 and right[y, x - 1] else i
            run[i] = start
            parent[i] = i
            count[i] = 0  # (a run's start comes first: zeroed before it counts)
            count[start] += mask[y, x]
    last_a = last_b = np.uint32(n)
    for y in range(H - 1):
        row = np.uint64(y) * width
        for x in range(W):
            if not down[y, x]:
                continue
            i = row + np.uint64(x)
            a, b = run[i], run[i + width]
            if a == last_a and b == last_b:
                continue
            last_a, last_b = a, b
            a, b = _root(parent, np.uint64(a)), _root(parent, np.uint64(b))
            if a != b:
                parent[max(a, b)] = min(a, b)
    # Every link points to a smaller index: one forward pass over the run starts leaves each
    # its root, and adds the run's pixels to the root's.
    size = np.zeros(n, np.int32)
    for i in range(n):
        if run[i] == i:
            root = np.uint64(parent[np.uint64(parent[i])])
            parent[i] = root
            size[root] += count[i]
    return run, parent, size


@njit(inline="always")
def _size_of(run, parent, size, i):  # pragma: no cover - compiled
    """The size of pixel ``i``'s component (flat index; :func:`_component_roots`' arrays:
    after them, a run start's parent is its root)."""
    return size[np.uint64(parent[np.uint64(run[i])])]


@njit(parallel=True, cache=True)
def component_sizes(mask, right, down):  # pragma: no cover - compiled
    """Per pixel, the size of its 4-connected component through the continuous pairs
    (``right``, ``down``) among ``mask`` pixels (0 outside the mask).

    Union–find over runs, not pixels: each row splits into runs of pixels joined by
    ``right`` (rows in parallel), and only the ``down`` pairs join runs — a pair that joins
    the same two runs as the pair before it (most, on a surface) is skipped without a
    look-up. Indices and counts in 32 bits (the arrays are read and written whole several
    times: half the memory traffic of 64; 2³² pixels is 65 536² of them)."""
    H, W = mask.shape
    run, parent, size = _component_roots(mask, right, down)
    flat = mask.reshape(-1)
    out = np.zeros((H, W), np.int64)
    flat_out = out.reshape(-1)
    for i in prange(H * W):
        if flat[i]:
            flat_out[i] = _size_of(run, parent, size, i)
    return out


@njit(inline="always")
def _keep_pairs(keep, right, down):  # pragma: no cover - compiled
    """``right`` and ``down`` less the pairs that touch a pixel not in ``keep``, in place."""
    H, W = keep.shape
    for y in prange(H):
        for x in range(W - 1):
            right[y, x] = right[y, x] & keep[y, x] & keep[y, x + 1]
        if y < H - 1:
            for x in range(W):
                down[y, x] = down[y, x] & keep[y, x] & keep[y + 1, x]


@njit(parallel=True, cache=True, error_model="numpy")
def reject(points, mask, fx, ratio, min_component):  # pragma: no cover - compiled
    """:func:`slscan.triangulate.outliers.reject_outliers_with_continuity` in one call: the
    continuity of ``mask``'s points, the mask without flying pixels, then without the
    components of fewer than ``min_component`` pixels (``keep``), and the continuity among
    the kept pixels (``right``, ``down``). Returns ``keep, right, down``."""
    H, W = mask.shape
    right, down = _continuity(points, mask, fx, ratio)
    keep = _flying(mask, right, down)
    for y in prange(H):
        for x in range(W):
            keep[y, x] = mask[y, x] & (not keep[y, x])
    _keep_pairs(keep, right, down)
    if min_component > 1:
        run, parent, size = _component_roots(keep, right, down)
        small = np.zeros(H, np.bool_)  # per row: whether it lost a pixel
        width = np.uint64(W)
        for y in prange(H):
            row = np.uint64(y) * width
            for x in range(W):
                i = row + np.uint64(x)
                if keep[y, x] and _size_of(run, parent, size, i) < min_component:
                    keep[y, x] = False
                    small[y] = True
        if small.any():
            _keep_pairs(keep, right, down)
    return keep, right, down


@njit(inline="always")
def _normal_at(rows, flags, valid, x, left, right):  # pragma: no cover - compiled
    """The normal at pixel ``x`` of a row (:func:`normals`) from ``rows`` (the planes of the
    rows above, at and below it), ``flags`` (its continuity with its right, left, lower and
    upper neighbours) and whether it is valid; ``left``, ``right``: its neighbours' columns.
    NaN where undefined."""
    p0, p1, p2 = rows[3, x], rows[4, x], rows[5, x]
    r, l, d, u = flags[0, x], flags[1, x], flags[2, x], flags[3, x]
    # The tangents: central differences, one-sided where a neighbour is not continuous (the
    # sums start at 0.0, as the NumPy version's do).
    tx0 = 0.0 + (rows[3, right] - p0 if r else 0.0) + (p0 - rows[3, left] if l else 0.0)
    tx1 = 0.0 + (rows[4, right] - p1 if r else 0.0) + (p1 - rows[4, left] if l else 0.0)
    tx2 = 0.0 + (rows[5, right] - p2 if r else 0.0) + (p2 - rows[5, left] if l else 0.0)
    ty0 = 0.0 + (rows[6, x] - p0 if d else 0.0) + (p0 - rows[0, x] if u else 0.0)
    ty1 = 0.0 + (rows[7, x] - p1 if d else 0.0) + (p1 - rows[1, x] if u else 0.0)
    ty2 = 0.0 + (rows[8, x] - p2 if d else 0.0) + (p2 - rows[2, x] if u else 0.0)
    # (down × right) points towards the camera for a facing surface.
    n0 = ty1 * tx2 - ty2 * tx1
    n1 = ty2 * tx0 - ty0 * tx2
    n2 = ty0 * tx1 - ty1 * tx0
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    good = valid & (r | l) & (d | u) & (norm > 0)
    n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
    flip = n0 * p0 + n1 * p1 + n2 * p2 > 0
    nan = np.nan
    return (
        (-n0 if flip else n0) if good else nan,
        (-n1 if flip else n1) if good else nan,
        (-n2 if flip else n2) if good else nan,
    )


@njit(parallel=True, cache=True, error_model="numpy")
def normals(points, mask, right, down):  # pragma: no cover - compiled
    """Normals from central differences along x and y (one-sided at borders and
    discontinuities: ``right``/``down`` say which neighbour pairs are continuous), oriented
    towards the camera; NaN where undefined."""
    H, W = mask.shape
    out = np.empty((H, W, 3), np.float64)
    for task in prange(H):
        y = np.int64(task)  # (prange's index is unsigned: mixed with a signed one, a float)
        # Rows y − 1, y, y + 1 as planes (0 beyond the map), the continuity flags and the
        # normals as one array each: the row's loop then reads two arrays and writes one
        # (with a dozen, the vectoriser gave up checking them all for overlap).
        rows = np.zeros((9, W))
        for k in range(3):
            if 0 <= y - 1 + k < H:
                _row_planes(points, y - 1 + k, rows, 3 * k)
        flags = np.zeros((4, W), np.bool_)
        for x in range(W - 1):
            flags[0, x] = right[y, x]
            flags[1, x + 1] = right[y, x]
        if y < H - 1:
            for x in range(W):
                flags[2, x] = down[y, x]
        if y > 0:
            for x in range(W):
                flags[3, x] = down[y - 1, x]
        valid = mask[y]
        row = np.empty((3, W))
        for x in range(1, W - 1):  # the neighbours' columns in order: this loop vectorises
            row[0, x], row[1, x], row[2, x] = _normal_at(rows, flags, valid[x], x, x - 1, x + 1)
        for x in (0, W - 1):  # (no continuous neighbour beyond the border)
            left, right_x = max(x - 1, 0), min(x + 1, W - 1)
            row[0, x], row[1, x], row[2, x] = _normal_at(rows, flags, valid[x], x, left, right_x)
        for x in range(W):
            out[y, x, 0] = row[0, x]
            out[y, x, 1] = row[1, x]
            out[y, x, 2] = row[2, x]
    return out


@njit(parallel=True, cache=True, error_model="numpy")
def grid_faces(points, mask, fx, ratio):  # pragma: no cover - compiled
    """:func:`slscan.triangulate.rangemap.grid_faces`: two triangles per 2×2 cell whose five
    edges pass :func:`_close`, ``F×3`` int64 flat pixel indices, all first triangles
    (tl, bl, tr) in row-major cell order, then all second ones (tr, bl, br)."""
    H, W = mask.shape
    rows = max(H - 1, 0)
    kinds = np.zeros((rows, max(W - 1, 0)), np.uint8)  # bit 0: first triangle, bit 1: second
    n_first = np.zeros(rows + 1, np.int64)
    n_second = np.zeros(rows + 1, np.int64)
    for y in prange(rows):
        a = 0
        b = 0
        for x in range(W - 1):
            diag = _close(points, mask, y, x + 1, y + 1, x, fx, ratio)
            if not diag:
                continue
            kind = 0
            if _close(points, mask, y, x, y, x + 1, fx, ratio) and _close(
                points, mask, y, x, y + 1, x, fx, ratio
            ):
                kind |= 1
                a += 1
            if _close(points, mask, y + 1, x, y + 1, x + 1, fx, ratio) and _close(
                points, mask, y, x + 1, y + 1, x + 1, fx, ratio
            ):
                kind |= 2
                b += 1
            kinds[y, x] = kind
        n_first[y + 1] = a
        n_second[y + 1] = b
    first = np.cumsum(n_first)
    second = np.cumsum(n_second) + first[rows]
    faces = np.empty((second[rows], 3), np.int64)
    for y in prange(rows):
        i = first[y]
        j = second[y]
        for x in range(W - 1):
            kind = kinds[y, x]
            if kind & 1:
                faces[i, 0] = y * W + x
                faces[i, 1] = (y + 1) * W + x
                faces[i, 2] = y * W + x + 1
                i += 1
            if kind & 2:
                faces[j, 0] = y * W + x + 1
                faces[j, 1] = (y + 1) * W + x
                faces[j, 2] = (y + 1) * W + x + 1
                j += 1
    return faces


@njit(parallel=True, cache=True)
def finite_points(points):  # pragma: no cover - compiled
    """H×W bool: the pixels of an H×W×3 point map whose three coordinates are finite."""
    H, W, _ = points.shape
    out = np.empty((H, W), np.bool_)
    for y in prange(H):
        for x in range(W):
            out[y, x] = (
                np.isfinite(points[y, x, 0])
                and np.isfinite(points[y, x, 1])
                and np.isfinite(points[y, x, 2])
            )
    return out


@njit(parallel=True, cache=True)
def finish_map(points, triangulated, keep, sigma, white, confidence):  # pragma: no cover
    """The range map's per-pixel outputs in one pass (``RangeMap.from_correspondence``'s
    NumPy lines, which the tests hold it equal to): ``points`` set to NaN in place where
    ``triangulated`` but not ``keep`` (rejected); returns that rejected mask, σ as float32
    (NaN where not kept), grey colours (H×W×3 uint8, the white frame × 255 clipped, NaN
    black; black everywhere where ``white`` is empty) and confidence as float32 (0 where
    not kept)."""
    H, W = keep.shape
    rejected = np.empty((H, W), np.bool_)
    sigma32 = np.empty((H, W), np.float32)
    colors = np.zeros((H, W, 3), np.uint8)
    conf32 = np.empty((H, W), np.float32)
    grey = white.shape[0] == H
    for y in prange(H):
        for x in range(W):
            k = keep[y, x]
            r = triangulated[y, x] and not k
            rejected[y, x] = r
            if r:
                points[y, x, 0] = np.nan
                points[y, x, 1] = np.nan
                points[y, x, 2] = np.nan
            sigma32[y, x] = np.float32(sigma[y, x]) if k else np.float32(np.nan)
            conf32[y, x] = confidence[y, x] if k else np.float32(0.0)
            if grey:
                w = white[y, x]
                level = min(max(w * np.float32(255.0), np.float32(0.0)), np.float32(255.0))
                g = np.uint8(0) if np.isnan(w) else np.uint8(level)
                colors[y, x, 0] = g
                colors[y, x, 1] = g
                colors[y, x, 2] = g
    return rejected, sigma32, colors, conf32


FLOAT32_MAX = np.float32(np.finfo(np.float32).max)


@njit(inline="always")
def _finite_normal(n):  # pragma: no cover - compiled
    """NumPy's ``nan_to_num`` of a float32 normal component (NaN → 0, ±inf → ±max)."""
    if np.isnan(n):
        return np.float32(0.0)
    if np.isinf(n):
        return FLOAT32_MAX if n > 0 else -FLOAT32_MAX
    return n


@njit(cache=True)
def ply_vertices(points, normals, colors, confidence, sigma, mask, vertex):  # pragma: no cover
    """Fill ``vertex`` (``mask.sum()`` packed PLY records: x y z nx ny nz red green blue
    confidence sigma quality, :func:`slscan.triangulate.ply.vertex_dtype`) from a range map's
    grids in row-major pixel order: positions to float32, normals with NaN as 0, the
    confidence twice (``quality`` is the scalar MeshLab reads). One pass, no gathered copies;
    the pixels run in order (each record's place is the count before it), on one thread:
    the pass is bound by its stores."""
    H, W = mask.shape
    i = 0
    for y in range(H):
        for x in range(W):
            if mask[y, x]:
                v = vertex[i]
                v.x = points[y, x, 0]
                v.y = points[y, x, 1]
                v.z = points[y, x, 2]
                v.nx = _finite_normal(np.float32(normals[y, x, 0]))
                v.ny = _finite_normal(np.float32(normals[y, x, 1]))
                v.nz = _finite_normal(np.float32(normals[y, x, 2]))
                v.red = colors[y, x, 0]
                v.green = colors[y, x, 1]
                v.blue = colors[y, x, 2]
                c = np.float32(confidence[y, x])
                v.confidence = c
                v.sigma = sigma[y, x]
                v.quality = c
                i += 1
    return i


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
continuity, flying, component_sizes, normals, grid_faces, finite_points, finish_map = (
    deferring_interrupts(
        continuity, flying, component_sizes, normals, grid_faces, finite_points, finish_map
    )
)
reject = deferring_interrupts(reject)
ply_vertices = deferring_interrupts(ply_vertices)
