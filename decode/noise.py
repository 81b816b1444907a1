"""Camera noise estimated from the capture itself, for per-pixel uncertainty.

A linear camera's temporal noise variance grows linearly with the signal (shot noise plus read
noise): ``σ²(I) = a + b·I``. Each codec has redundancy that exposes the noise (the residual of a
sinusoid fit, or pattern + inverse − white − black); :func:`fit_noise_model` regresses those
residuals against intensity over the whole image, so the model is robust although each pixel
holds only a few residual samples.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..compiled import kernel, use_compiled

# the compiled sampling and binning (the same samples and bins); NumPy where None
_binned_levels = kernel("decode.noise_kernel", "binned_levels")
_pair_samples = kernel("decode.noise_kernel", "pair_samples")

BIN_QUANTILES = np.linspace(0, 1, 21)  # the fit's 20 bins, equally filled
MIN_BIN = 20  # samples for a bin's level to count
NOISE_PAIRS = 3  # pattern/inverse pairs noise_from_pairs reads (the first ones)


@dataclass(frozen=True)
class NoiseModel:
    """Temporal noise of one frame: ``σ²(I) = a + b·I`` (I and σ in normalised [0, 1] units)."""

    a: float
    b: float

    def variance(self, intensity: np.ndarray) -> np.ndarray:
        """Predicted noise variance at ``intensity``."""
        return (self.a + self.b * np.maximum(intensity, 0)).astype(np.float32)

    def sigma(self, intensity: np.ndarray) -> np.ndarray:
        """Predicted noise standard deviation at ``intensity`` (same units)."""
        return np.sqrt(self.variance(intensity))


def _chi2_cdf_at_quantile(dof: int, keep: float) -> float:
    """``P(χ²(dof + 2) ≤ q)`` at ``q`` the ``keep`` quantile of χ²(dof). For one degree of
    freedom (every caller) in closed form: q = z² with z the normal quantile of
    (1 + keep) / 2, and P(χ²₃ ≤ q) = erf(z/√2) − z·√(2/π)·e^(−z²/2) (SciPy's special
    functions, the general case, take 0.3 s to import)."""
    if dof == 1:
        import math
        from statistics import NormalDist

        z = NormalDist().inv_cdf((1 + keep) / 2)
        return math.erf(z / math.sqrt(2)) - z * math.sqrt(2 / math.pi) * math.exp(-z * z / 2)
    from scipy.special import chdtr, chdtri

    return float(chdtr(dof + 2, chdtri(dof, 1 - keep)))


def fit_noise_model(
    intensity: np.ndarray,
    residual_sq: np.ndarray,
    dof: int,
    scale: float = 1.0,
    max_samples: int = 200_000,
    codes: np.ndarray | None = None,
) -> NoiseModel:
    """Fit ``σ² = a + b·I`` to per-pixel squared residuals.

    Args:
        intensity: per-pixel mean intensity (any shape, flattened).
        residual_sq: per-pixel sum of squared residuals, distributed as
            ``scale · σ²(I) · χ²(dof)``.
        dof: degrees of freedom of that sum; scale: its variance factor.
        codes: optionally, an integer code per sample that increases with its intensity
            (the camera's level): sorted by it instead (the same order, by radix).

    The fit uses 1 %-trimmed means of intensity bins (robust to stripe edges and mixed pixels,
    and unbiased for quantised low signals, unlike medians), corrected by the trimmed mean of
    χ²(dof). Where the intensities span less
    than 10 % of full scale the slope is not identifiable and a constant is fitted.
    """
    x = np.asarray(intensity, dtype=np.float64).ravel()
    y = np.asarray(residual_sq, dtype=np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.all():  # (the compiled sampling's are all finite: no copies)
        x, y = x[ok], y[ok]
        if codes is not None:
            codes = np.asarray(codes).ravel()[ok]
    elif codes is not None:
        codes = np.asarray(codes).ravel()
    # Mean of the lowest 99 % of a χ²(dof) sample, relative to σ²: x·f_k(x) = k·f_{k+2}(x).
    keep = 0.99
    trim_factor = scale * dof * _chi2_cdf_at_quantile(dof, keep) / keep

    def level(values: np.ndarray) -> float:
        cut = np.quantile(values, keep)
        return float(values[values <= cut].mean() / trim_factor)

    if x.size < 100:
        return NoiseModel(level(y) if x.size else 1e-6, 0.0)
    binned = None
    if codes is not None and use_compiled(_binned_levels) and codes.dtype == np.uint16:
        # The same bins compiled (30 ms → 8 here); refused where levels do not follow codes.
        binned = _binned_levels(x, y, codes, max_samples, BIN_QUANTILES, keep, MIN_BIN, trim_factor)
    if binned is not None and binned[0]:
        _, medians, means, y = binned
        found = np.isfinite(means)
        xm, ym = list(medians[found]), list(means[found])
    else:
        xm, ym, y = _bins(x, y, codes, max_samples, level)

    def constant() -> NoiseModel:
        return NoiseModel(max(level(y), 1e-12), 0.0)

    if len(xm) < 2 or np.ptp(xm) < 0.1:
        return constant()
    b, a = np.polyfit(np.asarray(xm), np.asarray(ym), 1)
    if a < 0 or b < 0:
        return constant()
    return NoiseModel(float(a), float(b))


def _bins(
    x: np.ndarray,
    y: np.ndarray,
    codes: np.ndarray | None,
    max_samples: int,
    level: Callable[[np.ndarray], float],
) -> tuple[list[float], list[float], np.ndarray]:
    """:func:`fit_noise_model`'s bins in NumPy (the compiled ``binned_levels``' reference):
    at most ``max_samples`` evenly spaced samples sorted by level (or by ``codes``), cut at
    :data:`BIN_QUANTILES`; per bin of :data:`MIN_BIN` samples or more its median level and
    ``level`` of its residuals. Returns those and the residuals in sorted order."""
    if x.size > max_samples:  # an evenly spaced sample (a random one cost 10 ms per decode)
        idx = np.linspace(0, x.size - 1, max_samples).astype(np.int64)
        x, y = x[idx], y[idx]
        codes = None if codes is None else codes[idx]
    # Sorted by intensity once, each bin is a slice (np.quantile of 21 levels of unsorted
    # data took 24 ms, and 20 boolean selections another 9); sorted, a bin's median is its
    # middle and its first sample a binary search.
    order = np.argsort(x if codes is None else codes, kind="stable")
    x, y = x[order], y[order]
    edges = np.quantile(x, BIN_QUANTILES)
    n_bins = BIN_QUANTILES.size - 1
    # Bin k holds edges[k] <= x < edges[k + 1] (the last one the rest).
    starts = np.concatenate([[0], np.searchsorted(x, edges[1:n_bins], side="left"), [x.size]])
    xm, ym = [], []
    for k in range(n_bins):
        lo, hi = int(starts[k]), int(starts[k + 1])
        if hi - lo >= MIN_BIN:
            mid = (lo + hi) // 2
            xm.append(x[mid] if (hi - lo) % 2 else 0.5 * (x[mid - 1] + x[mid]))
            ym.append(level(y[lo:hi]))
    return xm, ym, y


def noise_from_frames(
    frames: Sequence[np.ndarray] | np.ndarray, first: int, stop: int
) -> NoiseModel:
    """:func:`noise_from_pairs` of the pairs at frames ``first … stop − 1`` against the white
    and black frames (0 and 1), from the frames in the camera's own type (as the compiled
    decoders read them: the NumPy decoders' stacks are float, whose levels are not the
    camera's integer codes), reading only the frames it uses: for a decode, and for a capture
    decoded in bands (:mod:`slscan.decode.bands`)."""
    from .frames import frame_stack, white_and_black

    picked = [0, 1, *range(first, min(stop, first + 2 * NOISE_PAIRS))]
    head = np.stack([np.asarray(frames[i]) for i in picked])
    stack, scale = frame_stack(head, len(picked))
    white, black = white_and_black(stack, scale)
    return noise_from_pairs(stack[2:], white, black, scale)


def noise_from_pairs(
    pairs: np.ndarray,
    white: np.ndarray,
    black: np.ndarray,
    scale: float = 1.0,
    max_pairs: int = NOISE_PAIRS,
    stride: int = 4,
) -> NoiseModel:
    """Noise model from binary pattern/inverse pairs (``2k × H × W``, pattern first) and the
    white and black frames: where a pair is clearly on or off, its bright frame differs from
    ``white`` and its dark frame from ``black`` by noise alone (variance 2σ² at the white and
    at the black level), which pins both ends of ``σ²(I)``. Every ``stride``-th pixel along
    each axis is enough for the fit. ``pairs`` may be in the camera's own type, with ``scale``
    mapping its values to [0, 1].

    A sample's level is the mean of its two values, not the reference frame's value: the sum
    of two equally noisy values is independent of their difference, while binned by one of
    them the extreme bins gather that value's noise excursions and with them the largest
    differences (on a uniformly lit surface this inflated the fitted noise floor 2–9×).
    From integer frames the level is the sum of the two camera values (its code), halved
    where it would overflow 16 bits."""
    n_pairs = min(max_pairs, len(pairs) // 2)
    if (
        use_compiled(_pair_samples)
        and isinstance(pairs, np.ndarray)
        and pairs.dtype in (np.uint8, np.uint16)
        and white.dtype == black.dtype == np.float32
    ):
        levels, residuals, codes = _pair_samples(
            pairs, white, black, np.float32(scale), n_pairs, stride
        )
        return fit_noise_model(levels, residuals, dof=1, scale=2.0, codes=codes)
    sub = (slice(None, None, stride), slice(None, None, stride))
    picked = np.asarray(pairs[: 2 * n_pairs][(slice(None), *sub)])
    integer = picked.dtype.kind in "ui"
    values = np.multiply(picked, scale, dtype=np.float32)
    white, black = white[sub], black[sub]
    contrast = white - black

    shift = 1 if 2.0 / np.float64(scale) > 65535.5 else 0  # as the compiled sampling
    unit = np.float64(scale) * (0.5 if shift == 0 else 1.0)

    def level(raw: np.ndarray, value: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The level of the samples of camera values ``raw`` (``value`` in [0, 1]) against
        the reference frame's values ``reference`` (in [0, 1])."""
        if not integer:
            return 0.5 * (value.astype(np.float64) + reference.astype(np.float64))
        code = (raw.astype(np.int64) + np.rint(reference / scale).astype(np.int64)) >> shift
        return code.astype(np.float64) * unit

    levels, residuals = [], []
    for k in range(n_pairs):
        p, q = values[2 * k], values[2 * k + 1]
        clear = np.abs(p - q) > 0.5 * contrast
        bright, dark = np.maximum(p, q), np.minimum(p, q)
        hi = np.maximum(picked[2 * k], picked[2 * k + 1])
        lo = np.minimum(picked[2 * k], picked[2 * k + 1])
        levels += [level(hi, bright, white)[clear], level(lo, dark, black)[clear]]
        residuals += [(bright - white)[clear] ** 2, (dark - black)[clear] ** 2]
    return fit_noise_model(np.concatenate(levels), np.concatenate(residuals), dof=1, scale=2.0)
