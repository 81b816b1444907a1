"""Display-latency calibration: how long after a buffer swap the projected light changes.

The projector alternates full black and full white while the camera streams (or is
triggered back to back); every frame's mean level, against the black and white levels,
says how much of its exposure saw the new light. The first frame past half way gives the
change time: within a straddling frame, exactly ``start + exposure · (1 − fraction)``;
between frames, the gap's middle. The settle time a capture waits is a high percentile of
the latencies plus one refresh period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .devices import Camera, Clock, DeviceError, Projector

SETTLE_PERCENTILE = 95


@dataclass
class LatencyCalibration:
    """Measured display latencies (s, one per black↔white step) and the settle time."""

    latencies: list[float]
    refresh_hz: float
    camera_period: float

    @property
    def median(self) -> float:
        return float(np.median(self.latencies))

    @property
    def settle(self) -> float:
        """The latencies' 95th percentile plus one refresh period (s)."""
        return float(np.percentile(self.latencies, SETTLE_PERCENTILE) + 1.0 / self.refresh_hz)

    def record(self) -> dict:
        lat = np.asarray(self.latencies) * 1e3
        return {
            "settle_ms": round(self.settle * 1e3, 3),
            "latency_ms": {
                "median": round(float(np.median(lat)), 3),
                "p95": round(float(np.percentile(lat, SETTLE_PERCENTILE)), 3),
                "min": round(float(lat.min()), 3),
                "max": round(float(lat.max()), 3),
                "steps": len(lat),
            },
            "refresh_hz": self.refresh_hz,
            "camera_period_ms": round(self.camera_period * 1e3, 3),
        }


def calibrate_latency(
    projector: Projector,
    camera: Camera,
    clock: Clock,
    steps: int = 10,
    hold: float = 0.5,
    timeout: float = 5.0,
) -> LatencyCalibration:
    """Measure the display latency with ``steps`` black→white and as many white→black steps,
    each held ``hold`` seconds (longer than the latency: a step that never shows within it
    is an error).

    Raises:
        DeviceError: frames without exposure timestamps, no visible step (the camera does not
            see the projector), or a step that did not settle within ``hold``.
    """
    if steps < 1 or hold <= 0:
        raise DeviceError("latency calibration needs steps >= 1 and hold > 0")
    w, h = projector.size
    black = np.zeros((h, w), np.uint8)
    projector.upload([black, np.full((h, w), 255, np.uint8)])
    levels: list[list[tuple[float, float, float]]] = []  # per step: (start, exposure, mean)
    shown: list[float] = []
    targets: list[int] = []
    t = projector.show(0)
    _stream(camera, clock, t + hold, timeout)
    for _ in range(steps):
        for target in (1, 0):
            t = projector.show(target)
            shown.append(t)
            targets.append(target)
            levels.append(_stream(camera, clock, t + hold, timeout))
    dark = np.median([m for (s, e, m) in levels[1] if s > shown[1] + hold / 2] or [0.0])
    bright = np.median([m for (s, e, m) in levels[0] if s > shown[0] + hold / 2] or [0.0])
    if bright - dark < 0.02 * max(bright, 1.0):
        raise DeviceError(
            f"the camera sees no change between a black and a white projector (levels "
            f"{dark:.1f} and {bright:.1f}): is it looking at the projected area?"
        )
    latencies = [
        _change_time(frames, target, dark, bright, t0, hold) - t0
        for frames, target, t0 in zip(levels, targets, shown, strict=True)
    ]
    return LatencyCalibration(latencies, projector.refresh_hz, camera.frame_period)


def _stream(
    camera: Camera, clock: Clock, until: float, timeout: float
) -> list[tuple[float, float, float]]:
    """Frames until exposures start at ``until``: (start, exposure, mean level)."""
    out = []
    camera.flush()
    while True:
        camera.trigger()
        frame = camera.read(timeout)
        if frame.exposure_start is None or frame.exposure is None:
            raise DeviceError(
                "latency calibration needs frames with exposure timestamps: this camera gives "
                "none (pass the settle time yourself with --settle MS)"
            )
        out.append((frame.exposure_start, frame.exposure, float(np.mean(frame.image))))
        if frame.exposure_start >= until or clock.now() >= until + timeout:
            return out


def _change_time(
    frames: list[tuple[float, float, float]],
    target: int,
    dark: float,
    bright: float,
    shown: float,
    hold: float,
) -> float:
    """When the light changed, from the frames after a swap at ``shown``."""
    previous_end = shown
    for start, exposure, mean in frames:
        if start + exposure <= shown:
            continue  # exposed before the swap
        new = (mean - dark) / (bright - dark)
        new = new if target == 1 else 1.0 - new  # fraction of the exposure in the new light
        if new > 0.02:
            if new < 0.98:  # the change fell inside this exposure
                return start + exposure * (1.0 - new)
            return max(shown, (previous_end + start) / 2)  # between two exposures
        previous_end = start + exposure
    raise DeviceError(
        f"the projector did not change within {hold * 1e3:.0f} ms of a swap: hold each step "
        "longer (--hold)"
    )
