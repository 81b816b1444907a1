"""Projector-camera radiometric response: a ramp of uniform grey levels, the response fitted to
its capture (a gamma and a look-up table), and pattern pre-compensation with it.

Phase-shift and triangular codecs assume that the camera sees intensities proportional to the
pattern values; a projector's response ``e(l)`` to input level ``l`` (typically gamma ≈ 2.2)
bends sinusoids and triangles and biases the phase. The ramp measures ``e`` up to the scene's
per-pixel gain and offset: ``I(l) = A·e(l) + B``, so ``(I(l) − I(0)) / (I(255) − I(0))`` is the
normalised response ``r(l)`` in every lit pixel, whatever its albedo or ambient light (a
projector's black level only enters through ``B``). A robust (trimmed) mean over pixels gives
the look-up table; a gamma ``r = (l/255)^γ`` is fitted to it as a summary.

Pre-compensation sends ``l = r⁻¹(value)`` for a desired relative intensity ``value``, so that
the projector emits the intended pattern.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SlscanError
from .frames import FrameError, to_float_stack
from .parameters import RAMP, default

LEVELS = 256


@dataclass(frozen=True)
class ResponseRamp:
    """Pattern set for the response calibration: ``levels`` uniform grey frames from 0 to
    255 (both included), evenly spaced."""

    width: int
    height: int
    levels: int = default("ramp", "levels")

    name = "ramp"
    parameters = RAMP

    def __post_init__(self) -> None:
        if not 5 <= self.levels <= 256:
            raise SlscanError(f"a response ramp needs 5 to 256 levels, got {self.levels}")

    @property
    def frame_count(self) -> int:
        return self.levels

    def level_values(self) -> np.ndarray:
        return np.rint(np.linspace(0, 255, self.levels)).astype(np.int64)

    def params(self) -> dict:
        return {"width": self.width, "height": self.height, "levels": self.levels}

    def pattern_names(self) -> list[str]:
        return [f"level_{lv:03d}" for lv in self.level_values()]

    def patterns(self) -> list[np.ndarray]:
        return [np.full((self.height, self.width), lv, np.uint8) for lv in self.level_values()]


@dataclass(frozen=True)
class ResponseCurve:
    """A projector's normalised response.

    Attributes:
        lut: (256,) emitted intensity per input level, normalised to 0 at level 0 and 1 at 255,
            non-decreasing.
        gamma: the gamma that best fits ``lut`` (``(l/255)^γ``).
        gamma_rms: RMS of that fit over the measured levels (how gamma-like the response is).
        pixels: how many camera pixels the fit used.
    """

    lut: np.ndarray
    gamma: float
    gamma_rms: float = 0.0
    pixels: int = 0

    def inverse(self, value: np.ndarray) -> np.ndarray:
        """Input level (float, 0–255) that emits the normalised intensity ``value``."""
        v = np.clip(np.asarray(value, dtype=np.float64), 0.0, 1.0)
        # Strictly increasing copy for interpolation (flat stretches resolve to their start).
        lut = self.lut + np.arange(LEVELS) * 1e-9
        return np.interp(v, lut, np.arange(LEVELS, dtype=np.float64))


def precompensate(value: np.ndarray, gamma: float, response: Sequence[float] | None) -> np.ndarray:
    """uint8 pattern levels that make the projector emit ``value`` (in [0, 1]): through the
    inverse of a measured response LUT when given, else of ``gamma`` (1.0: none)."""
    if response is not None:
        curve = ResponseCurve(np.asarray(response, dtype=np.float64), gamma)
        return np.rint(curve.inverse(value)).astype(np.uint8)
    return np.rint(255 * np.asarray(value, dtype=np.float64) ** (1.0 / gamma)).astype(np.uint8)


def response_lut(response: Sequence[float] | None) -> tuple[float, ...] | None:
    """A response LUT checked (256 finite, non-decreasing values) and as a tuple (hashable,
    for frozen codecs); None stays None.

    Raises:
        ValueError: a malformed LUT.
    """
    if response is None:
        return None
    lut = np.asarray(response, dtype=np.float64).ravel()
    if lut.shape != (LEVELS,) or not np.all(np.isfinite(lut)) or np.any(np.diff(lut) < 0):
        raise SlscanError("a response LUT must be 256 finite, non-decreasing values")
    return tuple(float(x) for x in lut)


def fit_response(
    frames: Sequence[np.ndarray] | np.ndarray,
    levels: Sequence[int],
    min_contrast: float = 0.1,
    max_pixels: int = 200_000,
) -> ResponseCurve:
    """Fit the projector response to a ramp capture.

    Args:
        frames: the camera frames of the ramp, one per level (any dtype, ``H×W``).
        levels: the projected levels, increasing, first 0 and last 255.
        min_contrast: pixels whose 255-minus-0 difference is below this fraction of full
            scale are not used (unlit by the projector, or too dark to measure).
        max_pixels: at most this many pixels (evenly subsampled) enter the fit.

    Raises:
        FrameError: wrong frame count, levels not spanning 0–255, or no usable pixel
            (a dark or saturated ramp), with what to do.
    """
    levels = np.asarray(levels, dtype=np.int64)
    if levels[0] != 0 or levels[-1] != 255 or np.any(np.diff(levels) <= 0):
        raise FrameError("the ramp levels must increase from 0 to 255")
    stack = to_float_stack(frames, len(levels))
    flat = stack.reshape(len(levels), -1)
    lo, hi = flat[0], flat[-1]
    saturated = flat.max(axis=0) >= 0.98
    usable = ((hi - lo) >= min_contrast) & ~saturated
    if usable.sum() < 100:
        sat_share = float(saturated.mean())
        hint = (
            f"{sat_share:.0%} of the pixels are saturated: lower the exposure"
            if sat_share > 0.5
            else "the projector's light barely reaches the camera: raise the exposure or "
            "aim the projector at the surface"
        )
        raise FrameError(
            f"only {int(usable.sum())} pixels have a usable response (contrast of at least "
            f"{min_contrast:.0%} of full scale, never saturated): {hint}"
        )
    idx = np.flatnonzero(usable)
    if len(idx) > max_pixels:
        idx = idx[:: len(idx) // max_pixels + 1]
    sel = flat[:, idx]
    normalised = (sel - sel[0]) / (sel[-1] - sel[0])
    # A trimmed mean, not the median: noise dithers the 8-bit steps, and a mean of dithered
    # values is unbiased where a median snaps to a quantisation level.
    from scipy.interpolate import PchipInterpolator
    from scipy.optimize import minimize_scalar
    from scipy.stats import trim_mean

    measured = trim_mean(normalised, 0.1, axis=1)
    measured[0], measured[-1] = 0.0, 1.0
    measured = np.maximum.accumulate(np.clip(measured, 0.0, 1.0))
    lut = PchipInterpolator(levels, measured)(np.arange(LEVELS))
    lut = np.maximum.accumulate(np.clip(lut, 0.0, 1.0))
    x = levels[1:-1] / 255.0

    def misfit(g: float) -> float:
        return float(np.sum((x**g - measured[1:-1]) ** 2))

    gamma = float(minimize_scalar(misfit, bounds=(0.2, 5.0), method="bounded").x)
    rms = float(np.sqrt(misfit(gamma) / max(len(x), 1)))
    return ResponseCurve(lut, gamma, rms, len(idx))
