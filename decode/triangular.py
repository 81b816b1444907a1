"""Triangular-pattern phase shifting by intensity ratio (Jia, Kofman & English, 2007).

Pattern i of N (N = 2, 3, 4 or 6) along an axis is a triangle wave of pitch T shifted by
``i·T/N``: ``t_i(x) = tri((x + 0.5)/T − i/N)`` with ``tri(s) = 1 − |1 − 2·frac(s)|`` (0 at the
start of a pitch, 1 in its middle). After normalising each camera sample by the white and
black frames, ``y_i = (I_i − I_black)/(I_white − I_black)``:

* The pitch splits into 2N regions (region number R = 1 … 2N) inside which every pattern is
  linear in the position, rising or falling. The *intensity ratio* ``r = 2N·s`` (s the position
  within the pitch, in [0, 1)) ramps from 0 to 2N over the pitch: ``r = (R − 1) + r0`` with the
  in-region ratio r0 in [0, 1]. This decoder finds R and r0 together, by the least-squares fit
  of each region's linear model to all N samples (the region with the smallest residual wins;
  two mirrored regions that tie exactly, as 8-bit samples symmetric about their boundary do,
  give that boundary), which reduces to the paper's closed-form ratios for ideal patterns and
  uses every sample.
* N = 2 gives one rising and one falling region per pitch that intensities alone cannot tell
  apart; the half-pitch Gray code tells them (and makes the result continuous across edges).
* Temporal unwrapping across pitches: the same complementary half-period Gray code as the
  phase-shift codec (:mod:`slscan.decode.temporal`), so the result is an absolute projector
  coordinate.

The ratio assumes a linear projector-camera response: pass the projector's ``gamma`` to
pre-compensate the patterns (from ``slscan calibrate-response`` on a real rig, or the
simulator's gamma).

Frame order: ``white``, ``black``, then per axis (columns, then rows) the Gray bits (pattern,
inverse; most significant first) followed by the N triangular patterns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..compiled import kernel, use_compiled
from ..errors import SlscanError
from .correspondence import Correspondence, assemble
from .frames import frame_stack, to_float_stack, white_and_black
from .layout import AxisPatterns, lit_mask, lit_pixels
from .noise import NoiseModel, noise_from_frames, noise_from_pairs
from .parameters import TRIANGULAR, default
from .response import precompensate, response_lut
from .temporal import UNWRAP_TOLERANCE, PeriodCode

# the compiled kernel (the same results, many times faster); NumPy where None
_kernel = kernel("decode.triangular_kernel", "ratio_axis")


STEPS = (2, 3, 4, 6)
AXES = ("both", "columns", "rows")


def triangle(s: np.ndarray) -> np.ndarray:
    """Triangle wave with period 1: 0 at integers, 1 at half-integers."""
    return 1.0 - np.abs(1.0 - 2.0 * np.mod(s, 1.0))


def region_models(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per region ρ (2N of them) and pattern i, ``t_i(s) = a[ρ, i] + b[ρ, i]·s`` on
    ``s ∈ [ρ/2N, (ρ+1)/2N)``.

    For even N the triangles' corners fall on multiples of 1/N only, so regions 2m and
    2m + 1 lie on one line: their models are computed at that line's middle and are equal
    to the bit (the compiled kernel evaluates each line once for both of its regions)."""
    n_reg = 2 * steps
    span = region_span(steps)
    a = np.zeros((n_reg, steps))
    b = np.zeros((n_reg, steps))
    for rho in range(n_reg):
        mid = (rho // span + 0.5) * span / n_reg
        for i in range(steps):
            phase = np.mod(mid - i / steps, 1.0)
            slope = 2.0 if phase < 0.5 else -2.0
            b[rho, i] = slope
            a[rho, i] = triangle(mid - i / steps) - slope * mid
    return a, b


def region_span(steps: int) -> int:
    """Consecutive regions on one line of every pattern: 2 for even N, 1 for odd N."""
    return 2 if steps % 2 == 0 else 1


def region_sums(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``3 × 2N``: each region model's Σb², Σa² and Σab over the patterns (the least-squares
    fit's constants, computed once for both decoders)."""
    return np.stack([np.sum(b * b, axis=1), np.sum(a * a, axis=1), np.sum(a * b, axis=1)])


TIE = 1e-12
"""Residuals this close are a tie: samples symmetric about a region boundary (8-bit levels
make them exactly symmetric often: 0.8 % of a sphere's pixels) fit the two mirrored regions
equally well, one either side of the boundary where the pixel lies."""


def tie_position(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Positions in [0, 1] of two regions that fit equally well → their mean on the circle
    (the boundary between them; measured: RMS error −1 to −2.5 % over the old first-found
    rule on plane, sphere and bunny)."""
    wrapped = 0.5 * (p + q + 1.0)
    wrapped = np.where(wrapped >= 1.0, wrapped - 1.0, wrapped)
    return np.where(np.abs(p - q) > 0.5, wrapped, 0.5 * (p + q))


@dataclass(frozen=True)
class Triangular(AxisPatterns):
    """Triangular phase-shift codec with intensity-ratio wrapping and Gray-code unwrapping.

    Attributes:
        width, height: projector resolution.
        steps: 2, 3, 4 or 6 shifted triangular patterns per axis.
        pitch: triangle period in projector pixels.
        axes: ``both``, ``columns`` or ``rows``.
        gamma: projector gamma the patterns are pre-compensated for (1.0: none).
        response: a measured projector response (256 normalised values per input level, as
            ``slscan calibrate-response`` stores in the rig) to pre-compensate the patterns
            with instead of ``gamma``.
        min_contrast: minimum white − black contrast, fraction of full scale.
        max_misfit: largest RMS misfit of the samples to the triangle model beyond noise, as a
            fraction of the contrast (mixed or saturated pixels fail it).
        max_sigma: pixels whose predicted σ of u or v exceeds this (projector px) are
            invalid: at 0.25 px a 1 px error is a 4σ event.
    """

    width: int
    height: int
    steps: int = default("triangular", "steps")
    pitch: float = default("triangular", "pitch")
    axes: str = default("triangular", "axes")
    gamma: float = default("triangular", "gamma")
    min_contrast: float = default("triangular", "min_contrast")
    max_misfit: float = default("triangular", "max_misfit")
    max_sigma: float = default("triangular", "max_sigma")
    response: tuple[float, ...] | None = None

    name = "triangular"
    parameters = TRIANGULAR

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise SlscanError(
                f"projector size must be at least 2x2, got {self.width}x{self.height}"
            )
        if self.steps not in STEPS:
            raise SlscanError(f"steps must be one of {STEPS}, got {self.steps}")
        if not 4 <= self.pitch <= min(self.width, self.height) / 2:
            raise SlscanError(f"pitch must lie in [4, {min(self.width, self.height) / 2}] px")
        if self.axes not in AXES:
            raise SlscanError(f"axes must be one of {AXES}, got {self.axes!r}")
        if self.gamma <= 0 or not 0 < self.min_contrast < 1:
            raise SlscanError("gamma must be > 0 and min_contrast in (0, 1)")
        object.__setattr__(self, "response", response_lut(self.response))

    def params(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "steps": self.steps,
            "pitch": self.pitch,
            "axes": self.axes,
            "gamma": self.gamma,
            "min_contrast": self.min_contrast,
            "max_misfit": self.max_misfit,
            "max_sigma": self.max_sigma,
            "response": None if self.response is None else list(self.response),
        }

    def _axis_rows(self, size: int) -> tuple[list[str], list[np.ndarray]]:
        code = PeriodCode(size, self.pitch)
        names, rows = [], []
        for i, stripe in enumerate(code.stripes()):
            b = code.bits - 1 - i
            names += [f"gray{b:02d}", f"gray{b:02d}_inv"]
            rows += [stripe, 255 - stripe]
        s = (np.arange(size) + 0.5) / self.pitch
        for i in range(self.steps):
            names.append(f"tri{i}")
            rows.append(precompensate(triangle(s - i / self.steps), self.gamma, self.response))
        return names, rows

    # ------------------------------------------------------------------ decoder
    band_halo = 0  # each pixel decodes from its own samples (see slscan.decode.bands)

    def noise_model(self, frames: Sequence[np.ndarray] | np.ndarray) -> NoiseModel:
        """The camera noise :meth:`decode` estimates from a capture, reading only the frames
        it comes from: to pass to :meth:`decode` of bands of the capture."""
        return noise_from_frames(frames, 2, len(frames))

    def decode(
        self, frames: Sequence[np.ndarray] | np.ndarray, noise: NoiseModel | None = None
    ) -> Correspondence:
        """Decode to sub-pixel ``u``/``v`` with predicted ``sigma_u``/``sigma_v``; ``noise``
        (default: estimated from ``frames``) is the camera noise behind them, given where
        ``frames`` are a band of a larger capture (:meth:`noise_model` of the whole).

        Raises:
            FrameError: wrong frame count or sizes, or no pixel with projector contrast.
        """
        if use_compiled(_kernel):
            return self._decode_compiled(frames, noise)
        stack = to_float_stack(frames, self.frame_count)
        white, black = stack[0], stack[1]
        lit, inv_c = lit_pixels(white, black, self.min_contrast)
        noise = noise or noise_from_frames(frames, 2, self.frame_count)
        mask = lit & (white < 0.999)
        out = {"col": None, "row": None}
        k = 2
        for axis, size in self._axes():
            code = PeriodCode(size, self.pitch)
            pairs = stack[k : k + 2 * code.bits]
            k += 2 * code.bits
            tri = stack[k : k + self.steps]
            k += self.steps
            half = code.decode(pairs[0::2] - pairs[1::2])
            y = (tri - black) * inv_c
            frac, misfit = self._ratio(y, half)
            if self.steps == 2:
                # Regions come from the Gray code's half periods: continuous, no unwrap jumps.
                x = ((half >> 1) + frac) * self.pitch - 0.5
                consistent = np.ones_like(mask)
            else:
                x, consistent = code.unwrap(frac, half)
            var_y = sum(noise.variance(t) for t in tri) * inv_c**2 + noise.variance(black) * (
                self.steps * inv_c**2
            )
            floor = pattern_floor(self, size)
            sigma = np.sqrt(self.pitch**2 * var_y / self._sigma_scale + floor**2)
            # Misfit beyond noise: the model error allowed plus 3σ of the per-sample noise.
            allowed = self.max_misfit + 3.0 * np.sqrt(var_y / self.steps)
            ok = consistent & (misfit <= allowed) & ~np.any(tri >= 0.999, axis=0)
            mask &= ok & (x > -0.5) & (x < size - 0.5) & (sigma <= self.max_sigma)
            out[axis] = (x.astype(np.float32), sigma.astype(np.float32))
        u, su = out["col"] or (None, None)
        v, sv = out["row"] or (None, None)
        return assemble(mask, u, v, su, sv, white, black)

    @property
    def _sigma_scale(self) -> float:
        """σ of the position (px) = pitch · σ_y / √(this): the ratio's sensitivity."""
        return 4.0 * self.steps**2 if self.steps > 2 else 16.0

    def _decode_compiled(
        self, frames: Sequence[np.ndarray] | np.ndarray, noise: NoiseModel | None
    ) -> Correspondence:
        """:meth:`decode` by the compiled kernel, one pass per axis over the frames in their
        own type (the NumPy path is its reference)."""
        stack, scale = frame_stack(frames, self.frame_count)
        white, black = white_and_black(stack, scale)
        lit_mask(white, black, self.min_contrast)  # raises where nothing is lit
        noise = noise or noise_from_pairs(stack[2:], white, black, scale)
        a, b = region_models(self.steps)
        sums = region_sums(a, b)
        mask = np.ones(white.shape, bool)
        out = {"col": (None, None), "row": (None, None)}
        k = 2
        for axis, size in self._axes():
            code = PeriodCode(size, self.pitch)
            x, sigma, flags = _kernel(
                stack, scale, k, code.bits, self.steps, a, b, sums, region_span(self.steps),
                float(self.pitch), size,
                0.25 + UNWRAP_TOLERANCE, self._sigma_scale, pattern_floor(self, size),
                self.max_misfit, self.max_sigma, noise.a, noise.b,
                np.float32(self.min_contrast),
            )  # fmt: skip
            k += 2 * code.bits + self.steps
            mask &= flags != 0
            out[axis] = (x, sigma)
        (u, su), (v, sv) = out["col"], out["row"]
        return assemble(mask, u, v, su, sv, white, black)

    def emitted(self, size: int) -> np.ndarray:
        """``steps×size`` light each triangular pattern's pixels emit along an axis of
        ``size`` pixels (normalised: white 1, black 0), through the response the patterns were
        pre-compensated for: the ideal triangles up to 8-bit quantisation."""
        s = (np.arange(size) + 0.5) / self.pitch
        levels = np.stack(
            [
                precompensate(triangle(s - i / self.steps), self.gamma, self.response)
                for i in range(self.steps)
            ]
        )
        if self.response is not None:
            return np.asarray(self.response)[levels]
        return (levels / 255.0) ** self.gamma

    def _ratio(
        self, y: np.ndarray, half: np.ndarray, mean_of_ties: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Position within the pitch, s = r / 2N in [0, 1), and the RMS model misfit; two
        regions that fit equally well give their :func:`tie_position` (``mean_of_ties``, as
        the compiled kernel does) or the first of them."""
        n = self.steps
        if n == 2:
            t = np.clip(0.5 * (y[0] - y[1] + 1.0), 0.0, 1.0)
            s = np.where((half & 1) == 0, 0.5 * t, 1.0 - 0.5 * t)
            misfit = np.abs(y[0] + y[1] - 1.0) / 2
            return s, misfit
        a, b = region_models(n)
        norm, sum_aa, sum_ab = region_sums(a, b)
        n_reg = 2 * n
        # Σ(y − a − b·p)² = Σ(y − a)² − 2p·Σb(y − a) + p²·Σb², from two dot products per
        # region (the compiled kernel's arithmetic, in its order).
        y64 = [y[i].astype(np.float64) for i in range(n)]
        sq = sum(v * v for v in y64)
        best_s = np.zeros(y.shape[1:], np.float64)
        best_r = np.full(y.shape[1:], np.inf)
        for rho in range(n_reg):
            lo, hi = rho / n_reg, (rho + 1) / n_reg
            dot_a = sum(a[rho, i] * y64[i] for i in range(n))
            num = sum(b[rho, i] * y64[i] for i in range(n)) - sum_ab[rho]
            s = np.clip(num / norm[rho], lo, hi)
            resid = sq - 2.0 * dot_a + sum_aa[rho] - 2.0 * s * num + s * s * norm[rho]
            resid = np.maximum(resid, 0.0)  # an exact fit can round below zero
            better = resid < best_r - (TIE if mean_of_ties else 0.0)
            tie = ~better & (resid <= best_r + TIE) if mean_of_ties else np.zeros_like(better)
            best_s = np.where(better, s, np.where(tie, tie_position(best_s, s), best_s))
            best_r = np.where(better, resid, best_r)
        return np.mod(best_s, 1.0), np.sqrt(best_r / n)


@lru_cache(maxsize=16)
def pattern_floor(codec: Triangular, size: int) -> float:
    """RMS error (projector px) of the decode of noise-free light from ``codec``'s patterns
    along an axis of ``size`` pixels: the error that noise does not explain.

    The projector's pixels blend into their neighbours (a lens blurs them: modelled as
    linear interpolation between pixel centres), which rounds every corner of the triangle
    waves, and the pattern levels are quantised to 8 bits; the intensity ratio assumes sharp,
    exact triangles. Decoding that light at 8 positions per pixel measures the effect: about
    0.04 px for N = 3 and 6, 0.07 px for N = 4 and 0.10 px for N = 2 at a 16 px pitch, which
    the decoder adds to its noise σ in quadrature.
    """
    emitted = codec.emitted(size)
    x = np.linspace(0.0, size - 1.0, 8 * (size - 1) + 1)
    y = np.stack([np.interp(x, np.arange(size), e) for e in emitted])[:, None, :]
    true = (x + 0.5) / codec.pitch
    half = np.floor(2 * true).astype(np.int64)[None, :]
    # Noise-free light ties exactly at every symmetric point, where the decoder would take
    # the boundary between the regions; in a capture noise breaks those ties, and the pixel
    # gets one region's fit: the floor is measured that way.
    s, _ = codec._ratio(y, half, mean_of_ties=False)
    err = (np.mod(s[0] - true + 0.5, 1.0) - 0.5) * codec.pitch
    return float(np.sqrt(np.mean(err**2)))
