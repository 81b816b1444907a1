"""High dynamic range: several exposures of one pattern merged into one linear frame.

Each exposure's unsaturated pixels estimate the pixel's signal rate (DN per second); the
estimates are averaged with weights proportional to the squared exposure (the rate's
variance falls as 1/exposure² where read noise and quantisation dominate, as they do in the
dark pixels HDR is for; where shot noise dominates, every estimate is good). A pixel
saturated in every exposure has no estimate: it is marked, and written at full scale, which
every decoder treats as saturated.

The merged frame is 16-bit: rate × shortest exposure, scaled so that the shortest exposure's
saturation level is full scale (no unsaturated pixel can exceed it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .devices import SATURATED, DeviceError


def merge_exposures(
    frames: Sequence[np.ndarray], exposures: Sequence[float], white_level: float
) -> tuple[np.ndarray, np.ndarray]:
    """Frames of one pattern (``H×W`` or ``H×W×3``, in DN) at ``exposures`` (s) → the signal
    rate in DN per second (float32) and the mask of pixels saturated in every exposure."""
    if len(frames) != len(exposures) or not frames:
        raise DeviceError("HDR needs one frame per exposure")
    if any(not e > 0 for e in exposures):
        raise DeviceError(f"HDR exposures must be > 0 s, got {list(exposures)}")
    limit = SATURATED * float(white_level)
    total = np.zeros(np.shape(frames[0]), np.float32)
    weight = np.zeros_like(total)
    for frame, e in zip(frames, exposures, strict=True):
        f = np.asarray(frame, np.float32)
        ok = f < limit
        total += np.where(ok, f * np.float32(e), 0.0)  # weight e² times rate f / e
        weight += np.where(ok, np.float32(e * e), 0.0)
    saturated = weight == 0
    rate = np.divide(total, weight, out=np.full_like(total, np.inf), where=~saturated)
    return rate, saturated


def hdr_frame(
    frames: Sequence[np.ndarray], exposures: Sequence[float], white_level: float
) -> np.ndarray:
    """The merged frame as uint16 (see the module's note on its scale)."""
    rate, saturated = merge_exposures(frames, exposures, white_level)
    dn = rate * np.float32(min(exposures) * 65535.0 / (SATURATED * float(white_level)))
    dn[saturated] = 65535
    return np.clip(np.rint(dn), 0, 65535).astype(np.uint16)
