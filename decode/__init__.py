"""Pattern codecs: each family's generator and decoder side by side.

``make_codec(name, **params)`` builds a codec from its command-line / manifest name.
"""

from __future__ import annotations

from typing import Any

from .correspondence import Correspondence
from .debruijn import DeBruijn
from .frames import FrameError
from .gray import GrayCode
from .phase_shift import PhaseShift
from .triangular import Triangular

Codec = GrayCode | PhaseShift | Triangular | DeBruijn
# xor02 / xor04 are Gray codecs with code="xor02" / "xor04" (their names on the command line).
CODECS: dict[str, type] = {
    "gray": GrayCode,
    "xor02": GrayCode,
    "xor04": GrayCode,
    "phase": PhaseShift,
    "triangular": Triangular,
    "debruijn": DeBruijn,
}


class CodecError(ValueError):
    """An unknown codec name or invalid codec parameters."""


def make_codec(name: str, **params: Any) -> Codec:
    """The codec called ``name`` with ``params`` (as stored in a capture manifest)."""
    cls = CODECS.get(name)
    if cls is None:
        raise CodecError(f"unknown codec {name!r}; known codecs: {', '.join(sorted(CODECS))}")
    try:
        return cls(**params)
    except TypeError as exc:
        raise CodecError(f"invalid parameters for codec {name!r}: {exc}") from None
    except ValueError as exc:
        raise CodecError(f"invalid parameters for codec {name!r}: {exc}") from None


__all__ = [
    "CODECS",
    "Codec",
    "CodecError",
    "Correspondence",
    "DeBruijn",
    "FrameError",
    "GrayCode",
    "PhaseShift",
    "make_codec",
]
