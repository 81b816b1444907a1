"""One entry point to every coarse method (alignment with no initial guess)."""

from __future__ import annotations

from ..errors import SlscanError
from .coarse import CoarseFeatures, CoarseResult, four_pcs, pca_align, ransac
from .coarse_frames import ransac_frames, ransac_surfels
from .egi import egi_align

COARSE_METHODS = ("ransac", "surfels", "frames", "4pcs", "egi", "pca")
"""``ransac``: three FPFH (or spin-image) matches per sample; ``surfels``: two matches with
normals; ``frames``: one match with local reference frames; ``4pcs``: congruent 4-point
sets, no descriptors; ``egi``: Extended Gaussian Image rotation search, no descriptors;
``pca``: principal axes (whole, distinct shapes only)."""


def coarse_align(
    method: str, source: CoarseFeatures, target: CoarseFeatures, seed: int = 0
) -> CoarseResult:
    """Align ``source`` to ``target`` with ``method`` (one of :data:`COARSE_METHODS`)."""
    if method == "ransac":
        return ransac(source, target, seed=seed)
    if method == "surfels":
        return ransac_surfels(source, target, seed=seed)
    if method == "frames":
        return ransac_frames(source, target, seed=seed)
    if method == "4pcs":
        return four_pcs(source, target, seed=seed)
    if method == "egi":
        return egi_align(source, target, seed=seed)
    if method == "pca":
        return pca_align(source, target)
    raise SlscanError(f"unknown coarse method {method!r}; use one of {COARSE_METHODS}")
