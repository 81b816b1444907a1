"""Point-based fusion of aligned scans (the surfel fusion of Keller et al. 2013, as the CMU
3-D vision homework in the seeds has it).

The model is a set of oriented points, each with an accumulated weight and the number of
views that confirmed it. Each new view, at its pose, is associated with the model
projectively (model points projected into the view's camera pick the pixel they land on),
or, for a scan without a camera, by its nearest point; an associated pair must agree in
position along the normal and in normal direction. Associated model points move to the
weighted mean of what they have seen (position and normal, the decoder's confidence times
the viewing cosine as weights); view points that no model point explains are added; at the
end, points that only one view saw — never confirmed — are dropped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..triangulate.lens import project
from .pointcloud import PointCloud, RegistrationError
from .transforms import apply, invert, row_norms

Progress = Callable[[str, int, int], None]


@dataclass
class FusedModel:
    """The fused points (common frame) with their normals, colours (or None), accumulated
    weights and confirming-view counts; ``input_points`` counts every scan point offered,
    so ``compression`` = input points / model points."""

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    weights: np.ndarray
    views: np.ndarray
    input_points: int
    dropped: int

    @property
    def compression(self) -> float:
        return self.input_points / max(len(self.points), 1)

    def cloud(self, name: str = "fused model") -> PointCloud:
        return PointCloud(self.points, self.normals, self.colors, self.weights, name=name)


@dataclass(frozen=True)
class FusionOptions:
    """Association gates and the confirmation rule.

    Attributes:
        distance: largest point-to-plane distance of an associated pair, in point spacings.
        lateral: largest distance in the tangent plane (kd-tree association), in spacings.
        normal_angle: largest angle between associated normals, degrees.
        min_views: points confirmed by fewer views are dropped at the end (1 keeps all).
    """

    distance: float = 2.0
    lateral: float = 1.0
    normal_angle: float = 30.0
    min_views: int = 2


class PointFusion:
    """The fusion model, grown one view at a time (:meth:`add`); :meth:`model` gives the
    confirmed points. Lengths follow ``spacing`` (the scans' point spacing)."""

    def __init__(
        self, spacing: float, options: FusionOptions | None = None, colors: bool = True
    ) -> None:
        if not spacing > 0:
            raise RegistrationError("nothing to fuse: every scan is empty")
        self.spacing = spacing
        self.options = options or FusionOptions()
        self.colors = colors
        self._cos_gate = np.cos(np.radians(self.options.normal_angle))
        self.X = np.zeros((0, 3))
        self.N = np.zeros((0, 3))
        self.C = np.zeros((0, 3))
        self.W = np.zeros(0)
        self.V = np.zeros(0, np.int32)
        self.offered = 0

    def add(self, cloud: PointCloud, pose: np.ndarray) -> None:
        """Fuse one scan (its own frame) carried into the model's frame by ``pose``."""
        cloud = cloud.with_normals() if len(cloud) >= 12 else cloud
        if not len(cloud) or cloud.normals is None:
            return
        self.offered += len(cloud)
        X, N, C, W = self.X, self.N, self.C, self.W
        p = apply(pose, cloud.points)
        n = cloud.normals @ pose[:3, :3].T
        w = _view_weights(cloud)
        use_colors = self.colors and cloud.colors is not None
        col = cloud.colors.astype(float) if use_colors else np.zeros((len(p), 3))
        model_idx, view_idx = _associate(
            X, N, cloud, pose, p, n, self.spacing, self.options, self._cos_gate
        )
        if len(model_idx):
            # Several view points may update one model point (and vice versa): sums by index.
            wv = w[view_idx]
            m = len(X)

            def summed(values: np.ndarray) -> np.ndarray:
                out = np.empty((m, 3))
                for j in range(3):
                    out[:, j] = np.bincount(model_idx, wv * values[:, j], minlength=m)
                return out

            num_x, num_n = summed(p[view_idx]), summed(n[view_idx])
            num_c = summed(col[view_idx]) if use_colors else np.zeros((m, 3))
            den = np.bincount(model_idx, wv, minlength=m)
            hit = den > 0
            total = W[hit] + den[hit]
            X[hit] = (W[hit, None] * X[hit] + num_x[hit]) / total[:, None]
            N[hit] = W[hit, None] * N[hit] + num_n[hit]
            N[hit] /= np.maximum(row_norms(N[hit]), 1e-12)[:, None]
            C[hit] = (W[hit, None] * C[hit] + num_c[hit]) / total[:, None]
            W[hit] = total
            self.V[hit] += 1
        fresh = np.ones(len(p), bool)
        fresh[view_idx] = False
        self.X = np.concatenate([X, p[fresh]])
        self.N = np.concatenate([N, n[fresh]])
        self.C = np.concatenate([C, col[fresh]])
        self.W = np.concatenate([W, w[fresh]])
        self.V = np.concatenate([self.V, np.ones(int(fresh.sum()), np.int32)])

    def model(self, min_views: int | None = None) -> FusedModel:
        """The points confirmed by at least ``min_views`` views (default the options')."""
        keep = self.V >= (self.options.min_views if min_views is None else min_views)
        colors = None
        if self.colors:
            colors = np.clip(np.round(self.C[keep]), 0, 255).astype(np.uint8)
        return FusedModel(
            self.X[keep],
            self.N[keep],
            colors,
            self.W[keep],
            self.V[keep],
            self.offered,
            int((~keep).sum()),
        )


def fuse_points(
    clouds: list[PointCloud],
    poses: list[np.ndarray],
    options: FusionOptions | None = None,
    progress: Progress | None = None,
) -> FusedModel:
    """Fuse scans into one point model in the common frame.

    Args:
        clouds: the scans, each in its own frame, with normals (estimated where missing);
            a scan made from a range map (its ``grid`` set) is associated projectively.
        poses: per scan, the 4×4 transform into the common frame.

    Raises:
        RegistrationError: no scans, a pose count that differs from the scans', or scans
            with no points.
    """
    if not clouds:
        raise RegistrationError("nothing to fuse: no scans given")
    if len(poses) != len(clouds):
        raise RegistrationError(f"{len(clouds)} scans but {len(poses)} poses")
    spacing = float(np.median([c.spacing for c in clouds if len(c)] or [0.0]))
    fusion = PointFusion(spacing, options, all(c.colors is not None for c in clouds))
    for k, (cloud, pose) in enumerate(zip(clouds, poses, strict=True)):
        fusion.add(cloud, pose)
        if progress:
            progress("fuse points", k + 1, len(clouds))
    return fusion.model()


def _view_weights(cloud: PointCloud) -> np.ndarray:
    """Confidence (1 where unknown) times the viewing cosine |n · ray| (the sensor at the
    scan's origin), floored at 0.05 so grazing points still count a little."""
    conf = np.ones(len(cloud)) if cloud.weights is None else np.clip(cloud.weights, 0, 1)
    ray = cloud.points / np.maximum(row_norms(cloud.points), 1e-12)[:, None]
    cos = np.abs(np.einsum("ij,ij->i", ray, cloud.normals))
    return np.maximum(conf * cos, 0.05 * np.maximum(conf, 1e-3))


def _associate(
    X: np.ndarray,
    N: np.ndarray,
    cloud: PointCloud,
    pose: np.ndarray,
    p: np.ndarray,
    n: np.ndarray,
    spacing: float,
    o: FusionOptions,
    cos_gate: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (model index, view point index) that pass the gates."""
    if not len(X):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if cloud.grid is not None and cloud.pixels is not None:
        model_idx, view_idx = _projective(X, cloud, pose)
    else:
        d, j = cKDTree(p).query(X, distance_upper_bound=(o.lateral + o.distance) * spacing)
        model_idx = np.flatnonzero(np.isfinite(d))
        view_idx = j[model_idx]
    diff = X[model_idx] - p[view_idx]
    along = np.abs(np.einsum("ij,ij->i", diff, n[view_idx]))
    agree = np.einsum("ij,ij->i", N[model_idx], n[view_idx]) >= cos_gate
    ok = (along <= o.distance * spacing) & agree
    if cloud.grid is None:
        lateral = np.sqrt(np.maximum(np.einsum("ij,ij->i", diff, diff) - along**2, 0))
        ok &= lateral <= o.lateral * spacing
    return model_idx[ok], view_idx[ok]


def _projective(X: np.ndarray, cloud: PointCloud, pose: np.ndarray) -> tuple[np.ndarray, ...]:
    """Model points projected into the scan's camera: the scan point at the pixel each lands
    on (model points behind the camera or off the grid have none)."""
    grid = cloud.grid
    assert grid is not None and cloud.pixels is not None
    local = apply(invert(pose), X)
    front = np.flatnonzero(local[:, 2] > 0)
    uv = project(local[front], grid.camera)
    col = np.round(uv[:, 0]).astype(np.int64)
    row = np.round(uv[:, 1]).astype(np.int64)
    H, W = grid.mask.shape
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    front, col, row = front[inside], col[inside], row[inside]
    index = np.full(H * W, -1, np.int64)
    index[cloud.pixels[:, 0] * W + cloud.pixels[:, 1]] = np.arange(len(cloud))
    j = index[row * W + col]
    seen = j >= 0
    return front[seen], j[seen]
