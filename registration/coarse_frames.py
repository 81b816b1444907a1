"""RANSAC with smaller minimal samples: two oriented point pairs (surfel pairs), or one
pair with local reference frames.

Three matched points fix a pose; an oriented point carries more, so fewer matches do. With
inlier ratio w, the trials needed fall from log(1 − p)/log(1 − w³) to …/log(1 − w²) and
…/log(1 − w): at w = 0.05 and p = 0.999, 55 000, 2 800 and 135 trials.
"""

from __future__ import annotations

import numpy as np

from .coarse import CoarseFeatures, CoarseResult, consensus, descriptor_matches
from .transforms import fit_rigid_batch


def ransac_surfels(
    source: CoarseFeatures,
    target: CoarseFeatures,
    max_trials: int = 20000,
    confidence: float = 0.999,
    angle_tolerance: float = 15.0,
    edge_ratio: float = 0.9,
    seed: int = 0,
) -> CoarseResult:
    """RANSAC on two descriptor matches with their normals (surfel pairs).

    A pair of oriented points (p₁, n₁), (p₂, n₂) has four pose-invariant numbers — the
    point-pair feature: |d| with d = p₂ − p₁, ∠(n₁, d), ∠(n₂, d), ∠(n₁, n₂). A sample whose
    source and target features disagree (length outside ``edge_ratio``, an angle by more
    than ``angle_tolerance`` degrees) is dropped before any fit; the pose of the rest is the
    least-squares fit of the two points and the two points offset along their normals.
    """
    P, Q, idx = descriptor_matches(source, target)
    N = source.cloud.normals[idx[:, 0]]
    M = target.cloud.normals[idx[:, 1]]
    eps = 2.0 * max(source.voxel, target.voxel)
    cos_tol = np.cos(np.radians(angle_tolerance))

    def features(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = p[:, 1] - p[:, 0]
        length = np.linalg.norm(d, axis=1)
        u = d / np.maximum(length, 1e-12)[:, None]
        angles = np.stack(
            [
                np.einsum("ij,ij->i", n[:, 0], u),
                np.einsum("ij,ij->i", n[:, 1], u),
                np.einsum("ij,ij->i", n[:, 0], n[:, 1]),
            ],
            axis=1,
        )
        return length, np.arccos(np.clip(angles, -1, 1))

    def draw(rng: np.random.Generator, batch: int) -> np.ndarray:
        pick = rng.integers(0, len(P), size=(batch, 2))
        ls, a_s = features(P[pick], N[pick])
        lq, a_q = features(Q[pick], M[pick])
        ok = (np.minimum(ls, lq) >= edge_ratio * np.maximum(ls, lq)) & (ls > 2 * eps)
        ok &= np.all(np.cos(a_s - a_q) >= cos_tol, axis=1)
        if not ok.any():
            return np.zeros((0, 4, 4))
        pick = pick[ok]
        offset = 0.5 * ls[ok][:, None, None]
        src = np.concatenate([P[pick], P[pick] + offset * N[pick]], axis=1)
        dst = np.concatenate([Q[pick], Q[pick] + offset * M[pick]], axis=1)
        Ts = fit_rigid_batch(src, dst)
        moved = np.einsum("bij,bkj->bki", Ts[:, :3, :3], P[pick]) + Ts[:, None, :3, 3]
        return Ts[np.all(np.linalg.norm(moved - Q[pick], axis=-1) < eps, axis=1)]

    return consensus(source, target, P, Q, eps, draw, 2, max_trials, confidence, seed)


def local_frames(
    features: CoarseFeatures,
    indices: np.ndarray,
    radius: float | None = None,
    neighbours: int = 100,
) -> np.ndarray:
    """Local reference frames (K×3×3, rows x, y, z) of the coarse points ``indices``.

    z is the point's normal; x the dominant direction of the distance-weighted covariance of
    its ``neighbours`` nearest within ``radius`` (default: the descriptor radius, 5 voxels)
    projected on the tangent plane, its sign that of the weighted third moment of the
    neighbours along it (a skew; SHOT's majority count flips more often on a resampled
    cloud); y = z × x. On the bunny's 5-spacing clouds resampled after a turn, 98 % of z and
    55 % of x agree within 25°: where the neighbourhood is nearly isotropic x is arbitrary,
    and the consensus step discards those matches.
    """
    radius = radius or 5.0 * features.voxel
    pts, nrm = features.cloud.points, features.cloud.normals
    k = min(neighbours, len(pts))
    dist, near = features.tree.query(pts[indices], k=k, distance_upper_bound=radius)
    valid = np.isfinite(dist)
    near = np.where(valid, near, 0)
    z = nrm[indices]
    d = pts[near] - pts[indices][:, None, :]
    w = np.where(valid, np.maximum(radius - np.where(valid, dist, 0), 0.0), 0.0)
    tangential = d - np.einsum("kn,kj->knj", np.einsum("knj,kj->kn", d, z), z)
    C = np.einsum("kn,kni,knj->kij", w, tangential, tangential)
    _, vecs = np.linalg.eigh(C)
    x = vecs[:, :, 2]
    x -= np.einsum("kj,kj->k", x, z)[:, None] * z
    x /= np.maximum(np.linalg.norm(x, axis=1), 1e-12)[:, None]
    side = np.einsum("kn,kn->k", w, np.einsum("knj,kj->kn", tangential, x) ** 3)
    x[side < 0] *= -1
    return np.stack([x, np.cross(z, x), z], axis=1)


def ransac_frames(
    source: CoarseFeatures,
    target: CoarseFeatures,
    max_trials: int = 20000,
    confidence: float = 0.999,
    seed: int = 0,
) -> CoarseResult:
    """RANSAC on single descriptor matches with local reference frames: each match alone
    gives a pose, R = F_qᵀ F_p and t = q − R p (frames of :func:`local_frames`), so every
    match is a hypothesis and the trial count is that of a one-point sample."""
    P, Q, idx = descriptor_matches(source, target)
    Fp = local_frames(source, idx[:, 0])
    Fq = local_frames(target, idx[:, 1])
    eps = 2.0 * max(source.voxel, target.voxel)
    R = np.einsum("kji,kjl->kil", Fq, Fp)  # F_qᵀ F_p: source frame axes onto target's
    Ts = np.tile(np.eye(4), (len(P), 1, 1))
    Ts[:, :3, :3] = R
    Ts[:, :3, 3] = Q - np.einsum("kij,kj->ki", R, P)

    def draw(rng: np.random.Generator, batch: int) -> np.ndarray:
        return Ts[rng.integers(0, len(Ts), size=min(batch, len(Ts)))]

    return consensus(source, target, P, Q, eps, draw, 1, max_trials, confidence, seed, batch=500)
