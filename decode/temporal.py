"""Temporal unwrapping of periodic codes (phase shift, triangular) with a Gray code.

The Gray code counts *half* periods: ``h(x) = floor(2 (x + 0.5) / P)`` for projector pixel x and
period P. Its top bits give the period index ``K1 = h >> 1``; ``k2 = (h + 1) >> 1`` is a second
index whose edges fall in the middle of the periods. Near a period edge (wrapped fraction below
1/4 or above 3/4), where ``K1`` is unreliable because stripe edges and phase wraps never line
up exactly in a camera image, ``k2`` is used instead, and ``K1`` in the middle: the
complementary-Gray-code rule, so period edges do not jump by a whole period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gray import gray_decode, gray_encode, n_bits

UNWRAP_TOLERANCE = 0.125  # periods: see PeriodCode.unwrap


@dataclass(frozen=True)
class PeriodCode:
    """Gray code of the half-period index along one projector axis of ``size`` pixels."""

    size: int
    period: float

    @property
    def bits(self) -> int:
        return n_bits(int(np.ceil(2 * self.size / self.period)))

    def stripes(self) -> list[np.ndarray]:
        """One uint8 row (length ``size``) per bit, most significant first (0 or 255)."""
        x = np.arange(self.size)
        code = gray_encode(np.floor(2 * (x + 0.5) / self.period).astype(np.int64))
        return [(((code >> b) & 1) * 255).astype(np.uint8) for b in range(self.bits - 1, -1, -1)]

    def decode(self, diffs: np.ndarray) -> np.ndarray:
        """Half-period index from ``bits × H × W`` pattern − inverse differences (MSB first)."""
        code = np.zeros(diffs.shape[1:], dtype=np.int64)
        for i, d in enumerate(diffs):
            code |= (d > 0).astype(np.int64) << (self.bits - 1 - i)
        return gray_decode(code, self.bits)

    def unwrap(
        self, frac: np.ndarray, half_index: np.ndarray, tolerance: float = UNWRAP_TOLERANCE
    ) -> tuple[np.ndarray, np.ndarray]:
        """Absolute coordinate from the wrapped fraction of a period and the half-period index.

        Args:
            frac: wrapped position in [0, 1) within the period, ``(x + 0.5) / P mod 1``.
            half_index: decoded ``h``.
            tolerance: allowed disagreement (in periods) between the unwrapped position and the
                half-period stripe before the pixel is rejected as inconsistent.

        Returns:
            ``x`` in projector pixels and a consistency mask.
        """
        k1 = half_index >> 1
        k2 = (half_index + 1) >> 1
        k = np.where(frac < 0.25, k2, np.where(frac >= 0.75, k2 - 1, k1))
        pos = (k + frac) * self.period  # = x + 0.5
        centre = (half_index + 0.5) * self.period / 2
        consistent = np.abs(pos - centre) <= (0.25 + tolerance) * self.period
        return pos - 0.5, consistent
