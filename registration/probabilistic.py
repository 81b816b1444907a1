"""Probabilistic alternatives to ICP's hard correspondences, for the comparison table.

- **EM-ICP** (Granger & Pennec 2002): each source point is matched to every target point
  near it with a Gaussian weight exp(−d²/2σ²) (plus a uniform outlier term), the rigid fit
  is solved on the weighted mean targets, and σ is annealed towards the noise level.
- **Softassign** (Gold, Rangarajan et al. 1998): the correspondence matrix is made doubly
  stochastic by Sinkhorn's alternate row and column normalisation (with slack for outliers)
  at an increasing inverse temperature β, then the rigid fit.

Both work on the ``k`` nearest target points of each source point (a sparse stand-in for the
dense N×M matrices of the papers) over a downsampled cloud, so they run in seconds rather than
minutes; they are slower and less precise than ICP's final stage, which is why they are
alternatives here, not defaults.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .icp import ICPOptions, evaluate, prepare_source, prepare_target
from .pointcloud import PointCloud
from .result import RegistrationResult
from .transforms import apply, fit_rigid


def _prepared(source: PointCloud, target: PointCloud, voxel: float):
    o = ICPOptions(voxel=voxel)
    tgt = prepare_target(target, o)
    src = prepare_source(source, o, tgt.spacing)
    return src, tgt


def _finish(source, target, T, iterations, method) -> RegistrationResult:
    """Fitness and residuals at the pose found, measured as ICP measures its own."""
    r = evaluate(source, target, T, ICPOptions(metric="point-to-plane"))
    r.iterations = iterations
    r.stop_reason = "annealed"
    r.metric = method
    return r


def em_icp(
    source: PointCloud,
    target: PointCloud,
    init: np.ndarray | None = None,
    sigma_start: float = 8.0,
    sigma_end: float = 1.0,
    anneal: float = 0.8,
    k: int = 8,
    outlier: float = 0.1,
    voxel: float = 4.0,
    steps: int = 3,
) -> RegistrationResult:
    """EM-ICP; σ from ``sigma_start`` to ``sigma_end`` point spacings by factors of
    ``anneal`` with ``steps`` EM iterations at each, ``outlier`` the weight of the uniform
    outlier class."""
    src, tgt = _prepared(source, target, voxel)
    T = np.eye(4) if init is None else np.asarray(init, float).copy()
    tree = cKDTree(tgt.cloud.points)
    sigma = sigma_start * tgt.spacing
    it = 0
    while sigma >= sigma_end * tgt.spacing:
        p = apply(T, src.points)
        d, idx = tree.query(p, k=k, distance_upper_bound=3 * sigma)
        ok = np.isfinite(d)
        g = np.where(ok, np.exp(-0.5 * (np.where(ok, d, 0) / sigma) ** 2), 0.0)
        total = g.sum(axis=1) + outlier
        w = g / total[:, None]
        mass = w.sum(axis=1)
        keep = mass > 1e-6
        q = tgt.cloud.points[np.where(ok, idx, 0)]
        virtual = np.einsum("nk,nkj->nj", w, q)[keep] / mass[keep, None]
        if keep.sum() < 6:
            break
        dT, _ = fit_rigid(p[keep], virtual, mass[keep])
        T = dT @ T
        it += 1
        if it % steps == 0:
            sigma *= anneal
    return _finish(source, target, T, it, "em-icp")


def softassign(
    source: PointCloud,
    target: PointCloud,
    init: np.ndarray | None = None,
    beta_start: float = 0.02,
    beta_end: float = 2.0,
    growth: float = 1.3,
    k: int = 8,
    sinkhorn: int = 10,
    voxel: float = 4.0,
    steps: int = 3,
) -> RegistrationResult:
    """Softassign; β (per squared point spacing) from ``beta_start`` to ``beta_end`` by
    factors of ``growth`` with ``steps`` fits at each, ``sinkhorn`` normalisation sweeps
    per fit."""
    src, tgt = _prepared(source, target, voxel)
    T = np.eye(4) if init is None else np.asarray(init, float).copy()
    tree = cKDTree(tgt.cloud.points)
    n_t = len(tgt.cloud)
    s2 = tgt.spacing**2
    beta = beta_start
    it = 0
    while beta <= beta_end:
        p = apply(T, src.points)
        reach = np.sqrt(12.0 / beta * s2)  # exp(−6): beyond it the weights vanish
        d, idx = tree.query(p, k=k, distance_upper_bound=reach)
        ok = np.isfinite(d)
        m = np.where(ok, np.exp(-beta * np.where(ok, d, 0) ** 2 / s2), 0.0)
        cols = np.where(ok, idx, n_t)
        slack = 0.05
        for _ in range(sinkhorn):
            m = m / (m.sum(axis=1, keepdims=True) + slack)
            colsum = np.bincount(cols.ravel(), m.ravel(), minlength=n_t + 1)[:n_t]
            m = np.where(ok, m / (colsum[np.minimum(cols, n_t - 1)] + slack), 0.0)
        mass = m.sum(axis=1)
        keep = mass > 1e-6
        if keep.sum() < 6:
            break
        q = tgt.cloud.points[np.where(ok, idx, 0)]
        virtual = np.einsum("nk,nkj->nj", m, q)[keep] / mass[keep, None]
        dT, _ = fit_rigid(p[keep], virtual, mass[keep])
        T = dT @ T
        it += 1
        if it % steps == 0:
            beta *= growth
    return _finish(source, target, T, it, "softassign")
