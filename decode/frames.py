"""Checking and normalising captured frames before any codec looks at them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import SlscanError


class FrameError(SlscanError):
    """The frames of a capture cannot be decoded (wrong count, sizes, type, no signal)."""


def full_scale(dtype: np.dtype) -> float:
    """The value of full white for an image dtype (float images are taken to be in [0, 1])."""
    if dtype == np.uint8:
        return 255.0
    if dtype == np.uint16:
        return 65535.0
    if np.issubdtype(dtype, np.floating):
        return 1.0
    raise FrameError(f"unsupported image type {dtype}; use uint8, uint16 or float32")


def to_float_stack(frames: Sequence[np.ndarray] | np.ndarray, expected: int) -> np.ndarray:
    """Validate ``expected`` frames and return them as a float32 ``N×H×W`` stack in [0, 1].

    Colour frames (``H×W×3``) are converted to grey by their channel mean.

    Raises:
        FrameError: wrong number of frames, mixed sizes or types, or an unsupported type.
    """
    n, shape, dtype = _check_frames(frames, expected)
    return _checked_float_stack(frames, n, shape, dtype)


def _check_frames(frames: Sequence[np.ndarray] | np.ndarray, expected: int) -> tuple:
    """Count, sizes and types of a capture's frames; returns (n, (H, W), dtype).

    Raises:
        FrameError: wrong number of frames, mixed sizes or types, or an unsupported type.
    """
    n = len(frames)
    if n != expected:
        raise FrameError(f"expected {expected} frames for this codec, got {n}")
    if n == 0:
        raise FrameError("no frames")
    if isinstance(frames, np.ndarray):  # a stack: one shape and type for all
        first = frames[0]
        if first.ndim not in (2, 3) or (first.ndim == 3 and first.shape[2] not in (1, 3)):
            raise FrameError(f"frame 0 has shape {first.shape}; expected H×W or H×W×3")
        full_scale(frames.dtype)
        return n, first.shape[:2], frames.dtype
    first = np.asarray(frames[0])
    shape, dtype = first.shape[:2], first.dtype
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.ndim not in (2, 3) or (f.ndim == 3 and f.shape[2] not in (1, 3)):
            raise FrameError(f"frame {i} has shape {f.shape}; expected H×W or H×W×3")
        if f.shape[:2] != shape:
            raise FrameError(
                f"frame {i} is {f.shape[1]}x{f.shape[0]} but frame 0 is {shape[1]}x{shape[0]}; "
                "all frames of a capture must have the same size"
            )
        if f.dtype != dtype:
            raise FrameError(f"frame {i} is {f.dtype} but frame 0 is {dtype}")
    full_scale(dtype)
    return n, shape, dtype


def frame_stack(
    frames: Sequence[np.ndarray] | np.ndarray, expected: int
) -> tuple[np.ndarray, np.float32]:
    """Validate ``expected`` frames and return them as one C-contiguous ``N×H×W`` stack in
    their own type (uint8 and uint16 are not widened: compiled decoders read them directly),
    with the factor that maps its values to [0, 1]. A stack passed in is used as it is; colour
    frames become their float32 channel mean (factor 1).

    Raises:
        FrameError: as :func:`to_float_stack`.
    """
    n, shape, dtype = _check_frames(frames, expected)
    colour = np.asarray(frames[0]).ndim == 3
    if colour or (np.issubdtype(dtype, np.floating) and dtype != np.float32):
        return _checked_float_stack(frames, n, shape, dtype), np.float32(1.0)
    scale = np.float32(1.0 / full_scale(dtype))
    if isinstance(frames, np.ndarray):
        return np.ascontiguousarray(frames), scale
    shared = _rows_of_one_array(frames)
    if shared is not None:  # e.g. VirtualRig.capture's frames: read in place
        return shared, scale
    out = np.empty((n, *shape), dtype=dtype)
    for i, f in enumerate(frames):
        out[i] = f
    return out, scale


def _rows_of_one_array(frames: Sequence[np.ndarray]) -> np.ndarray | None:
    """``frames`` as one ``N×H×W`` array without a copy where they lie back to back, in
    order, in the memory of one array (the rows of a stack: ``list(stack)``, as
    :meth:`slscan.simulate.VirtualRig.capture` returns); None where they do not."""
    first = frames[0]
    base = getattr(first, "base", None)  # NumPy's views name the array that owns the memory
    # (Writeable only: the compiled kernels are built for writeable arrays; a read-only
    # capture is copied into one, as before.)
    if not (isinstance(base, np.ndarray) and base.flags.c_contiguous and base.flags.writeable):
        return None
    size = first.nbytes
    start = first.__array_interface__["data"][0]
    for i, f in enumerate(frames):
        if not (
            isinstance(f, np.ndarray)
            and f.base is base
            and f.flags.c_contiguous
            and f.shape == first.shape
            and f.dtype == first.dtype
            and f.__array_interface__["data"][0] == start + i * size
        ):
            return None
    offset = start - base.__array_interface__["data"][0]
    if offset < 0 or offset + len(frames) * size > base.nbytes:
        return None
    return np.ndarray((len(frames), *first.shape), first.dtype, buffer=base, offset=offset)


def white_and_black(stack: np.ndarray, scale: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Frames 0 and 1 of a :func:`frame_stack` (all-white and all-black patterns) as float32
    in [0, 1], ``H×W`` each."""
    return (
        np.multiply(stack[0], scale, dtype=np.float32),
        np.multiply(stack[1], scale, dtype=np.float32),
    )


def _checked_float_stack(frames, n: int, shape: tuple, dtype: np.dtype) -> np.ndarray:
    scale = np.float32(1.0 / full_scale(dtype))
    out = np.empty((n, *shape), dtype=np.float32)
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.ndim == 3:
            np.multiply(f.mean(axis=2, dtype=np.float32), scale, out=out[i])
        else:
            np.multiply(f, scale, out=out[i], dtype=np.float32)
    return out
