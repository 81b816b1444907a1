"""Sinusoidal N-step phase shifting with temporal unwrapping.

Pattern k of N along an axis: ``I_k(x) = 1/2 + 1/2 cos(2π (x + 0.5)/P − 2π k/N)`` for projector
pixel x and period P (pixels), optionally pre-compensated for a projector gamma. The camera
sees ``A + B cos(φ − δ_k)``; the wrapped phase is ``φ = atan2(Σ I_k sin δ_k, Σ I_k cos δ_k)``
and the modulation ``B = (2/N) |Σ I_k e^{iδ_k}|``.

Absolute phase, by temporal unwrapping:

* ``gray``: a Gray code of half periods with inverse patterns and the complementary rule of
  :mod:`slscan.decode.temporal`, so period edges do not jump.
* ``heterodyne``: three periods P1 < P2 < P3 (multi-frequency heterodyne). The beat of P1 and P2
  spans the whole axis (absolute), the beat of P1 and P3 is intermediate; each level unwraps
  the next with a ratio of about √(axis / P1).

Harmonics from a non-linear projector response alias into the phase only at orders N ± 1, so
N ≥ 6 makes a gamma-2.2 projector's error negligible without calibration; with fewer steps pass
the projector's ``gamma`` to pre-compensate the patterns (see the benchmarks for the effect).

Frame order: ``white``, ``black``, then per axis (columns, then rows): for ``gray`` the Gray
bits (pattern, inverse; most significant first) followed by the N phase frames; for
``heterodyne`` the N frames of P1, then P2, then P3.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..acquisition.frame_file import release
from ..compiled import kernels, use_compiled
from ..errors import SlscanError
from .correspondence import Correspondence, assemble
from .frames import FrameError, frame_stack, to_float_stack, white_and_black
from .layout import AxisPatterns, NoLitPixelError
from .noise import NoiseModel, fit_noise_model, noise_from_frames, noise_from_pairs
from .parameters import PHASE, default
from .response import precompensate, response_lut
from .temporal import UNWRAP_TOLERANCE, PeriodCode

# the compiled kernel for Gray unwrapping (the same results, faster); NumPy where None
_kernels = kernels("decode.phase_kernel")
_kernel = None if _kernels is None else _kernels.gray_unwrapped_axis


UNWRAPPINGS = ("gray", "heterodyne")
AXES = ("both", "columns", "rows")
TWO_PI = 2 * np.pi
HETERODYNE_ROWS = 64  # rows of the frames a heterodyne decode converts and fits at once


def sinusoid_patterns(
    size: int,
    period: float,
    steps: int,
    gamma: float = 1.0,
    response: Sequence[float] | None = None,
) -> list[np.ndarray]:
    """The N phase-shifted rows (uint8, length ``size``) for one period, pre-compensated for
    the projector's ``gamma`` or measured ``response``."""
    x = np.arange(size, dtype=np.float64)
    rows = []
    for k in range(steps):
        value = 0.5 + 0.5 * np.cos(TWO_PI * (x + 0.5) / period - TWO_PI * k / steps)
        rows.append(precompensate(value, gamma, response))
    return rows


@dataclass
class WrappedPhase:
    """Per-pixel fit of ``A + B cos(φ − δ_k)`` to N frames (all ``H×W`` float32)."""

    phase: np.ndarray  # in [0, 2π)
    offset: np.ndarray  # A
    modulation: np.ndarray  # B
    sin2_weighted: np.ndarray  # Σ_k I_k sin²(φ − δ_k)
    saturated: np.ndarray  # any frame at full scale


def wrapped_phase(frames: np.ndarray) -> WrappedPhase:
    """Least-squares phase of ``N × H × W`` frames with shifts ``2πk/N`` (N ≥ 3)."""
    n = frames.shape[0]
    delta = TWO_PI * np.arange(n) / n
    basis = np.stack(
        [np.sin(delta), np.cos(delta), np.sin(2 * delta), np.cos(2 * delta), np.full(n, 1.0 / n)]
    ).astype(np.float32)
    s, c, s2, c2, offset = np.tensordot(basis, frames, axes=1)
    phase = np.mod(np.arctan2(s, c), TWO_PI).astype(np.float32)
    mod = ((2.0 / n) * np.hypot(s, c)).astype(np.float32)
    # Σ_k I_k sin²(φ − δ_k) = (N·A − Σ_k I_k cos(2φ − 2δ_k)) / 2, for the noise prediction.
    weighted = 0.5 * (n * offset - (np.cos(2 * phase) * c2 + np.sin(2 * phase) * s2))
    saturated = frames.max(axis=0) >= 0.999
    return WrappedPhase(phase, offset, mod, weighted.astype(np.float32), saturated)


def heterodyne_periods(p1: float, axis_size: int) -> tuple[float, float, float]:
    """Periods (P1, P2, P3) whose beats are ``axis_size`` (absolute) and ``√(axis_size·P1)``."""
    beat_a = float(axis_size)
    beat_b = float(np.sqrt(axis_size * p1))
    return p1, p1 * beat_a / (beat_a - p1), p1 * beat_b / (beat_b - p1)


@dataclass(frozen=True)
class PhaseShift(AxisPatterns):
    """N-step phase-shift codec with Gray-code or heterodyne unwrapping.

    Attributes:
        width, height: projector resolution.
        steps: phase steps N ≥ 3.
        period: fringe period in projector pixels (P1 for heterodyne).
        unwrapping: ``gray`` or ``heterodyne``.
        axes: ``both``, ``columns`` or ``rows``.
        gamma: projector gamma the patterns are pre-compensated for (1.0: none).
        response: a measured projector response (256 normalised values per input level, as
            ``slscan calibrate-response`` stores in the rig) to pre-compensate the patterns
            with instead of ``gamma``.
        min_modulation: minimum fringe amplitude B as a fraction of full scale.
        max_sigma: pixels whose predicted σ of u or v exceeds this (projector px) are
            invalid: at 0.25 px a 1 px error is a 4σ event.
    """

    width: int
    height: int
    steps: int = default("phase", "steps")
    period: float = default("phase", "period")
    unwrapping: str = default("phase", "unwrapping")
    axes: str = default("phase", "axes")
    gamma: float = default("phase", "gamma")
    min_modulation: float = default("phase", "min_modulation")
    max_sigma: float = default("phase", "max_sigma")
    response: tuple[float, ...] | None = None

    name = "phase"
    parameters = PHASE

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise SlscanError(
                f"projector size must be at least 2x2, got {self.width}x{self.height}"
            )
        if self.steps < 3:
            raise SlscanError(f"phase shifting needs at least 3 steps, got {self.steps}")
        if self.unwrapping not in UNWRAPPINGS:
            raise SlscanError(f"unwrapping must be one of {UNWRAPPINGS}, got {self.unwrapping!r}")
        if self.axes not in AXES:
            raise SlscanError(f"axes must be one of {AXES}, got {self.axes!r}")
        if not 2 <= self.period <= min(self.width, self.height) / 2:
            raise SlscanError(f"period must lie in [2, {min(self.width, self.height) / 2}] px")
        if self.gamma <= 0 or not 0 < self.min_modulation < 0.5:
            raise SlscanError("gamma must be > 0 and min_modulation in (0, 0.5)")
        object.__setattr__(self, "response", response_lut(self.response))

    def params(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "steps": self.steps,
            "period": self.period,
            "unwrapping": self.unwrapping,
            "axes": self.axes,
            "gamma": self.gamma,
            "min_modulation": self.min_modulation,
            "max_sigma": self.max_sigma,
            "response": None if self.response is None else list(self.response),
        }

    def _periods(self, size: int) -> tuple[float, ...]:
        if self.unwrapping == "gray":
            return (self.period,)
        return heterodyne_periods(self.period, max(self.width, self.height))

    def _axis_rows(self, size: int) -> tuple[list[str], list[np.ndarray]]:
        names, rows = [], []
        if self.unwrapping == "gray":
            code = PeriodCode(size, self.period)
            for i, stripe in enumerate(code.stripes()):
                b = code.bits - 1 - i
                names += [f"gray{b:02d}", f"gray{b:02d}_inv"]
                rows += [stripe, 255 - stripe]
        for j, p in enumerate(self._periods(size)):
            for k, row in enumerate(
                sinusoid_patterns(size, p, self.steps, self.gamma, self.response)
            ):
                names.append(f"phase{j}_step{k}")
                rows.append(row)
        return names, rows

    # ------------------------------------------------------------------ decoder
    band_halo = 0  # each pixel decodes from its own samples (see slscan.decode.bands)

    def noise_model(self, frames: Sequence[np.ndarray] | np.ndarray) -> tuple[NoiseModel, ...]:
        """The camera noise :meth:`decode` estimates from a capture, one model per encoded
        axis: with Gray unwrapping from that axis's Gray pairs, reading only those frames;
        with heterodyne unwrapping from the whole image's offsets of its first two
        frequencies (their fits, :data:`HETERODYNE_ROWS` rows at a time). To pass to
        :meth:`decode` of bands of the capture."""
        models, k = [], 2
        if self.unwrapping == "heterodyne":
            stack, scale = frame_stack(frames, self.frame_count)
            for _, size in self._axes():
                offsets = self._heterodyne_offsets(frames, stack, scale, k)
                models.append(self._offset_noise(*offsets))
                k += self.steps * len(self._periods(size))
            return tuple(models)
        for _, size in self._axes():
            bits = PeriodCode(size, self.period).bits
            models.append(noise_from_frames(frames, k, k + 2 * bits))
            k += 2 * bits + self.steps * len(self._periods(size))
        return tuple(models)

    def decode(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        noise: tuple[NoiseModel, ...] | None = None,
    ) -> Correspondence:
        """Decode to sub-pixel ``u``/``v``; ``sigma_u``/``sigma_v`` are the predicted standard
        deviations ``(P/2π)·√(2/N)·σ_I/B`` with σ_I from the capture's own noise
        (see :meth:`_noise`); ``noise`` (Gray unwrapping; default: estimated from
        ``frames``) is that noise per encoded axis, given where ``frames`` are a band of a
        larger capture (:meth:`noise_model` of the whole).

        Raises:
            FrameError: wrong frame count or sizes, or no pixel with fringe modulation.
        """
        if self.unwrapping == "gray" and use_compiled(_kernel):
            return self._decode_compiled(frames, noise)
        if self.unwrapping == "heterodyne":
            return self._decode_heterodyne(frames, noise)
        stack = to_float_stack(frames, self.frame_count)
        white, black = stack[0], stack[1]
        out = _Axes(white, black)
        k = 2
        for i, (axis, size) in enumerate(self._axes()):  # (Gray unwrapping: see above)
            code = PeriodCode(size, self.period)
            first = k  # this axis's Gray pairs
            gray_pairs = stack[k : k + 2 * code.bits]
            k += 2 * code.bits
            fit = wrapped_phase(stack[k : k + self.steps])
            k += self.steps
            ok = (fit.modulation >= self.min_modulation) & ~fit.saturated
            out.any_modulated |= bool(np.any(ok))
            half = code.decode(gray_pairs[0::2] - gray_pairs[1::2])
            x, consistent = code.unwrap(fit.phase / TWO_PI, half)
            ok &= consistent & (x > -0.5) & (x < size - 0.5)
            # Each axis's own pairs: under interreflections they disagree with white and
            # black, and the larger noise they imply rejects the pixels they corrupt (one
            # model for both axes decoded half the V-groove with 1.3 % gross errors); their
            # redundancy is one no pattern distortion (gamma) disturbs.
            axis_noise = (noise[i] if noise else None) or noise_from_frames(
                frames, first, first + 2 * code.bits
            )
            sigma = self._phase_sigma(fit.sin2_weighted, fit.modulation, axis_noise)
            sigma *= self.period / TWO_PI
            out.add(axis, x, sigma, ok & (sigma <= self.max_sigma))
        return out.correspondence(self._unmodulated)

    def _decode_compiled(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        noise: tuple[NoiseModel, ...] | None,
    ) -> Correspondence:
        """:meth:`decode` with Gray unwrapping by the compiled kernel, one pass per axis over
        the frames in their own type (the NumPy path above is its reference)."""
        stack, scale = frame_stack(frames, self.frame_count)
        white, black = white_and_black(stack, scale)
        out = _Axes(white, black)
        k = 2
        for i, (axis, size) in enumerate(self._axes()):
            code = PeriodCode(size, self.period)
            pairs = stack[k : k + 2 * code.bits]
            axis_noise = noise[i] if noise else noise_from_pairs(pairs, white, black, scale)
            x, sigma, flags = _kernel(
                stack, scale, k, code.bits, self.steps, float(self.period), size,
                0.25 + UNWRAP_TOLERANCE, np.float32(self.min_modulation),
                float(self.max_sigma), axis_noise.a, axis_noise.b,
            )  # fmt: skip
            k += 2 * code.bits + self.steps
            out.any_modulated |= bool(np.any(flags & _kernels.MODULATED))
            out.add(axis, x, sigma, (flags & _kernels.VALID) != 0)
        return out.correspondence(self._unmodulated)

    def _unmodulated(self) -> FrameError:
        return NoLitPixelError(
            f"no pixel has fringe modulation above {self.min_modulation:.0%} of full scale "
            "(or all are saturated): the capture is black, saturated, or not of this codec"
        )

    def _unwrap_heterodyne(
        self, fits: list[WrappedPhase], size: int
    ) -> tuple[np.ndarray, np.ndarray]:
        p1, p2, p3 = self._periods(size)
        phi1, phi2, phi3 = (f.phase.astype(np.float64) for f in fits)
        beat_a = p1 * p2 / (p2 - p1)  # covers the axis: its phase is absolute
        beat_b = p1 * p3 / (p3 - p1)
        phi_a = np.mod(phi1 - phi2, TWO_PI)
        phi_b = np.mod(phi1 - phi3, TWO_PI)
        k_b = np.rint((phi_a * beat_a / beat_b - phi_b) / TWO_PI)
        abs_b = phi_b + TWO_PI * k_b
        k_1 = np.rint((abs_b * beat_b / p1 - phi1) / TWO_PI)
        abs_1 = phi1 + TWO_PI * k_1
        x = abs_1 * p1 / TWO_PI - 0.5
        # Consistency: each level's prediction within a quarter period of the next.
        err_b = np.abs(phi_a * beat_a / beat_b - abs_b)
        err_1 = np.abs(abs_b * beat_b / p1 - abs_1)
        return x, (err_b < np.pi / 2) & (err_1 < np.pi / 2)

    def _decode_heterodyne(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        noise: tuple[NoiseModel, ...] | None = None,
    ) -> Correspondence:
        """:meth:`decode` with heterodyne unwrapping, :data:`HETERODYNE_ROWS` rows of the
        frames at a time (converted to float32 there only: the whole capture's float copy
        and fits were 9× its frames at 1.3 MP); ``noise`` (default: :meth:`_offset_noise` of
        the whole image's offsets of the first two frequencies, from the same fits) then
        gives σ. The same arrays as decoding the whole stack at once (the fits are per
        pixel)."""
        stack, scale = frame_stack(frames, self.frame_count)
        white, black = white_and_black(stack, scale)
        shape = white.shape
        out = _Axes(white, black)
        k = 2
        for i, (axis, size) in enumerate(self._axes()):
            periods = self._periods(size)
            x = np.empty(shape, np.float32)
            ok = np.empty(shape, bool)
            # Per pixel of the first frequency's fit, what σ (and the noise model) need.
            sin2, modulation = np.empty(shape, np.float32), np.empty(shape, np.float32)
            offsets = None if noise else (np.empty(shape, np.float32), np.empty(shape, np.float32))
            for start in range(0, shape[0], HETERODYNE_ROWS):
                rows = slice(start, start + HETERODYNE_ROWS)
                fits = self._heterodyne_fits(stack, scale, k, rows, len(periods))
                lit = np.ones(fits[0].phase.shape, bool)
                for fit in fits:
                    lit &= (fit.modulation >= self.min_modulation) & ~fit.saturated
                out.any_modulated |= bool(np.any(lit))
                band_x, consistent = self._unwrap_heterodyne(fits, size)
                ok[rows] = lit & consistent & (band_x > -0.5) & (band_x < size - 0.5)
                x[rows] = band_x
                sin2[rows], modulation[rows] = fits[0].sin2_weighted, fits[0].modulation
                if offsets is not None:
                    offsets[0][rows], offsets[1][rows] = fits[0].offset, fits[1].offset
            k += self.steps * len(periods)
            axis_noise = noise[i] if noise else self._offset_noise(*offsets)
            offsets = None
            sigma = self._phase_sigma(sin2, modulation, axis_noise) * (periods[0] / TWO_PI)
            out.add(axis, x, sigma, ok & (sigma <= self.max_sigma))
        return out.correspondence(self._unmodulated)

    def _heterodyne_fits(
        self, stack: np.ndarray, scale: np.float32, first: int, rows: slice, n_periods: int
    ) -> list[WrappedPhase]:
        """The phase fits of ``rows`` of an axis's ``n_periods`` frequencies, whose frames
        start at ``first`` of ``stack`` (scaled by ``scale`` to [0, 1], in float32)."""
        return [
            wrapped_phase(np.multiply(stack[k : k + self.steps, rows], scale, dtype=np.float32))
            for k in range(first, first + self.steps * n_periods, self.steps)
        ]

    def _heterodyne_offsets(
        self, frames: np.ndarray, stack: np.ndarray, scale: np.float32, first: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The whole image's offsets A1 and A2 (H×W float32) of the first two frequencies of
        the axis whose frames start at ``first``, by :data:`HETERODYNE_ROWS` rows (the pages
        of a frame file read are released after each: ``frames`` may be one)."""
        shape = stack.shape[1:3]
        offsets = np.empty(shape, np.float32), np.empty(shape, np.float32)
        for start in range(0, shape[0], HETERODYNE_ROWS):
            rows = slice(start, start + HETERODYNE_ROWS)
            fits = self._heterodyne_fits(stack, scale, first, rows, 2)
            offsets[0][rows], offsets[1][rows] = fits[0].offset, fits[1].offset
            release(frames)
        return offsets

    def _offset_noise(self, first: np.ndarray, second: np.ndarray) -> NoiseModel:
        """Camera noise from redundancy that no pattern distortion (gamma) disturbs: the
        offsets of two frequencies, ``A1 − A2`` of variance 2σ²/N."""
        d = first - second
        return fit_noise_model(first, d**2, dof=1, scale=2.0 / self.steps)

    def _phase_sigma(
        self, sin2_weighted: np.ndarray, modulation: np.ndarray, noise: NoiseModel
    ) -> np.ndarray:
        """Predicted σ of the wrapped phase (rad) from a fit's ``Σ I_k sin²(φ − δ_k)`` and
        modulation B: the phase estimate is ``φ + (2/(N B)) Σ n_k sin(φ − δ_k)``, so
        ``σ² = 4/(N² B²) Σ σ²(I_k) sin²(φ − δ_k)`` (exact for any pattern distortion, unlike
        the textbook √(2/N)·σ_I/B); with ``σ²(I) = a + b·I`` the sum is
        ``a·N/2 + b·Σ I_k sin²(φ − δ_k)``."""
        n = self.steps
        acc = noise.a * n / 2 + noise.b * np.maximum(sin2_weighted, 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.sqrt(acc) * (2.0 / n) / modulation


class _Axes:
    """What a phase-shift decode gathers axis by axis (columns, then rows): coordinates and
    σ (float32), the pixels valid on every axis, and whether any pixel had modulation."""

    def __init__(self, white: np.ndarray, black: np.ndarray) -> None:
        self.white, self.black = white, black
        self.mask = np.ones(white.shape, bool)
        self.values: dict[str, tuple[np.ndarray, np.ndarray] | None] = {"col": None, "row": None}
        self.any_modulated = False

    def add(self, axis: str, x: np.ndarray, sigma: np.ndarray, valid: np.ndarray) -> None:
        """Axis ``col`` or ``row``: its coordinate and σ (H×W), and its valid pixels."""
        self.mask &= valid
        self.values[axis] = (x.astype(np.float32, copy=False), sigma.astype(np.float32, copy=False))

    def correspondence(self, unmodulated: Callable[[], FrameError]) -> Correspondence:
        """The decode's result, or ``unmodulated()`` raised where no pixel had modulation."""
        if not self.any_modulated:
            raise unmodulated()
        (u, su), (v, sv) = (self.values[a] or (None, None) for a in ("col", "row"))
        return assemble(self.mask, u, v, su, sv, self.white, self.black)
