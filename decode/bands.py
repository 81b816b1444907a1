"""Decoding a capture in bands of rows: bounded memory for captures of any size.

A codec that can decode a band of rows exactly as it decodes them within the whole capture
says how many rows of context a band needs (``band_halo``) and estimates the camera noise
from the whole capture once (``noise_model``); :func:`decode_in_bands` then reads the frames
one band at a time (from a frame file on disk, :mod:`slscan.acquisition.frame_file`, or from
memory), decodes each band with its halo, and keeps the band's own rows. The result equals
the whole capture's decode array for array (the tests hold it so); memory holds one band of
frames, its decode, and the full-size outputs. Gray codes, phase shift with Gray unwrapping
and triangular phase shift do so; heterodyne phase shift and De Bruijn decode a capture
whole.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..acquisition.frame_file import release, rows
from .correspondence import Correspondence
from .frames import _check_frames, frame_stack, white_and_black
from .layout import NoLitPixelError

BAND_BYTES = 64 << 20  # frames of one band (with its halo), bytes
FIELDS = tuple(f.name for f in dataclasses.fields(Correspondence))
# A band the projector does not reach: its pixels as an undecoded pixel has them.
EMPTY = {
    "u": np.nan,
    "v": np.nan,
    "mask": False,
    "confidence": 0.0,
    "sigma_u": np.nan,
    "sigma_v": np.nan,
}


@runtime_checkable
class BandDecoder(Protocol):
    """A codec that decodes bands of rows as part of a whole capture: ``band_halo`` rows of
    context either side (None: it cannot), ``noise_model`` of the whole capture passed to
    each band's ``decode`` as ``noise``."""

    @property
    def frame_count(self) -> int: ...

    @property
    def band_halo(self) -> int | None: ...

    def noise_model(self, frames: np.ndarray) -> Any: ...

    def decode(self, frames: np.ndarray, noise: Any = None) -> Correspondence: ...


def decodes_in_bands(codec: object, frames: np.ndarray) -> bool:
    """Whether ``codec`` decodes ``frames`` (``N×H×W``; grey) in bands."""
    return isinstance(codec, BandDecoder) and codec.band_halo is not None and np.ndim(frames) == 3


def band_rows(frames: np.ndarray, halo: int, budget: int = BAND_BYTES) -> int:
    """Rows per band: the band's frames within ``budget`` bytes, and at least four halos (the
    halo's rows are decoded twice)."""
    n, height, width = frames.shape
    per_row = n * width * frames.dtype.itemsize
    return int(min(height, max(budget // per_row - 2 * halo, 4 * halo, 1)))


def decode_in_bands(
    codec: BandDecoder,
    frames: np.ndarray,
    band: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Correspondence:
    """``codec.decode`` of ``frames`` (``N×H×W``) in bands of ``band`` rows (default:
    :func:`band_rows`), each read with ``codec.band_halo`` rows either side; ``progress``
    gets (rows done, rows) after each band.

    Raises:
        FrameError: as ``codec.decode`` (the same errors: a band the projector does not reach
            counts only where no band is reached; then the error of the band with the most
            contrast, which names the whole capture's largest).
    """
    _check_frames(frames, codec.frame_count)  # the count first: the noise reads a few frames
    n, height, width = frames.shape
    halo = codec.band_halo
    band = band or band_rows(frames, halo)
    noise = codec.noise_model(frames)
    release(frames)
    buffer = np.empty(n * min(height, band + 2 * halo) * width, frames.dtype)
    out: dict[str, np.ndarray | None] = {}
    unlit: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    nothing: tuple[float, NoLitPixelError] | None = None  # the brightest unlit band's error
    for start in range(0, height, band):
        stop = min(height, start + band)
        lo, hi = max(0, start - halo), min(height, stop + halo)
        stack = rows(frames, lo, hi, buffer)
        keep = slice(start - lo, stop - lo)
        try:
            corr = codec.decode(stack, noise=noise)
        except NoLitPixelError as exc:  # no pixel of this band lit: it decodes to nothing
            white, black = white_and_black(*frame_stack(stack, n))
            unlit.append((start, stop, white[keep], black[keep]))
            contrast = float(np.max(white - black))
            if nothing is None or contrast > nothing[0]:
                nothing = contrast, exc
            corr = None
        if corr is not None:
            if not out:
                out = {f: _full_like(getattr(corr, f), height) for f in FIELDS}
            for f, full in out.items():
                if full is not None:
                    full[start:stop] = getattr(corr, f)[keep]
        if progress is not None:
            progress(stop, height)
    if not out and nothing is not None:  # no band lit: the whole decode's error
        raise nothing[1]
    for start, stop, white, black in unlit:
        for f, full in out.items():
            if full is not None:
                full[start:stop] = {"white": white, "black": black}.get(f, EMPTY.get(f))
    return Correspondence(**out)


def _full_like(band: Any, height: int) -> np.ndarray | None:
    """A full-height array for a band's field (None for a field the codec leaves None)."""
    if band is None:
        return None
    return np.empty((height, *band.shape[1:]), band.dtype)
