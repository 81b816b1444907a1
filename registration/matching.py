"""How ICP pairs source points with target points (the "matching" stage).

Every matcher takes source points (and normals) already carried into the target's frame and
returns, per source point, the matched target point, its normal, the distance, and whether
a match was found within ``max_distance``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError
from ..triangulate.lens import project
from .pointcloud import OrganisedGrid, PointCloud
from .transforms import row_norms

MATCHINGS = ("kdtree", "normal-shooting", "projective")


@dataclass
class Matches:
    """Per source point: ``index`` into the target (−1 without a match), ``points``,
    ``normals`` (N×3, NaN without a match), ``distance`` (inf without a match)."""

    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray

    @property
    def found(self) -> np.ndarray:
        return self.index >= 0


class Matcher:
    """A target prepared once (k-d tree, or its organised grid) for many queries."""

    def __init__(self, target: PointCloud, method: str = "kdtree", workers: int = 1) -> None:
        if method not in MATCHINGS:
            raise SlscanError(f"unknown matching {method!r}; use one of {MATCHINGS}")
        self.target = target
        self.method = method
        self.workers = workers
        self.tree: cKDTree | None = None
        self.grid: OrganisedGrid | None = None
        if method == "projective":
            if target.grid is None:
                raise SlscanError(
                    f"projective matching needs an organised target with its camera model "
                    f"(a range-map .npz); {target.name} has none: use kdtree matching"
                )
            self.grid = target.grid
        else:
            self.tree = cKDTree(target.points)

    def match(self, points: np.ndarray, normals: np.ndarray | None, max_distance: float) -> Matches:
        if self.method == "projective":
            return self._projective(points, max_distance)
        if self.method == "normal-shooting":
            if normals is None:
                raise SlscanError("normal shooting needs source normals")
            return self._normal_shooting(points, normals, max_distance)
        return self._closest(points, max_distance)

    def _closest(self, points: np.ndarray, max_distance: float) -> Matches:
        assert self.tree is not None
        d, idx = self.tree.query(points, distance_upper_bound=max_distance, workers=self.workers)
        return self._result(idx, d, len(self.target))

    def _normal_shooting(
        self, points: np.ndarray, normals: np.ndarray, max_distance: float, k: int = 8
    ) -> Matches:
        """The target point nearest to the line through the source point along its normal,
        among its ``k`` nearest target points within the gate (Chen & Medioni's matching)."""
        assert self.tree is not None
        d, idx = self.tree.query(
            points, k=k, distance_upper_bound=max_distance, workers=self.workers
        )
        n_t = len(self.target)
        ok = idx < n_t
        q = self.target.points[np.where(ok, idx, 0)]
        off = q - points[:, None, :]
        along = np.einsum("nkj,nj->nk", off, normals)
        line_dist = np.sum(off * off, axis=-1) - along**2
        line_dist[~ok] = np.inf
        best = np.argmin(line_dist, axis=1)
        rows = np.arange(len(points))
        chosen = np.where(ok[rows, best], idx[rows, best], n_t)
        return self._result(chosen, d[rows, best], n_t)

    def _result(self, idx: np.ndarray, d: np.ndarray, n_t: int) -> Matches:
        found = idx < n_t
        safe = np.where(found, idx, 0)
        pts = np.where(found[:, None], self.target.points[safe], np.nan)
        nrm = (
            np.where(found[:, None], self.target.normals[safe], np.nan)
            if self.target.normals is not None
            else np.full_like(pts, np.nan)
        )
        return Matches(np.where(found, idx, -1), pts, nrm, np.where(found, d, np.inf))

    def _projective(self, points: np.ndarray, max_distance: float) -> Matches:
        """Project each source point into the target's camera and take the grid point at that
        pixel (Blais & Levine; the fast path for organised scans: no search at all)."""
        grid = self.grid
        assert grid is not None
        pix = project(points, grid.camera)
        h, w = grid.mask.shape
        with np.errstate(invalid="ignore"):
            c = np.rint(pix[:, 0])
            r = np.rint(pix[:, 1])
            inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        ci = np.where(inside, c, 0).astype(np.int64)
        ri = np.where(inside, r, 0).astype(np.int64)
        ok = inside & grid.mask[ri, ci]
        q = np.where(ok[:, None], grid.points[ri, ci], np.nan)
        nq = np.where(ok[:, None], grid.normals[ri, ci], np.nan)
        d = row_norms(q - points)
        ok &= d <= max_distance
        flat = np.where(ok, ri * w + ci, -1)
        return Matches(
            flat,
            np.where(ok[:, None], q, np.nan),
            np.where(ok[:, None], nq, np.nan),
            np.where(ok, d, np.inf),
        )
