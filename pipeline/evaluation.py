"""Scoring decoded correspondences and reconstructions against simulated ground truth."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..decode.correspondence import Correspondence
from ..errors import SlscanError
from ..simulate.ground_truth import GroundTruth
from ..triangulate.rangemap import RangeMap


@dataclass(frozen=True)
class DecodeScore:
    """Decoder accuracy on the projector-lit pixels of a simulated capture.

    ``exact``: fraction of lit pixels decoded to the ground-truth integer column (and row);
    ``off_by_more_than_one``: fraction of lit pixels more than one projector pixel off the
    ground-truth integer; ``coverage``: fraction of lit pixels decoded; ``false_positive``:
    decoded pixels outside the lit mask, as a fraction of lit pixels. Sub-pixel statistics
    (projector pixels, against the continuous truth) over decoded lit pixels that are not
    mixed (footprint across a depth discontinuity): ``rms_u``, ``rms_v``, ``p99_u``, and
    ``gross``: the fraction with an error above 1 px; ``gross_mixed``: the same among the
    decoded mixed pixels, whose pixel-centre truth is ambiguous. ``sigma_ratio_u``: how
    honest the decoder's predicted σ is, RMS error of u over RMS predicted ``sigma_u`` on the
    same pixels (not mixed, not gross; 1.0: honest, above 1: over-confident; NaN without a
    predicted σ).
    """

    lit_pixels: int
    coverage: float
    exact: float
    off_by_more_than_one: float
    false_positive: float
    rms_u: float
    rms_v: float
    p99_u: float
    gross: float
    gross_mixed: float
    sigma_ratio_u: float = float("nan")

    def as_dict(self) -> dict:
        return asdict(self)


def score_correspondence(corr: Correspondence, gt: GroundTruth) -> DecodeScore:
    lit = gt.lit_mask
    n_lit = int(lit.sum())
    if n_lit == 0:
        raise SlscanError("the ground truth has no projector-lit pixels")
    dec = corr.mask & lit
    clean = dec & ~gt.mixed_mask
    mixed = dec & gt.mixed_mask
    exact = dec.copy()
    far = np.zeros_like(dec)
    gross = np.zeros_like(dec)
    rms, p99, ratio = [], float("nan"), float("nan")
    for axis, truth in (("u", gt.u), ("v", gt.v)):
        value = getattr(corr, axis)
        if not np.any(np.isfinite(value)):
            rms.append(float("nan"))
            continue
        err = value - truth
        exact &= np.floor(truth + 0.5) == value
        far |= dec & (np.abs(value - np.floor(truth + 0.5)) > 1)
        gross |= dec & (np.abs(err) > 1)
        e = err[clean]
        rms.append(float(np.sqrt(np.mean(e**2))) if e.size else float("nan"))
        if axis == "u" and e.size:
            p99 = float(np.percentile(np.abs(e), 99))
            ratio = _sigma_ratio(e, None if corr.sigma_u is None else corr.sigma_u[clean])
    return DecodeScore(
        lit_pixels=n_lit,
        coverage=float(dec.sum() / n_lit),
        exact=float(exact.sum() / n_lit),
        off_by_more_than_one=float(far.sum() / n_lit),
        false_positive=float((corr.mask & ~lit).sum() / n_lit),
        rms_u=rms[0],
        rms_v=rms[1],
        p99_u=p99,
        gross=float((gross & clean).sum() / max(clean.sum(), 1)),
        gross_mixed=float((gross & mixed).sum() / max(mixed.sum(), 1)),
        sigma_ratio_u=ratio,
    )


def _sigma_ratio(err: np.ndarray, sigma: np.ndarray | None) -> float:
    """RMS of ``err`` over RMS of ``sigma`` where both are finite and the error is not gross
    (> 1 px: a wrong decode, counted separately, not noise)."""
    if sigma is None:
        return float("nan")
    keep = np.isfinite(err) & np.isfinite(sigma) & (np.abs(err) <= 1)
    if not keep.any():
        return float("nan")
    return float(np.sqrt(np.mean(err[keep] ** 2) / np.mean(sigma[keep] ** 2)))


@dataclass(frozen=True)
class DepthScore:
    """Depth error (reconstruction − truth, mm) over pixels valid in both; ``rms_unmixed``
    leaves out mixed pixels (footprint across a depth discontinuity)."""

    points: int
    rms: float
    median_abs: float
    p99_abs: float
    rms_unmixed: float

    def as_dict(self) -> dict:
        return asdict(self)


def depth_error(rangemap: RangeMap, gt: GroundTruth) -> np.ndarray:
    """``H×W`` signed depth error in mm, NaN where either is invalid."""
    err = rangemap.depth - gt.depth
    err[~(rangemap.mask & gt.hit_mask)] = np.nan
    return err


def score_depth(rangemap: RangeMap, gt: GroundTruth) -> DepthScore:
    err = depth_error(rangemap, gt)
    e = np.abs(err[np.isfinite(err)])
    if e.size == 0:
        return DepthScore(0, *([float("nan")] * 4))
    clean = np.abs(err[np.isfinite(err) & ~gt.mixed_mask])
    return DepthScore(
        int(e.size),
        float(np.sqrt(np.mean(e**2))),
        float(np.median(e)),
        float(np.percentile(e, 99)),
        float(np.sqrt(np.mean(clean**2))) if clean.size else float("nan"),
    )


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares sphere through N×3 points (algebraic fit refined by Gauss–Newton on the
    geometric distance).

    Returns:
        centre (3,), radius, and the signed radial residuals (N,) in the points' units.
    """
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 4:
        raise SlscanError("a sphere fit needs at least 4 points")
    A = np.hstack([2 * P, np.ones((len(P), 1))])
    b = np.sum(P**2, axis=1)
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(sol[3] + c @ c))
    for _ in range(20):
        d = P - c
        dist = np.linalg.norm(d, axis=1)
        res = dist - r
        J = np.hstack([-d / dist[:, None], -np.ones((len(P), 1))])
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        c = c + step[:3]
        r += float(step[3])
        if np.linalg.norm(step) < 1e-12:
            break
    res = np.linalg.norm(P - c, axis=1) - r
    return c, r, res
