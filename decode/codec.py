"""What every codec family implements: the :class:`Codec` protocol."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from .correspondence import Correspondence
    from .parameters import Parameter


@runtime_checkable
class Codec(Protocol):
    """A structured-light code: its patterns and their decoder.

    Attributes:
        name: the family's name (command line, capture manifests).
        parameters: the family's parameters with their help texts and defaults
            (:mod:`slscan.decode.parameters`), from which the command line builds its options.
        width, height: projector resolution, pixels.
    """

    name: ClassVar[str]
    parameters: ClassVar[tuple[Parameter, ...]]
    width: int
    height: int

    @property
    def frame_count(self) -> int:
        """Frames in a capture, white and black included."""
        ...

    def pattern_names(self) -> list[str]:
        """One name per frame, in frame order."""
        ...

    def patterns(self) -> list[np.ndarray]:
        """The projector images (uint8, ``height×width`` or ``height×width×3``) in frame
        order."""
        ...

    def decode(self, frames: Sequence[np.ndarray] | np.ndarray) -> Correspondence:
        """A capture's frames (in :meth:`pattern_names` order) to per-pixel projector
        coordinates, validity, σ and confidence."""
        ...

    def params(self) -> dict[str, Any]:
        """The parameters that rebuild this codec (``make_codec(name, **params)``), as stored
        in a capture manifest."""
        ...
