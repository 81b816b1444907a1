"""What the periodic codecs (phase shift, triangular) share: a white and a black frame, then
per encoded axis a list of 1-D pattern rows (columns first, then rows); and the contrast check
every codec with white/black frames applies."""

from __future__ import annotations

import numpy as np

from .frames import FrameError


class AxisPatterns:
    """Frame layout from ``_axis_rows(size) -> (names, rows)``; needs ``width``, ``height``
    and ``axes`` (``both``, ``columns`` or ``rows``) on the subclass."""

    width: int
    height: int
    axes: str

    def _axis_rows(self, size: int) -> tuple[list[str], list[np.ndarray]]:
        raise NotImplementedError

    def _axes(self) -> list[tuple[str, int]]:
        out = []
        if self.axes in ("both", "columns"):
            out.append(("col", self.width))
        if self.axes in ("both", "rows"):
            out.append(("row", self.height))
        return out

    @property
    def frame_count(self) -> int:
        return len(self.pattern_names())

    def pattern_names(self) -> list[str]:
        names = ["white", "black"]
        for axis, size in self._axes():
            names += [f"{axis}_{n}" for n in self._axis_rows(size)[0]]
        return names

    def patterns(self) -> list[np.ndarray]:
        """Projector images (uint8 ``height×width``) in frame order."""
        H, W = self.height, self.width
        out = [np.full((H, W), 255, np.uint8), np.zeros((H, W), np.uint8)]
        for axis, size in self._axes():
            for row in self._axis_rows(size)[1]:
                img = np.broadcast_to(row[None, :] if axis == "col" else row[:, None], (H, W))
                out.append(np.ascontiguousarray(img))
        return out


def lit_pixels(
    white: np.ndarray, black: np.ndarray, min_contrast: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose white − black contrast reaches ``min_contrast`` (fraction of full scale),
    and ``1 / contrast`` there (0 elsewhere).

    Raises:
        FrameError: when no pixel does (a black capture, or the projector not seen).
    """
    contrast = white - black
    lit = _checked_lit(contrast, min_contrast)
    inv = np.where(lit, 1.0 / np.where(lit, contrast, 1.0), 0.0).astype(np.float32)
    return lit, inv


def lit_mask(white: np.ndarray, black: np.ndarray, min_contrast: float) -> np.ndarray:
    """The lit pixels of :func:`lit_pixels` alone (same error when there are none)."""
    return _checked_lit(white - black, min_contrast)


class NoLitPixelError(FrameError):
    """No pixel of the frames has projector contrast (a black capture, or the projector not
    seen). A decoder reading a capture in bands (:mod:`slscan.decode.bands`) takes it as a
    band the projector does not reach."""


def _checked_lit(contrast: np.ndarray, min_contrast: float) -> np.ndarray:
    lit = contrast >= min_contrast
    if not np.any(lit):
        raise NoLitPixelError(
            f"no pixel has white-black contrast above {min_contrast:.0%} of full scale "
            f"(largest is {float(contrast.max()):.1%}): the capture is black or the "
            "projector was not seen; check exposure, projector and frame order"
        )
    return lit
