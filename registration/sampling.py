"""Which source points ICP matches (Rusinkiewicz & Levoy's "selection" stage).

Each selector returns indices into the cloud. ``random`` is redrawn every iteration by ICP
(Rusinkiewicz & Levoy's random sampling: it never settles, so ICP stops on its iteration
limit); ``subset`` is one random subset drawn once; the others are drawn once too.
"""

from __future__ import annotations

import numpy as np

from ..errors import SlscanError
from .pointcloud import PointCloud
from .result import point_to_plane_jacobian
from .transforms import mean_point

SELECTIONS = ("all", "subset", "random", "normal-space", "stable")


def select(cloud: PointCloud, method: str, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of up to ``count`` points chosen by ``method`` (see :data:`SELECTIONS`)."""
    n = len(cloud)
    if method == "all" or count >= n:
        return np.arange(n)
    if method in ("random", "subset"):
        return np.sort(rng.choice(n, count, replace=False))
    if method == "normal-space":
        return normal_space_sample(cloud.normals, count, rng)
    if method == "stable":
        return stable_sample(cloud.points, cloud.normals, count)
    raise SlscanError(f"unknown selection {method!r}; use one of {SELECTIONS}")


def normal_space_sample(
    normals: np.ndarray | None, count: int, rng: np.random.Generator, bins: int = 8
) -> np.ndarray:
    """Normal-space sampling: bucket the normals by direction (``bins`` × 2·``bins`` cells in
    polar angle and azimuth) and draw points from the buckets in turn, so that small
    features whose normals are rare are not drowned by large flat regions."""
    if normals is None:
        raise SlscanError("normal-space sampling needs normals")
    theta = np.arccos(np.clip(normals[:, 2], -1, 1))
    phi = np.arctan2(normals[:, 1], normals[:, 0])
    cell = np.minimum((theta / np.pi * bins).astype(int), bins - 1) * (2 * bins) + np.minimum(
        ((phi + np.pi) / (2 * np.pi) * 2 * bins).astype(int), 2 * bins - 1
    )
    order = rng.permutation(len(normals))
    cell = cell[order]
    # Rank of each point within its bucket; taking ranks 0, 1, 2, … of all buckets in turn is
    # drawing round-robin from the buckets.
    by_cell = np.argsort(cell, kind="stable")
    sorted_cells = cell[by_cell]
    start = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.empty(len(cell), int)
    rank[by_cell] = np.arange(len(cell)) - start
    pick = np.lexsort((rng.random(len(cell)), rank))[:count]
    return order[pick]


def stable_sample(points: np.ndarray, normals: np.ndarray | None, count: int) -> np.ndarray:
    """Covariance (stable) sampling, Gelfand et al. 2003: choose points whose point-to-plane
    constraints spread evenly over the six eigen-directions of the constraint covariance,
    so that weakly constrained motions (sliding along a groove) keep their few informative
    points. Greedy: repeatedly serve the direction with the least accumulated constraint."""
    if normals is None:
        raise SlscanError("stable sampling needs normals")
    centred = points - mean_point(points)
    J = point_to_plane_jacobian(centred, normals)
    scale = np.sqrt(np.mean(np.sum(centred * centred, axis=1)))
    J[:, :3] /= max(scale, 1e-12)  # rotations in comparable units
    _, vecs = np.linalg.eigh(J.T @ J)
    proj = (J @ vecs) ** 2  # N×6: each point's constraint along each eigen-direction
    orders = np.argsort(-proj, axis=0)
    taken = np.zeros(len(points), bool)
    pos = np.zeros(6, int)
    acc = np.zeros(6)
    chosen: list[int] = []
    while len(chosen) < count:
        k = int(np.argmin(acc))
        while pos[k] < len(points) and taken[orders[pos[k], k]]:
            pos[k] += 1
        if pos[k] >= len(points):
            acc[k] = np.inf
            if np.isinf(acc).all():
                break
            continue
        i = int(orders[pos[k], k])
        taken[i] = True
        chosen.append(i)
        acc += proj[i]
    return np.asarray(chosen, dtype=np.int64)
