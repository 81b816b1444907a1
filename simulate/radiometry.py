"""Non-idealities of the virtual rig: the projector's response and the camera's sensor.

Radiance units: 1.0 is the radiance of a white Lambertian surface facing the projector at the
reference distance under a full-white pattern (see :mod:`slscan.simulate.scene`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..compiled import use_compiled
from ..errors import SlscanError

try:  # the compiled sensor (the same counts in one pass); NumPy otherwise
    from .sensor_kernel import noisy_counts as _noisy_counts
except ImportError:  # pragma: no cover - depends on the environment
    _noisy_counts = None


@dataclass(frozen=True)
class ProjectorResponse:
    """Emitted value of a pattern pixel: ``black_level + (1 - black_level) * p ** gamma``.

    Attributes:
        gamma: exponent of the projector's response to normalised input ``p`` in [0, 1].
        black_level: light emitted for input 0, as a fraction of full white (a 500:1 contrast
            projector has 0.002).
    """

    gamma: float = 2.2
    black_level: float = 0.002

    def __post_init__(self) -> None:
        if self.gamma <= 0:
            raise SlscanError("projector gamma must be > 0")
        if not 0 <= self.black_level < 1:
            raise SlscanError("projector black_level must lie in [0, 1)")

    def emitted(self, pattern: np.ndarray) -> np.ndarray:
        """Pattern image (uint8, uint16, or float in [0, 1]) → float32 emitted values."""
        p = np.asarray(pattern)
        if p.dtype in (np.uint8, np.uint16):  # a table of every level: one gather per pixel
            return _emitted_table(self.gamma, self.black_level, p.dtype.str)[p]
        return self._emitted_float(np.clip(p.astype(np.float32), 0.0, 1.0))

    def _emitted_float(self, x: np.ndarray) -> np.ndarray:
        if self.gamma != 1.0:
            x = x**self.gamma
        return (self.black_level + (1.0 - self.black_level) * x).astype(np.float32)


@lru_cache(maxsize=8)
def _emitted_table(gamma: float, black_level: float, dtype: str) -> np.ndarray:
    """Emitted value of every level of an integer pattern type (the same float32 arithmetic
    as for a pattern pixel of that level)."""
    levels = np.arange(np.iinfo(dtype).max + 1, dtype=dtype)
    x = levels.astype(np.float32) / np.float32(np.iinfo(dtype).max)
    table = ProjectorResponse(gamma, black_level)._emitted_float(x)
    table.flags.writeable = False
    return table


# Rows: camera R, G, B; columns: projector red, green, blue light (a Bayer camera under an LCD
# projector: each channel sees some of its neighbours' primaries).
DEFAULT_CROSSTALK = ((0.85, 0.12, 0.03), (0.10, 0.80, 0.10), (0.03, 0.15, 0.82))


@dataclass(frozen=True)
class SensorModel:
    """An EMVA-1288-style linear camera: photon shot noise, read noise, full well, ADC.

    Attributes:
        exposure: fraction of the full well that radiance 1.0 fills (0.7 puts a white surface
            at the reference distance at 70 % of full scale).
        full_well: electrons at saturation.
        read_noise: read noise, electrons RMS.
        bits: ADC bit depth (8, 10, 12 or 16); the image is uint8 for 8 bits, else uint16.
        shot_noise: False gives a noiseless sensor apart from quantisation.
        color: an RGB camera (frames ``H×W×3``) instead of a monochrome one (the mean of the
            red, green and blue light).
        crosstalk: 3×3 response of the camera's R, G, B channels (rows) to red, green and blue
            light (columns): the overlap of the projector primaries and the camera's filters.
        poisson_below: mean signal (electrons) under which shot noise is drawn from the exact
            Poisson distribution; above it from the Gaussian with the same mean and variance
            (skewness < 0.22, and four times faster to draw).
    """

    exposure: float = 0.7
    full_well: float = 10000.0
    read_noise: float = 5.0
    bits: int = 8
    shot_noise: bool = True
    poisson_below: float = 20.0
    color: bool = False
    crosstalk: tuple[tuple[float, float, float], ...] = DEFAULT_CROSSTALK

    def __post_init__(self) -> None:
        if self.bits not in (8, 10, 12, 14, 16):
            raise SlscanError(f"ADC bit depth must be 8, 10, 12, 14 or 16, got {self.bits}")
        if self.exposure <= 0 or self.full_well <= 0 or self.read_noise < 0:
            raise SlscanError("exposure and full_well must be > 0, read_noise >= 0")

    @property
    def max_dn(self) -> int:
        return (1 << self.bits) - 1

    @property
    def dtype(self) -> type:
        return np.uint8 if self.bits == 8 else np.uint16

    def to_camera(self, rgb_radiance: np.ndarray) -> np.ndarray:
        """Radiance of red, green, blue light (``H×W×3``) → what the camera channels see: the
        crosstalk mix for a colour camera (``H×W×3``), the mean for a monochrome one."""
        if not self.color:
            return rgb_radiance.mean(axis=-1)
        return rgb_radiance @ np.asarray(self.crosstalk, dtype=np.float32).T

    def electrons(self, radiance: np.ndarray) -> np.ndarray:
        """Mean signal in electrons for a radiance image."""
        return np.maximum(radiance, 0.0) * (self.exposure * self.full_well)

    def capture(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Radiance image (float, ``H×W``) → digital image (uint8/uint16), with noise drawn
        from ``rng``; values past the full well saturate at the ADC maximum.

        Shot noise (variance: the mean signal in electrons) and read noise (variance
        ``read_noise²``) are independent and, where the shot noise is Gaussian, sum to one
        Gaussian: one standard normal per pixel carries both (drawing them apart took half
        a simulated frame's time). Where the signal is dim the shot noise is the exact
        Poisson draw and that pixel's normal carries the read noise alone. The draws come in
        a fixed order (the normals, then the Poisson counts), so a seed gives the same frame
        on the compiled and the NumPy path.
        """
        mean = self.electrons(np.asarray(radiance, dtype=np.float32))
        read = np.float32(self.read_noise)
        noisy = self.shot_noise or self.read_noise > 0
        normal = rng.standard_normal(mean.shape, dtype=np.float32) if noisy else None
        low = poisson = None
        if self.shot_noise:
            low = np.flatnonzero(mean.reshape(-1) < self.poisson_below)
            if low.size:
                poisson = rng.poisson(mean.reshape(-1)[low].astype(np.float64))
        if use_compiled(_noisy_counts):
            out = np.empty(mean.shape, dtype=self.dtype)
            _noisy_counts(
                mean.reshape(-1),
                np.empty(1, np.float32) if normal is None else normal.reshape(-1),
                self.shot_noise, read, np.float32(self.max_dn / self.full_well),
                np.float32(self.max_dn), out.reshape(-1),
            )  # fmt: skip
            if poisson is not None:  # the exact Poisson shot noise where the signal is dim
                out.reshape(-1)[low] = self._quantise(self._poisson_electrons(poisson, normal, low))
            return out
        e = mean
        if normal is not None:
            variance = mean + read * read if self.shot_noise else read * read
            e = mean + np.sqrt(variance) * normal
        if poisson is not None:
            e.reshape(-1)[low] = self._poisson_electrons(poisson, normal, low)
        return self._quantise(e)

    def _poisson_electrons(
        self, poisson: np.ndarray, normal: np.ndarray, low: np.ndarray
    ) -> np.ndarray:
        """Electrons of the dim pixels ``low`` (flat indices): their Poisson shot-noise
        counts plus their normal draws' read noise (float32)."""
        return poisson.astype(np.float32) + normal.reshape(-1)[low] * np.float32(self.read_noise)

    def _quantise(self, electrons: np.ndarray) -> np.ndarray:
        """Electrons (float32) → ADC counts, saturating at the full well."""
        dn = np.rint(electrons * np.float32(self.max_dn / self.full_well))
        return np.clip(dn, 0, self.max_dn).astype(self.dtype)

    def noise_dn(self, radiance: float) -> float:
        """Predicted temporal noise (DN RMS, without quantisation) at a radiance level."""
        e = float(self.electrons(np.asarray(radiance)))
        var = (e if self.shot_noise else 0.0) + self.read_noise**2
        return float(np.sqrt(var) * self.max_dn / self.full_well)
