"""Coarse alignment with no initial guess: PCA frames, and RANSAC on descriptor matches.

Both return a pose good enough for ICP to finish (within its basin: tens of degrees), scored
by the fraction of source points that land within a few spacings of the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .features import DESCRIPTORS, describe, match_features
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .transforms import apply, fit_rigid, fit_rigid_batch, make_transform

COARSE_METHODS = ("ransac", "pca")


@dataclass
class CoarseResult:
    """``transformation`` (4×4 source → target), ``fitness`` (share of the coarse source
    points within ``inlier_distance`` of the target), ``correspondences`` (descriptor pairs
    tried, 0 for PCA), ``trials`` (hypotheses drawn), ``inliers`` (descriptor pairs agreeing
    with the pose)."""

    transformation: np.ndarray
    fitness: float
    inlier_distance: float
    correspondences: int = 0
    trials: int = 0
    inliers: int = 0


@dataclass
class CoarseFeatures:
    """A cloud downsampled for coarse alignment, with normals, descriptors and a k-d tree,
    computed once per scan and reused for every pair it is in."""

    cloud: PointCloud
    features: np.ndarray
    tree: cKDTree
    voxel: float


def coarse_features(
    cloud: PointCloud, voxel: float | None = None, descriptor: str = "fpfh"
) -> CoarseFeatures:
    """Downsample to ``voxel`` (default 5 point spacings) and describe every point."""
    if descriptor not in DESCRIPTORS:
        raise ValueError(f"unknown descriptor {descriptor!r}; use one of {DESCRIPTORS}")
    cloud.require(20, "coarse alignment")
    voxel = voxel or 5.0 * cloud.spacing
    small = voxel_downsample(cloud, voxel).with_normals()
    small.require(20, "coarse alignment after downsampling")
    feats = describe(small.points, small.normals, 5.0 * voxel, descriptor)
    return CoarseFeatures(small, feats, cKDTree(small.points), voxel)


def _fitness(src: np.ndarray, tree: cKDTree, T: np.ndarray, eps: float) -> float:
    d, _ = tree.query(apply(T, src), distance_upper_bound=eps)
    return float(np.mean(np.isfinite(d)))


def ransac(
    source: CoarseFeatures,
    target: CoarseFeatures,
    max_trials: int = 20000,
    confidence: float = 0.999,
    edge_ratio: float = 0.9,
    seed: int = 0,
) -> CoarseResult:
    """RANSAC on three descriptor matches at a time (mutual nearest neighbours).

    Each hypothesis must pass the edge-length checker (the three source distances within
    ``edge_ratio`` of the target's) and the distance checker (all three pairs within
    2 voxels after the fit); survivors are scored by how many matches they explain. The
    number of trials adapts: it stops once 1 − (1 − w³)^N ≥ ``confidence`` for the best
    inlier ratio w so far. The best few hypotheses are refined on their inliers and judged
    by the fitness of the whole coarse source.
    """
    rng = np.random.default_rng(seed)
    si, ti = match_features(source.features, target.features)
    if len(si) < 3:
        si, ti = match_features(source.features, target.features, mutual=False)
    P, Q = source.cloud.points[si], target.cloud.points[ti]
    m = len(P)
    eps = 2.0 * max(source.voxel, target.voxel)
    if m < 3:
        raise RegistrationError(
            f"{source.cloud.name}: no descriptor matches with {target.cloud.name}"
        )
    best: list[tuple[int, np.ndarray]] = []
    best_count = 0
    trials = 0
    batch = 2000
    needed = max_trials
    while trials < min(needed, max_trials):
        pick = rng.integers(0, m, size=(batch, 3))
        trials += batch
        ps, qs = P[pick], Q[pick]
        ds = np.linalg.norm(ps - np.roll(ps, 1, axis=1), axis=-1)
        dq = np.linalg.norm(qs - np.roll(qs, 1, axis=1), axis=-1)
        ok = np.all(
            (np.minimum(ds, dq) >= edge_ratio * np.maximum(ds, dq)) & (ds > 2 * eps), axis=1
        )
        if not ok.any():
            continue
        Ts = fit_rigid_batch(ps[ok], qs[ok])
        moved = np.einsum("bij,bkj->bki", Ts[:, :3, :3], ps[ok]) + Ts[:, None, :3, 3]
        ok_d = np.all(np.linalg.norm(moved - qs[ok], axis=-1) < eps, axis=1)
        Ts = Ts[ok_d]
        if not len(Ts):
            continue
        # Score every surviving hypothesis on all matches at once.
        moved = np.einsum("bij,kj->bki", Ts[:, :3, :3], P) + Ts[:, None, :3, 3]
        counts = np.sum(np.sum((moved - Q) ** 2, axis=-1) < eps * eps, axis=1)
        for b in np.argsort(-counts)[:5]:
            best.append((int(counts[b]), Ts[b]))
        best.sort(key=lambda x: -x[0])
        best = best[:10]
        best_count = best[0][0]
        w = best_count / m
        if w > 0:
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w**3, 1e-12))))
    if not best:
        raise RegistrationError(
            f"{source.cloud.name}: no consistent set of descriptor matches with "
            f"{target.cloud.name} (do the scans overlap?)"
        )
    scored = []
    for _, T in best:
        inl = np.sum((apply(T, P) - Q) ** 2, axis=1) < eps * eps
        if inl.sum() >= 3:
            T, _ = fit_rigid(P[inl], Q[inl])
        scored.append((_fitness(source.cloud.points, target.tree, T, eps), int(inl.sum()), T))
    fit, inliers, T = max(scored, key=lambda x: x[0])
    return CoarseResult(T, fit, eps, m, trials, inliers)


def pca_align(source: CoarseFeatures, target: CoarseFeatures) -> CoarseResult:
    """Align the principal axes of the two clouds (centroids together), trying the four
    proper sign choices of the axes and keeping the one with the best fitness.

    Fails by design on shapes whose principal axes are not distinct (spheres, cylinders,
    cubes: the axes are arbitrary) and on partial overlap (the centroids and axes of the two
    parts differ); RANSAC does not share these failures.
    """
    a, b = source.cloud.points, target.cloud.points
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    _, va = np.linalg.eigh(np.cov((a - ca).T))
    _, vb = np.linalg.eigh(np.cov((b - cb).T))
    eps = 2.0 * max(source.voxel, target.voxel)
    best = None
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        S = np.diag([sx, sy, sx * sy])  # determinant +1: a rotation, not a reflection
        Ra = va if np.linalg.det(va) > 0 else va @ np.diag([1, 1, -1])
        Rb = vb if np.linalg.det(vb) > 0 else vb @ np.diag([1, 1, -1])
        R = Rb @ S @ Ra.T
        T = make_transform(R, cb - R @ ca)
        fit = _fitness(a, target.tree, T, eps)
        if best is None or fit > best.fitness:
            best = CoarseResult(T, fit, eps)
    assert best is not None
    return best
