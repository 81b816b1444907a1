"""Coarse alignment by a global feature: the Extended Gaussian Image (Horn 1984).

The EGI of a scan is the distribution of its surface normals over the unit sphere (each
coarse point standing for about the same area). A rotation of the object rotates its EGI,
so the rotation is found by correlating the two EGIs over rotations, with no descriptors
and no point matches; the translation is then the peak of the 3-D cross-correlation of the
two occupancy grids (one FFT). It needs the scans to see much the same part of the object:
the EGI of a partial view is that of its visible half, so it suits large overlaps and whole
shapes, and fails on rotationally symmetric EGIs (planes, spheres, cylinders).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .coarse import CoarseFeatures, CoarseResult, _fitness
from .pointcloud import RegistrationError
from .transforms import apply, make_transform

_ROWS, _COLS = 64, 128  # the sphere's equirectangular grid: cells of 2.8°


def _grid_directions() -> np.ndarray:
    theta = (np.arange(_ROWS) + 0.5) / _ROWS * np.pi
    phi = (np.arange(_COLS) + 0.5) / _COLS * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def gaussian_image(normals: np.ndarray, kappa: float = 30.0, limit: int = 3000) -> np.ndarray:
    """The EGI on a 64×128 (θ, φ) grid, smoothed by a von Mises–Fisher kernel of
    concentration ``kappa`` (about 1/√κ rad wide) and normalised to mean 1."""
    if len(normals) > limit:
        normals = normals[np.linspace(0, len(normals) - 1, limit).astype(int)]
    g = _grid_directions().reshape(-1, 3)
    egi = np.zeros(len(g))
    for k in range(0, len(normals), 500):
        egi += np.exp(kappa * (g @ normals[k : k + 500].T - 1.0)).sum(axis=1)
    return (egi / max(egi.mean(), 1e-12)).reshape(_ROWS, _COLS)


def _lookup(egi: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The EGI's value in the cell of each unit direction (…×3)."""
    theta = np.arccos(np.clip(directions[..., 2], -1, 1))
    phi = np.arctan2(directions[..., 1], directions[..., 0]) % (2 * np.pi)
    r = np.minimum((theta / np.pi * _ROWS).astype(int), _ROWS - 1)
    c = np.minimum((phi / (2 * np.pi) * _COLS).astype(int), _COLS - 1)
    return egi[r, c]


def rotation_scores(egi: np.ndarray, normals: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Mean target EGI under each rotated source normal: the EGIs' correlation, one per
    rotation (K×3×3)."""
    scores = np.empty(len(rotations))
    for k in range(0, len(rotations), 500):
        turned = np.einsum("bij,nj->bni", rotations[k : k + 500], normals)
        scores[k : k + 500] = _lookup(egi, turned).mean(axis=1)
    return scores


def translation_by_correlation(source: np.ndarray, target: np.ndarray, cell: float) -> np.ndarray:
    """The shift t maximising the overlap of the occupancy grids of ``source + t`` and
    ``target`` (cells of ``cell``), by FFT cross-correlation of the grids blurred by one
    cell; the peak is refined to a fraction of a cell by a parabola on each axis."""
    lo_s, lo_t = source.min(axis=0), target.min(axis=0)
    ext = np.maximum(np.ptp(source, axis=0), np.ptp(target, axis=0))
    shape = tuple(int(n) for n in 2 ** np.ceil(np.log2(2 * (ext / cell) + 4)))

    def occupancy(points: np.ndarray, lo: np.ndarray) -> np.ndarray:
        grid = np.zeros(shape)
        idx = np.floor((points - lo) / cell).astype(int) + 1
        np.add.at(grid, tuple(idx.T), 1.0)
        grid = np.minimum(grid, 1.0)
        for axis in range(3):  # a [1, 2, 1] blur: neighbouring cells count half
            grid = 2 * grid + np.roll(grid, 1, axis) + np.roll(grid, -1, axis)
        return grid

    corr = np.fft.irfftn(
        np.fft.rfftn(occupancy(target, lo_t)) * np.conj(np.fft.rfftn(occupancy(source, lo_s))),
        s=shape,
        axes=(0, 1, 2),
    )
    peak = np.array(np.unravel_index(np.argmax(corr), shape), float)
    for axis in range(3):
        i = tuple(int(x) for x in peak)
        before = list(i)
        after = list(i)
        before[axis] = (i[axis] - 1) % shape[axis]
        after[axis] = (i[axis] + 1) % shape[axis]
        a, b, c = corr[tuple(before)], corr[i], corr[tuple(after)]
        den = a - 2 * b + c
        if den < 0:
            peak[axis] += 0.5 * (a - c) / den
    shape_arr = np.array(shape, float)
    peak = np.where(peak > shape_arr / 2, peak - shape_arr, peak)
    return lo_t - lo_s + peak * cell


def egi_align(
    source: CoarseFeatures,
    target: CoarseFeatures,
    candidates: int = 6000,
    keep: int = 8,
    seed: int = 0,
) -> CoarseResult:
    """Rotation by EGI correlation over ``candidates`` uniformly random rotations, the
    ``keep`` best polished by two rounds of local search (5° then 1.5°), each completed by
    the correlation translation and judged by its fitness; the fittest is returned."""
    src, tgt = source.cloud, target.cloud
    if src.normals is None or tgt.normals is None:
        raise RegistrationError("EGI alignment needs normals on both scans")
    egi = gaussian_image(tgt.normals)
    rng = np.random.default_rng(seed)
    normals = src.normals[rng.choice(len(src), min(400, len(src)), replace=False)]
    rotations = Rotation.random(candidates, random_state=seed).as_matrix()
    scores = rotation_scores(egi, normals, rotations)
    eps = 2.0 * max(source.voxel, target.voxel)
    best = CoarseResult(np.eye(4), 0.0, eps, 0, candidates, 0)
    for k in np.argsort(-scores)[:keep]:
        R, score = rotations[k], scores[k]
        for step in (5.0, 1.5):
            turns = (
                Rotation.from_rotvec(rng.normal(size=(200, 3)) * np.radians(step)).as_matrix() @ R
            )
            local = rotation_scores(egi, normals, turns)
            if local.max() > score:
                R, score = turns[np.argmax(local)], float(local.max())
        t = translation_by_correlation(
            apply(make_transform(R, np.zeros(3)), src.points), tgt.points, eps
        )
        T = make_transform(R, t)
        fit = _fitness(src.points, target.tree, T, eps)
        if fit > best.fitness:
            best = CoarseResult(T, fit, eps, 0, candidates, 0)
    if best.fitness == 0:
        raise RegistrationError(
            f"{src.name}: no rotation of its Gaussian image fits {tgt.name} (use RANSAC)"
        )
    return best
