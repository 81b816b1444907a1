"""Rejection of points that are not on a surface: flying pixels at depth discontinuities and
small isolated groups of points.

A camera pixel that straddles a depth discontinuity sees light from both surfaces; its decoded
projector coordinate mixes theirs and it triangulates to a "flying" point somewhere between
them. Such a point is discontinuous (farther than ``max_edge_ratio`` pixel footprints, the
same test that keeps meshes from bridging gaps) from its valid neighbours along a grid axis
and continuous with none of them along that axis. Isolated points are connected components of
the continuity graph smaller than ``min_component`` pixels.
"""

from __future__ import annotations

import numpy as np

from ..compiled import kernels, use_compiled

# compiled grid kernels (the same results, one pass each); NumPy and SciPy where None
_kernels = kernels("triangulate.grid_kernel")


def compiled() -> bool:
    """Whether the compiled grid kernels run (Numba installed, SLSCAN_NO_NUMBA unset)."""
    return use_compiled(_kernels)


def neighbours_close(
    points: np.ndarray, mask: np.ndarray, a: tuple, b: tuple, fx: float, ratio: float
) -> np.ndarray:
    """Whether the neighbours selected by slices ``a`` and ``b`` are both valid and closer
    than ``ratio`` pixel footprints (footprint = z / fx mm): the one depth-discontinuity test
    that meshing, normals and outlier rejection share."""
    pa, pb = points[a], points[b]
    ok = mask[a] & mask[b]
    dist = np.linalg.norm(np.nan_to_num(pa - pb), axis=-1)
    z = np.nan_to_num(np.minimum(pa[..., 2], pb[..., 2]))
    return ok & (dist <= ratio * z / fx)


def continuity(
    points: np.ndarray, mask: np.ndarray, fx: float, max_edge_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which horizontal (``H×(W-1)``) and vertical (``(H-1)×W``) neighbour pairs are both
    valid and within ``max_edge_ratio`` pixel footprints of each other."""
    if compiled():
        pts = np.ascontiguousarray(points, dtype=np.float64)
        return _kernels.continuity(pts, np.ascontiguousarray(mask), float(fx), max_edge_ratio)
    right = neighbours_close(
        points,
        mask,
        (slice(None), slice(0, -1)),
        (slice(None), slice(1, None)),
        fx,
        max_edge_ratio,
    )
    down = neighbours_close(
        points,
        mask,
        (slice(0, -1), slice(None)),
        (slice(1, None), slice(None)),
        fx,
        max_edge_ratio,
    )
    return right, down


def flying_pixels(
    points: np.ndarray,
    mask: np.ndarray,
    fx: float,
    max_edge_ratio: float = 8.0,
    edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """``H×W`` bool: valid pixels that, along x or along y, have a valid neighbour they are
    discontinuous from and no neighbour they are continuous with (``edges``: the
    :func:`continuity` of ``points`` and ``mask``, when already computed)."""
    right, down = edges if edges is not None else continuity(points, mask, fx, max_edge_ratio)
    if compiled():
        return _kernels.flying(np.ascontiguousarray(mask), right, down)
    flying = np.zeros(mask.shape, bool)
    for axis, cont in ((1, right), (0, down)):
        valid_pair = _pairs(mask, axis)
        disc = valid_pair & ~cont
        n_cont = np.zeros(mask.shape, np.int8)
        n_disc = np.zeros(mask.shape, np.int8)
        lo = (slice(None), slice(0, -1)) if axis == 1 else (slice(0, -1), slice(None))
        hi = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
        n_cont[lo] += cont
        n_cont[hi] += cont
        n_disc[lo] += disc
        n_disc[hi] += disc
        flying |= mask & (n_cont == 0) & (n_disc > 0)
    return flying


def _pairs(mask: np.ndarray, axis: int) -> np.ndarray:
    if axis == 1:
        return mask[:, :-1] & mask[:, 1:]
    return mask[:-1] & mask[1:]


def small_components(
    points: np.ndarray,
    mask: np.ndarray,
    fx: float,
    min_component: int,
    max_edge_ratio: float = 8.0,
    edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """``H×W`` bool: valid pixels in continuity components of fewer than ``min_component``
    pixels (4-connected through continuous neighbour pairs; ``edges`` as in
    :func:`flying_pixels`)."""
    H, W = mask.shape
    right, down = edges if edges is not None else continuity(points, mask, fx, max_edge_ratio)
    if compiled():
        sizes = _kernels.component_sizes(np.ascontiguousarray(mask), right, down)
        return mask & (sizes < min_component)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    idx = np.arange(H * W).reshape(H, W)
    rows = np.concatenate([idx[:, :-1][right], idx[:-1][down]])
    cols = np.concatenate([idx[:, 1:][right], idx[1:][down]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(H * W, H * W))
    _, labels = connected_components(graph, directed=False)
    labels = labels.reshape(H, W)
    sizes = np.bincount(labels[mask], minlength=labels.max() + 1)
    return mask & (sizes[labels] < min_component)


def reject_outliers(
    points: np.ndarray,
    mask: np.ndarray,
    fx: float,
    max_edge_ratio: float = 8.0,
    min_component: int = 20,
) -> np.ndarray:
    """The mask without flying pixels and without the components smaller than
    ``min_component`` that remain (0 keeps every component)."""
    return reject_outliers_with_continuity(points, mask, fx, max_edge_ratio, min_component)[0]


def reject_outliers_with_continuity(
    points: np.ndarray,
    mask: np.ndarray,
    fx: float,
    max_edge_ratio: float = 8.0,
    min_component: int = 20,
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """:func:`reject_outliers` and the :func:`continuity` of the pixels it keeps (a pair is
    continuous among the kept pixels exactly when it was among all and both are kept), for
    :func:`~slscan.triangulate.rangemap.grid_normals` of the kept map without a second
    pass over the points."""
    if compiled():  # the same steps in one compiled call
        keep, right, down = _kernels.reject(
            np.ascontiguousarray(points, dtype=np.float64),
            np.ascontiguousarray(mask),
            float(fx),
            float(max_edge_ratio),
            int(min_component),
        )
        return keep, (right, down)
    right, down = continuity(points, mask, fx, max_edge_ratio)
    keep = mask & ~flying_pixels(points, mask, fx, max_edge_ratio, (right, down))
    # The continuity of the kept pixels: the same pairs, less those touching a dropped one.
    kept = (right & keep[:, :-1] & keep[:, 1:], down & keep[:-1] & keep[1:])
    if min_component > 1:
        small = small_components(points, keep, fx, min_component, max_edge_ratio, kept)
        if small.any():
            keep &= ~small
            kept = (kept[0] & keep[:, :-1] & keep[:, 1:], kept[1] & keep[:-1] & keep[1:])
    return keep, kept
