"""Local shape descriptors for coarse alignment: FPFH (Rusu, Blodow & Beetz 2009) and spin
images (Johnson & Hebert 1999). Both need oriented normals; radii are lengths in the cloud's
unit."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError

DESCRIPTORS = ("fpfh", "spin")


def _neighbours(points: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``k`` neighbours within ``radius`` (self excluded): indices N×k (N where absent)
    and distances."""
    d, idx = cKDTree(points).query(points, k=min(k + 1, len(points)), distance_upper_bound=radius)
    return idx[:, 1:], d[:, 1:]


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, k: int = 40) -> np.ndarray:
    """Fast Point Feature Histograms, N×33 (11 bins each of α, φ, θ), each row summing to 200.

    SPFH of a point: the Darboux-frame angles to each neighbour within ``radius``; FPFH: its
    SPFH plus the distance-weighted mean of its neighbours' SPFH.
    """
    n = len(points)
    idx, _ = _neighbours(points, radius, k)
    valid = idx < n
    safe = np.where(valid, idx, 0)
    diff = points[safe] - points[:, None, :]
    dist = np.linalg.norm(diff, axis=-1)
    valid &= dist > 0
    unit = diff / np.where(dist > 0, dist, 1)[..., None]
    u = np.broadcast_to(normals[:, None, :], diff.shape)
    nt = normals[safe]
    v = np.cross(u, unit)
    vn = np.linalg.norm(v, axis=-1)
    valid &= vn > 1e-9
    v = v / np.where(vn > 0, vn, 1)[..., None]
    w = np.cross(u, v)
    alpha = np.einsum("nkj,nkj->nk", v, nt)
    phi = np.einsum("nkj,nkj->nk", u, unit)
    theta = np.arctan2(np.einsum("nkj,nkj->nk", w, nt), np.einsum("nkj,nkj->nk", u, nt))
    bins = 11

    def binned(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return np.clip(((x - lo) / (hi - lo) * bins).astype(int), 0, bins - 1)

    rows = np.repeat(np.arange(n)[:, None], idx.shape[1], axis=1)[valid] * (3 * bins)
    spfh = np.zeros(n * 3 * bins)
    for f, (x, lo, hi) in enumerate(((alpha, -1, 1), (phi, -1, 1), (theta, -np.pi, np.pi))):
        cols = binned(x[valid], lo, hi) + f * bins
        spfh += np.bincount(rows + cols, minlength=len(spfh))
    spfh = spfh.reshape(n, 3 * bins)
    counts = np.maximum(valid.sum(axis=1), 1)[:, None]
    spfh = spfh / counts * 100  # each of the three histograms sums to 100
    wts = np.where(valid, 1.0 / np.where(dist > 0, dist, 1), 0.0)
    nb = np.einsum("nk,nkj->nj", wts, spfh[safe]) / np.maximum(wts.sum(axis=1), 1e-12)[:, None]
    out = spfh + nb
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-12) * 200


def spin_images(
    points: np.ndarray, normals: np.ndarray, radius: float, bins: int = 8, k: int = 60
) -> np.ndarray:
    """Spin images, N×bins²: per point, the 2-D histogram of its neighbours' (α, β) — distance
    from the normal line and signed height along the normal — over a cylinder of radius and
    half-height ``radius``, normalised to sum to 1."""
    n = len(points)
    idx, _ = _neighbours(points, radius * np.sqrt(2), k)
    valid = idx < n
    safe = np.where(valid, idx, 0)
    diff = points[safe] - points[:, None, :]
    beta = np.einsum("nkj,nj->nk", diff, normals)
    alpha = np.sqrt(np.maximum(np.sum(diff * diff, axis=-1) - beta**2, 0))
    valid &= (alpha < radius) & (np.abs(beta) < radius)
    a = np.clip((alpha / radius * bins).astype(int), 0, bins - 1)
    b = np.clip(((beta + radius) / (2 * radius) * bins).astype(int), 0, bins - 1)
    rows = np.repeat(np.arange(n)[:, None], idx.shape[1], axis=1)[valid] * (bins * bins)
    flat = rows + (a * bins + b)[valid]
    img = np.bincount(flat, minlength=n * bins * bins).astype(float).reshape(n, bins * bins)
    return img / np.maximum(img.sum(axis=1, keepdims=True), 1)


def describe(points: np.ndarray, normals: np.ndarray, radius: float, kind: str) -> np.ndarray:
    if kind == "fpfh":
        return fpfh(points, normals, radius)
    if kind == "spin":
        return spin_images(points, normals, radius)
    raise SlscanError(f"unknown descriptor {kind!r}; use one of {DESCRIPTORS}")


def match_features(
    source: np.ndarray, target: np.ndarray, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours in descriptor space: source and target indices of each pair; with
    ``mutual`` only pairs that are each other's nearest.

    Brute force by matrix products in float32: k-d trees are slow in 33 dimensions.
    """
    a = source.astype(np.float32)
    b = target.astype(np.float32)
    s2t = _nearest_rows(a, b)
    if not mutual:
        return np.arange(len(a)), s2t
    t2s = _nearest_rows(b, a)
    keep = t2s[s2t] == np.arange(len(a))
    return np.flatnonzero(keep), s2t[keep]


def _nearest_rows(a: np.ndarray, b: np.ndarray, chunk: int = 256) -> np.ndarray:
    """For each row of ``a`` the index of the nearest row of ``b`` (Euclidean)."""
    half_bb = 0.5 * np.sum(b * b, axis=1)
    out = np.empty(len(a), np.int64)
    bt = np.ascontiguousarray(b.T)
    # Small blocks stay in cache; fresh full-size temporaries cost more in page faults than
    # the product itself.
    for start in range(0, len(a), chunk):
        # |a|² is constant along a row, so the argmin of |b|²/2 − a·b is the nearest.
        d = a[start : start + chunk] @ bt
        np.subtract(half_bb, d, out=d)
        out[start : start + chunk] = np.argmin(d, axis=1)
    return out
