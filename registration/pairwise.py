"""Pairwise registration: coarse (optional) then ICP, the one call most users want."""

from __future__ import annotations

import numpy as np

from ..errors import SlscanError
from .coarse import CoarseFeatures, coarse_features
from .global_alignment import COARSE_METHODS, coarse_align
from .icp import ICPOptions, PreparedTarget, icp, prepare_target
from .pointcloud import PointCloud
from .result import RegistrationResult


def register_pair(
    source: PointCloud,
    target: PointCloud,
    init: np.ndarray | None = None,
    coarse: str | None = None,
    options: ICPOptions | None = None,
    source_features: CoarseFeatures | None = None,
    target_features: CoarseFeatures | None = None,
    prepared_target: PreparedTarget | None = None,
    prepared_source: PreparedTarget | None = None,
    seed: int = 0,
    descriptor: str = "fpfh",
) -> RegistrationResult:
    """Align ``source`` to ``target``.

    Args:
        init: initial 4×4 guess; with ``coarse`` None it is where ICP starts.
        coarse: one of :data:`COARSE_METHODS` (``ransac``: FPFH matches, needs no guess),
            run first and always followed by ICP; None to start ICP from ``init``
            (identity by default).
        source_features, target_features: precomputed :func:`coarse_features` (multi-view
            registration computes them once per scan).
        prepared_target, prepared_source: clouds already prepared for ICP with the same
            options (:func:`prepare_target`), reused across pairs.
        descriptor: ``fpfh`` or ``spin`` (spin images) for RANSAC's matches.
    """
    options = options or ICPOptions()
    start = np.eye(4) if init is None else np.asarray(init, float)
    if coarse is not None:
        if coarse not in COARSE_METHODS:
            raise SlscanError(f"unknown coarse method {coarse!r}; use one of {COARSE_METHODS}")
        fs = source_features or coarse_features(source, descriptor=descriptor)
        ft = target_features or coarse_features(target, descriptor=descriptor)
        start = coarse_align(coarse, fs, ft, seed).transformation
    tgt = prepared_target or prepare_target(target, options)
    return icp(prepared_source or source, tgt, start, options)
