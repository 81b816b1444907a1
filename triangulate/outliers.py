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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def continuity(
    points: np.ndarray, mask: np.ndarray, fx: float, max_edge_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which horizontal (``H×(W-1)``) and vertical (``(H-1)×W``) neighbour pairs are both
    valid and within ``max_edge_ratio`` pixel footprints (``z / fx`` mm) of each other."""
    P = np.nan_to_num(points)

    def close(a: tuple, b: tuple) -> np.ndarray:
        ok = mask[a] & mask[b]
        dist = np.linalg.norm(P[a] - P[b], axis=-1)
        z = np.minimum(P[a][..., 2], P[b][..., 2])
        return ok & (dist <= max_edge_ratio * z / fx)

    right = close((slice(None), slice(0, -1)), (slice(None), slice(1, None)))
    down = close((slice(0, -1), slice(None)), (slice(1, None), slice(None)))
    return right, down


def flying_pixels(
    points: np.ndarray, mask: np.ndarray, fx: float, max_edge_ratio: float = 8.0
) -> np.ndarray:
    """``H×W`` bool: valid pixels that, along x or along y, have a valid neighbour they are
    discontinuous from and no neighbour they are continuous with."""
    right, down = continuity(points, mask, fx, max_edge_ratio)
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
) -> np.ndarray:
    """``H×W`` bool: valid pixels in continuity components of fewer than ``min_component``
    pixels (4-connected through continuous neighbour pairs)."""
    H, W = mask.shape
    right, down = continuity(points, mask, fx, max_edge_ratio)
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
    keep = mask & ~flying_pixels(points, mask, fx, max_edge_ratio)
    if min_component > 1:
        keep &= ~small_components(points, keep, fx, min_component, max_edge_ratio)
    return keep
