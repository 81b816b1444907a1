"""Frames kept on disk instead of in memory: how a capture too large for memory is read.

A 12-megapixel 44-frame capture is 0.54 GB of frames at 8 bits and 1.1 GB at 16; decoded
whole, with its outputs and a decoder's temporaries, it needs two to three times that. Past
:func:`frames_in_memory_limit` bytes of frames, :func:`frame_file` holds them in a temporary
file (deleted as soon as it is created: nothing is left behind, even by a killed process),
mapped as one ``N×H×W`` (colour: ``N×H×W×3``) array. Code that reads a frame or two reads
just those from disk; the decoders that can read the capture in bands of rows do
(:mod:`slscan.decode.bands`).
:func:`release` drops the pages read so far from this process's memory after each band
(they stay in the operating system's file cache), so resident memory stays bounded by one
band, whatever the capture's size.
"""

from __future__ import annotations

import mmap
import os
import tempfile

import numpy as np

from ..errors import SlscanError

FRAMES_IN_MEMORY = 256  # MB of frames read into memory; a larger capture goes to a frame file
FRAMES_IN_MEMORY_VARIABLE = "SLSCAN_FRAMES_IN_MEMORY_MB"


def frames_in_memory_limit() -> int:
    """Bytes of frames a capture may take in memory (:data:`FRAMES_IN_MEMORY` MB, or the
    environment's ``SLSCAN_FRAMES_IN_MEMORY_MB``: 0 puts every capture in a frame file)."""
    text = os.environ.get(FRAMES_IN_MEMORY_VARIABLE, "").strip()
    try:
        megabytes = float(text) if text else FRAMES_IN_MEMORY
    except ValueError:
        megabytes = FRAMES_IN_MEMORY  # a typo must not stop a scan: the default holds
    return int(max(megabytes, 0.0) * 2**20)


def frame_file(shape: tuple[int, ...], dtype: np.dtype) -> np.memmap:
    """A writable ``shape`` array of ``dtype`` in a temporary file that is already unlinked
    (in the system's temporary folder: ``TMPDIR``), its space reserved at once.

    Raises:
        SlscanError: no room for it there (rather than a crash when a frame is written).
    """
    nbytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
    try:
        with tempfile.TemporaryFile(prefix="slscan-frames-") as handle:
            # Reserved now: a write into a mapped file on a full disk kills the process.
            if hasattr(os, "posix_fallocate"):  # (not on macOS: the file only grows there)
                os.posix_fallocate(handle.fileno(), 0, nbytes)
            # The mapping keeps the file alive after its handle closes; the file is unlinked.
            return np.memmap(handle, dtype=dtype, mode="w+", shape=shape)
    except OSError as exc:
        raise SlscanError(
            f"the frames ({nbytes / 2**20:.0f} MB) are more than the "
            f"{frames_in_memory_limit() / 2**20:.0f} MB kept in memory and there is no room "
            f"for a frame file of them in {tempfile.gettempdir()} ({exc.strerror or exc}): "
            f"free space there, set TMPDIR to a folder on a larger disk, or raise "
            f"{FRAMES_IN_MEMORY_VARIABLE}"
        ) from None


def is_frame_file(frames: object) -> bool:
    """Whether ``frames`` is held in a frame file (:func:`frame_file`), not in memory."""
    return isinstance(frames, np.memmap)


def release(frames: object) -> None:
    """Drop the pages of a frame file that this process has read or written so far from its
    resident memory (their data stays in the file and the file cache); nothing for frames in
    memory."""
    handle = getattr(frames, "_mmap", None)
    if isinstance(handle, mmap.mmap) and hasattr(mmap, "MADV_DONTNEED"):
        handle.madvise(mmap.MADV_DONTNEED)


def rows(frames: np.ndarray, start: int, stop: int, out: np.ndarray | None = None) -> np.ndarray:
    """Rows ``start:stop`` of every frame as one C-contiguous ``N×(stop−start)×W…`` array
    (into the front of ``out``, a flat buffer, where given and large enough), the frame
    file's pages released after the copy."""
    shape = (frames.shape[0], stop - start, *frames.shape[2:])
    size = int(np.prod(shape))
    if out is not None and out.dtype == frames.dtype and out.size >= size:
        band = out[:size].reshape(shape)
        np.copyto(band, frames[:, start:stop])
    else:
        band = np.ascontiguousarray(frames[:, start:stop])
    release(frames)
    return band


def decimated(frames: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th row and column of every frame (a copy in memory; a frame file's
    pages released frame by frame)."""
    out = np.empty((frames.shape[0], *frames[0, ::step, ::step].shape), frames.dtype)
    for k in range(frames.shape[0]):
        out[k] = frames[k, ::step, ::step]
        release(frames)
    return out
