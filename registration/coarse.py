"""Coarse alignment with no initial guess: PCA frames, RANSAC on descriptor matches, and
4-Points Congruent Sets.

Both return a pose good enough for ICP to finish (within its basin: tens of degrees), scored
by the fraction of source points that land within a few spacings of the target.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError
from .features import DESCRIPTORS, describe, match_features
from .pointcloud import PointCloud, RegistrationError, voxel_downsample
from .transforms import apply, fit_rigid, fit_rigid_batch, make_transform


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
        raise SlscanError(f"unknown descriptor {descriptor!r}; use one of {DESCRIPTORS}")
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
    P, Q, _ = descriptor_matches(source, target)
    eps = 2.0 * max(source.voxel, target.voxel)

    def draw(rng: np.random.Generator, batch: int) -> np.ndarray:
        pick = rng.integers(0, len(P), size=(batch, 3))
        ps, qs = P[pick], Q[pick]
        ds = np.linalg.norm(ps - np.roll(ps, 1, axis=1), axis=-1)
        dq = np.linalg.norm(qs - np.roll(qs, 1, axis=1), axis=-1)
        ok = np.all(
            (np.minimum(ds, dq) >= edge_ratio * np.maximum(ds, dq)) & (ds > 2 * eps), axis=1
        )
        if not ok.any():
            return np.zeros((0, 4, 4))
        Ts = fit_rigid_batch(ps[ok], qs[ok])
        moved = np.einsum("bij,bkj->bki", Ts[:, :3, :3], ps[ok]) + Ts[:, None, :3, 3]
        return Ts[np.all(np.linalg.norm(moved - qs[ok], axis=-1) < eps, axis=1)]

    return consensus(source, target, P, Q, eps, draw, 3, max_trials, confidence, seed)


def descriptor_matches(
    source: CoarseFeatures, target: CoarseFeatures
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matched source and target points (mutual nearest descriptors; one-way where fewer
    than three are mutual) and the matched (source, target) coarse indices, M×2."""
    si, ti = match_features(source.features, target.features)
    if len(si) < 3:
        si, ti = match_features(source.features, target.features, mutual=False)
    if len(si) < 3:
        raise RegistrationError(
            f"{source.cloud.name}: no descriptor matches with {target.cloud.name}"
        )
    return source.cloud.points[si], target.cloud.points[ti], np.stack([si, ti], axis=1)


Draw = Callable[[np.random.Generator, int], np.ndarray]


def consensus(
    source: CoarseFeatures,
    target: CoarseFeatures,
    P: np.ndarray,
    Q: np.ndarray,
    eps: float,
    draw: Draw,
    sample_size: int,
    max_trials: int,
    confidence: float,
    seed: int,
    batch: int = 2000,
) -> CoarseResult:
    """The hypothesise-and-verify loop shared by the RANSAC variants.

    ``draw(rng, batch)`` turns ``batch`` random minimal samples (``sample_size`` matches
    each) into the hypotheses that pass its checkers (K×4×4). Every hypothesis is scored by
    the matches P → Q it explains within ``eps``; trials stop once
    1 − (1 − wˢ)^N ≥ ``confidence`` (s = ``sample_size``, w the best inlier ratio so far).
    The ten best are refined on their inliers and judged by the fitness of the whole coarse
    source.
    """
    rng = np.random.default_rng(seed)
    m = len(P)
    best: list[tuple[int, np.ndarray]] = []
    trials = 0
    needed = max_trials
    while trials < min(needed, max_trials):
        Ts = draw(rng, batch)
        trials += batch
        if not len(Ts):
            continue
        counts = np.zeros(len(Ts), np.int64)
        for k in range(0, len(Ts), 256):  # bounded temporaries: 256 × M × 3
            part = Ts[k : k + 256]
            moved = np.einsum("bij,kj->bki", part[:, :3, :3], P) + part[:, None, :3, 3]
            counts[k : k + 256] = np.sum(np.sum((moved - Q) ** 2, axis=-1) < eps * eps, axis=1)
        for b in np.argsort(-counts)[:5]:
            best.append((int(counts[b]), Ts[b]))
        best.sort(key=lambda x: -x[0])
        best = best[:10]
        w = best[0][0] / m
        if w > 0:
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w**sample_size, 1e-12))))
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


def four_pcs(
    source: CoarseFeatures,
    target: CoarseFeatures,
    overlap: float = 0.5,
    bases: int = 40,
    samples: int = 200,
    seed: int = 0,
) -> CoarseResult:
    """4-Points Congruent Sets (Aiger, Mitra & Cohen-Or 2008): no descriptors, only
    distances and affine invariants.

    For each of ``bases`` wide, coplanar 4-point bases {a, b, c, d} of the source (lines ab
    and cd meeting at e with ratios r₁ = |ae|/|ab|, r₂ = |ce|/|cd|), every target pair at
    distance |ab| gives candidate points q₁ + r₁(q₂ − q₁), every pair at |cd| gives
    q₃ + r₂(q₄ − q₃); where the two coincide (and the lines meet at the base's angle) the
    four target points are congruent to the base. Each congruent set's rigid fit is scored by
    its largest common point set (the fitness); the best is kept. ``overlap`` bounds the
    base's width to the part the scans share. The target is searched through ``samples``
    random points within two coarse voxels: a dense scan's coarse cloud (5 spacings) suits
    it; a thin overlap band or a sparse cloud does not (use RANSAC).
    """
    rng = np.random.default_rng(seed)
    P = source.cloud.points
    Qs = target.cloud.points[
        rng.choice(len(target.cloud), min(samples, len(target.cloud)), replace=False)
    ]
    delta = 2.0 * max(source.voxel, target.voxel)
    diameter = float(np.sqrt(np.max(np.ptp(P, axis=0) ** 2 * 3)))
    width = overlap * diameter / np.sqrt(3)
    tree_q = cKDTree(Qs)
    probe = P[rng.choice(len(P), min(600, len(P)), replace=False)]
    best = CoarseResult(np.eye(4), 0.0, delta)
    tried = 0
    for _ in range(bases):
        base = _coplanar_base(P, width, delta, rng)
        if base is None:
            continue
        a, b, c, d = base
        r1, r2, angle = _invariants(a, b, c, d)
        pairs1 = _pairs_at(tree_q, Qs, np.linalg.norm(b - a), delta)
        pairs2 = _pairs_at(tree_q, Qs, np.linalg.norm(d - c), delta)
        if not len(pairs1) or not len(pairs2):
            continue
        e1 = Qs[pairs1[:, 0]] + r1 * (Qs[pairs1[:, 1]] - Qs[pairs1[:, 0]])
        e2 = Qs[pairs2[:, 0]] + r2 * (Qs[pairs2[:, 1]] - Qs[pairs2[:, 0]])
        cand = cKDTree(e1).sparse_distance_matrix(cKDTree(e2), delta, output_type="ndarray")
        if not len(cand):
            continue
        cand = np.stack([cand["i"], cand["j"]], axis=1).astype(np.int64)
        if len(cand) > 2000:
            cand = cand[rng.choice(len(cand), 2000, replace=False)]
        u = Qs[pairs1[cand[:, 0], 1]] - Qs[pairs1[cand[:, 0], 0]]
        v = Qs[pairs2[cand[:, 1], 1]] - Qs[pairs2[cand[:, 1], 0]]
        cos = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        cand = cand[np.abs(cos - np.cos(angle)) < 0.1]
        if not len(cand):
            continue
        quads = np.stack(
            [
                Qs[pairs1[cand[:, 0], 0]],
                Qs[pairs1[cand[:, 0], 1]],
                Qs[pairs2[cand[:, 1], 0]],
                Qs[pairs2[cand[:, 1], 1]],
            ],
            axis=1,
        )
        Ts = fit_rigid_batch(np.broadcast_to(base, quads.shape), quads)
        moved = np.einsum("bij,bkj->bki", Ts[:, :3, :3], np.broadcast_to(base, quads.shape))
        moved += Ts[:, None, :3, 3]
        ok = np.all(np.linalg.norm(moved - quads, axis=-1) < delta, axis=1)
        Ts = Ts[ok]
        tried += len(Ts)
        if not len(Ts):
            continue
        # Score every congruent set on a few points at once; the best three on more.
        few = probe[:60]
        pts = np.einsum("bij,kj->bki", Ts[:, :3, :3], few) + Ts[:, None, :3, 3]
        dist, _ = tree_q.query(pts.reshape(-1, 3), distance_upper_bound=delta)
        quick = np.isfinite(dist).reshape(len(Ts), -1).mean(axis=1)
        for k in np.argsort(-quick)[:3]:
            fit = _fitness(probe, tree_q, Ts[k], delta)
            if fit > best.fitness:
                best = CoarseResult(Ts[k], fit, delta, 0, tried, 0)
    if best.fitness == 0:
        raise RegistrationError(
            f"{source.cloud.name}: 4PCS found no congruent 4-point set in {target.cloud.name} "
            "(raise overlap, or use RANSAC)"
        )
    best.trials = tried
    best.fitness = _fitness(P, target.tree, best.transformation, delta)
    return best


def _coplanar_base(
    P: np.ndarray, width: float, delta: float, rng: np.random.Generator, tries: int = 50
) -> np.ndarray | None:
    """Four points, pairwise about ``width`` apart at most, the fourth within ``delta`` of
    the plane of the first three (and not near their lines)."""
    for _ in range(tries):
        a = P[rng.integers(len(P))]
        near = P[np.linalg.norm(P - a, axis=1) < width]
        if len(near) < 4:
            continue
        b, c = near[rng.choice(len(near), 2, replace=False)]
        n = np.cross(b - a, c - a)
        area = np.linalg.norm(n)
        if area < (0.25 * width) ** 2:
            continue
        n /= area
        dist = np.abs((near - a) @ n)
        spread = np.minimum(np.linalg.norm(near - a, axis=1), np.linalg.norm(near - b, axis=1))
        ok = (
            (dist < 0.5 * delta)
            & (spread > 0.3 * width)
            & (np.linalg.norm(near - c, axis=1) > 0.3 * width)
        )
        if not ok.any():
            continue
        d = near[rng.choice(np.flatnonzero(ok))]
        # Pair the points so that the segments ab and cd cross: try the three pairings.
        for pa, pb, pc, pd in ((a, b, c, d), (a, c, b, d), (a, d, b, c)):
            r1, r2, _ = _invariants(pa, pb, pc, pd)
            if 0.05 < r1 < 0.95 and 0.05 < r2 < 0.95:
                return np.stack([pa, pb, pc, pd])
    return None


def _invariants(a, b, c, d) -> tuple[float, float, float]:
    """Where lines ab and cd pass closest: r₁ along ab, r₂ along cd, and their angle."""
    u, v, w0 = b - a, d - c, a - c
    A, B, C = u @ u, u @ v, v @ v
    D, E = u @ w0, v @ w0
    den = A * C - B * B
    if den <= 1e-12:
        return -1.0, -1.0, 0.0
    r1 = (B * E - C * D) / den
    r2 = (A * E - B * D) / den
    angle = float(np.arccos(np.clip(B / np.sqrt(A * C), -1, 1)))
    return float(r1), float(r2), angle


def _pairs_at(tree: cKDTree, Q: np.ndarray, distance: float, delta: float) -> np.ndarray:
    """Ordered index pairs (both orders) of points ``distance`` ± ``delta`` apart."""
    close = tree.query_pairs(distance + delta, output_type="ndarray")
    if not len(close):
        return np.zeros((0, 2), int)
    d = np.linalg.norm(Q[close[:, 0]] - Q[close[:, 1]], axis=1)
    close = close[d > distance - delta]
    return np.concatenate([close, close[:, ::-1]])
