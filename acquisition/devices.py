"""What a capture session drives: a projector, a camera and a clock (small Protocols).

Times are seconds on the session's clock (``time.monotonic`` for a real rig, a
:class:`VirtualClock` for tests, so a simulated capture takes no wall time).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import SlscanError


class DeviceError(SlscanError):
    """A projector or camera that cannot be opened, does not fit the rig, or stops answering."""


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, monotonic."""

    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (at once when it has passed)."""


class MonotonicClock:
    """The host's monotonic clock (real time)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class VirtualClock:
    """A clock that only moves when someone sleeps on it: simulated rigs run instantly and
    deterministically."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        self._t = max(self._t, float(t))


@dataclass
class Frame:
    """One camera frame.

    Attributes:
        image: ``H×W`` (or ``H×W×3`` RGB) uint8/uint16.
        sequence: the camera's frame counter (gaps are dropped frames).
        exposure_start: clock time the exposure began; ``None`` where the camera cannot say
            (the session then relies on flushing).
        exposure: exposure time in seconds (``None`` where unknown).
        received: clock time the frame reached the host.
    """

    image: np.ndarray
    sequence: int
    exposure_start: float | None
    exposure: float | None
    received: float


@runtime_checkable
class Projector(Protocol):
    """A display that shows patterns 1:1 in projector pixels."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in projector pixels."""

    @property
    def refresh_hz(self) -> float: ...

    def upload(self, patterns: Sequence[np.ndarray]) -> None:
        """Prepare the patterns to show (each exactly ``size``; refused otherwise)."""

    def show(self, index: int) -> float:
        """Show uploaded pattern ``index``; returns the clock time it was handed to the
        display (after the buffer swap). What the projector emits lags by its latency."""

    def close(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """A camera: free-running (``triggered`` False) or software-triggered."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of its frames."""

    @property
    def triggered(self) -> bool:
        """Whether :meth:`trigger` starts an exposure (otherwise frames stream)."""

    @property
    def frame_period(self) -> float:
        """Seconds between frames of a free-running camera (its minimum for a triggered one)."""

    def configure(self, exposure: float | None = None, gain: float | None = None) -> dict:
        """Set exposure (s) and gain (dB) where the camera allows; returns what it reports
        back (a driver may ignore a request: the session records the read-back value)."""

    def flush(self) -> None:
        """Drop every frame already buffered."""

    def trigger(self) -> None:
        """Start one exposure (triggered cameras; a no-op for free-running ones)."""

    def read(self, timeout: float) -> Frame:
        """The next frame; :class:`DeviceError` after ``timeout`` seconds without one."""

    def close(self) -> None: ...


def check_patterns(patterns: Sequence[np.ndarray], size: tuple[int, int]) -> None:
    """Refuse a pattern that is not exactly ``size`` (width, height)."""
    for i, p in enumerate(patterns):
        h, w = np.shape(p)[:2]
        if (w, h) != tuple(size):
            raise DeviceError(
                f"pattern {i} is {w}x{h} but the projector shows {size[0]}x{size[1]}: patterns "
                "are shown 1:1, never scaled (make the codec for the projector's resolution)"
            )


SATURATED = 0.98  # of the camera's white level: a pixel at or above it may have clipped


def white_level(dtype: np.dtype | None, given: float | None = None) -> float:
    """The camera's white level in DN: ``given`` (a camera with fewer bits than its frames'
    type), else the full scale of ``dtype`` (uint8 when unknown)."""
    from ..decode.frames import full_scale

    if given is not None:
        return float(given)
    return full_scale(np.dtype(dtype if dtype is not None else np.uint8))
