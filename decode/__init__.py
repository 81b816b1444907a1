"""Pattern codecs: each family's generator and decoder side by side.

``make_codec(name, **params)`` builds a codec from its command-line / manifest name. The
codec modules are imported when first used (see :mod:`slscan._lazy`).
"""

from __future__ import annotations

import importlib
from typing import Any

from .._lazy import lazy_exports
from ..errors import SlscanError
from .codec import Codec

# Codec name → (module, class). xor02 / xor04 are Gray codecs with code="xor02" / "xor04"
# (their names on the command line).
CODECS: dict[str, tuple[str, str]] = {
    "gray": ("gray", "GrayCode"),
    "xor02": ("gray", "GrayCode"),
    "xor04": ("gray", "GrayCode"),
    "phase": ("phase_shift", "PhaseShift"),
    "triangular": ("triangular", "Triangular"),
    "debruijn": ("debruijn", "DeBruijn"),
}


class CodecError(SlscanError):
    """An unknown codec name or invalid codec parameters."""


def codec_class(name: str) -> type:
    """The class of the codec called ``name``."""
    if name not in CODECS:
        raise CodecError(f"unknown codec {name!r}; known codecs: {', '.join(sorted(CODECS))}")
    module, cls = CODECS[name]
    return getattr(importlib.import_module(f".{module}", __name__), cls)


def make_codec(name: str, **params: Any) -> Codec:
    """The codec called ``name`` with ``params`` (as stored in a capture manifest)."""
    cls = codec_class(name)
    try:
        return cls(**params)
    except TypeError as exc:
        raise CodecError(f"invalid parameters for codec {name!r}: {exc}") from None
    except ValueError as exc:
        raise CodecError(f"invalid parameters for codec {name!r}: {exc}") from None


_EXPORTS = {
    "Correspondence": "correspondence",
    "DeBruijn": "debruijn",
    "FrameError": "frames",
    "GrayCode": "gray",
    "PhaseShift": "phase_shift",
    "Triangular": "triangular",
}
__all__ = ["CODECS", "Codec", "CodecError", "codec_class", "make_codec", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
