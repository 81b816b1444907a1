"""The decoder output: camera pixel → projector coordinates."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..compiled import kernel, use_compiled
from ..errors import SlscanError
from ..npz_file import save_npz


def _finish_kernel():
    """The compiled end of a decode (the same values, one pass), None where Numba is
    missing. Imported at first use, not with this module: every command that reads a
    capture imports this one, and Numba's start-up then runs beside the frame reading
    (:func:`slscan.compiled.warm_up_in_background`) instead of before it."""
    return kernel("decode.correspondence_kernel", "finish")


@dataclass
class Correspondence:
    """Per camera pixel: projector column ``u`` and row ``v`` (sub-pixel floats in projector
    pixels, NaN where invalid or not encoded), a validity mask, a confidence and the texture.

    Attributes:
        u, v: ``H×W`` float32 projector coordinates; an axis the codec does not encode is all
            NaN.
        mask: ``H×W`` bool, True where the pixel decoded.
        confidence: ``H×W`` float32 in [0, 1]; its meaning is codec-specific and documented by
            the codec (for Gray code: the weakest bit's pattern/inverse margin over the
            white-black contrast). 0 where invalid.
        white, black: ``H×W`` float32 fully lit and unlit images in [0, 1] (texture, shadow
            evidence); None when the codec has none.
        sigma_u, sigma_v: ``H×W`` float32 predicted standard deviation of ``u`` and ``v`` in
            projector pixels, from the capture's own noise (NaN where invalid or not
            encoded); None when the codec does not predict it.
    """

    u: np.ndarray
    v: np.ndarray
    mask: np.ndarray
    confidence: np.ndarray
    white: np.ndarray | None = None
    black: np.ndarray | None = None
    sigma_u: np.ndarray | None = None
    sigma_v: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape  # type: ignore[return-value]

    @property
    def has_u(self) -> bool:
        return bool(np.any(np.isfinite(self.u)))

    @property
    def has_v(self) -> bool:
        return bool(np.any(np.isfinite(self.v)))

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` with arrays ``u``, ``v``, ``mask``, ``confidence`` (and ``white``,
        ``black``, ``sigma_u``, ``sigma_v`` when present), uncompressed: float maps shrink by
        under half, and deflating them took 1.3 s of a 1.3-megapixel decode command. The file
        appears whole or not at all (:func:`~slscan.npz_file.save_npz`)."""
        arrays = {"u": self.u, "v": self.v, "mask": self.mask, "confidence": self.confidence}
        for name in ("white", "black", "sigma_u", "sigma_v"):
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value
        save_npz(path, arrays)

    @classmethod
    def load(cls, path: str | Path) -> Correspondence:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"correspondence file not found: {path}")
        with np.load(path) as z:
            missing = [k for k in ("u", "v", "mask", "confidence") if k not in z]
            if missing:
                raise SlscanError(f"{path} is not a correspondence file: no {', '.join(missing)}")
            return cls(
                u=z["u"],
                v=z["v"],
                mask=z["mask"].astype(bool),
                confidence=z["confidence"],
                white=z["white"] if "white" in z else None,
                black=z["black"] if "black" in z else None,
                sigma_u=z["sigma_u"] if "sigma_u" in z else None,
                sigma_v=z["sigma_v"] if "sigma_v" in z else None,
            )


SIGMA_REF = 0.1  # projector px: the σ at which confidence_from_sigma gives 0.5


def confidence_from_sigma(sigma_u: np.ndarray, sigma_v: np.ndarray | None = None) -> np.ndarray:
    """Confidence in [0, 1] from predicted σ (projector px): ``0.1 / (0.1 + σ)`` with σ the
    larger of the axes; 1 for a perfect pixel, 0.5 at σ = 0.1 px, 0 where σ is NaN."""
    sigma = sigma_u if sigma_v is None else np.fmax(sigma_u, sigma_v)
    conf = SIGMA_REF / (SIGMA_REF + sigma)
    return np.nan_to_num(conf, nan=0.0).astype(np.float32)


def assemble(
    mask: np.ndarray,
    u: np.ndarray | None,
    v: np.ndarray | None,
    sigma_u: np.ndarray | None,
    sigma_v: np.ndarray | None,
    white: np.ndarray | None = None,
    black: np.ndarray | None = None,
) -> Correspondence:
    """The end of every decode: ``H×W`` coordinates and σ (None for an axis the codec does
    not encode) made NaN outside ``mask`` (in place: the decoder's own float32 arrays), and
    the confidence from the σ of the axes there are (:func:`confidence_from_sigma`)."""
    out = []
    for a in (u, v, sigma_u, sigma_v):
        a = np.full(mask.shape, np.nan, np.float32) if a is None else np.asarray(a, np.float32)
        out.append(np.ascontiguousarray(a))
    u, v, su, sv = out
    kernel = _finish_kernel()
    if use_compiled(kernel):
        conf = kernel(np.ascontiguousarray(mask), u, v, su, sv, SIGMA_REF)
    else:
        for a in out:
            a[~mask] = np.nan
        both_u = np.where(np.isnan(su), sv, su)
        conf = confidence_from_sigma(both_u, np.where(np.isnan(sv), su, sv))
    return Correspondence(u, v, mask, conf, white=white, black=black, sigma_u=su, sigma_v=sv)
