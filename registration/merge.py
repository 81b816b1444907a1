"""Merge aligned scans into one model: the one call behind ``slscan merge``.

Methods (compared in ``benchmarks/bench_merge.py``):

- ``fusion``: point-based fusion (:mod:`.fusion`); the model is the fused oriented points.
- ``tsdf``: a sparse truncated signed distance volume and marching cubes (:mod:`.tsdf`);
  needs range maps (their cameras).
- ``vcg``: MeshLab's VCG volumetric merge of the range-map meshes, the peer of ``tsdf``.
- ``poisson``: the fused points (every point kept), then screened Poisson refined to them
  (:func:`.meshing.screened_poisson`): a closed, watertight model, holes filled.

Every mesh is cleaned the same way (small pieces removed, holes reported, optional
decimation).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SlscanError
from ..triangulate.rangemap import RangeMap
from .fusion import FusedModel, FusionOptions, fuse_points
from .mesh import Mesh
from .meshing import MeshReport, clean_mesh, screened_poisson, vcg_merge
from .pointcloud import PointCloud, RegistrationError, spacing_outliers, voxel_downsample
from .transforms import apply
from .tsdf import integrate_all

MERGE_METHODS = ("tsdf", "fusion", "poisson", "vcg")
Progress = Callable[[str, int, int], None]
Scan = RangeMap | PointCloud


@dataclass(frozen=True)
class MergeOptions:
    """Options of :func:`merge_scans`; lengths are multiples of the scans' point spacing.

    Attributes:
        method: one of :data:`MERGE_METHODS`.
        voxel: the TSDF / VCG voxel, in point spacings.
        truncation: the TSDF band half-width, in voxels.
        min_views: fusion drops points fewer views confirmed (``fusion`` only; Poisson keeps
            every point).
        depth: Poisson octree depth (None: cells of about 2.5 spacings).
        trim: Poisson density trimming (0 keeps the model closed).
        min_component: pieces with fewer faces than this fraction of the largest are removed.
        target_faces: decimate to about this many faces (None: keep all).
        max_bytes: memory allowed for the TSDF volume.
    """

    method: str = "tsdf"
    voxel: float = 1.0
    truncation: float = 2.0
    min_views: int = 2
    depth: int | None = None
    trim: float = 0.0
    min_component: float = 0.1
    target_faces: int | None = None
    max_bytes: int = 2 << 30

    def __post_init__(self) -> None:
        if self.method not in MERGE_METHODS:
            raise SlscanError(f"unknown merge method {self.method!r}; use one of {MERGE_METHODS}")
        if not self.voxel > 0 or not self.truncation > 0:
            raise SlscanError("the voxel and truncation must be positive")


@dataclass
class MergeResult:
    """``mesh`` (None for ``fusion``, whose model is ``points``), the fused ``points`` where
    fusion ran, the clean-up ``report``, the ``spacing`` the sizes were multiples of, the
    input point count, and ``seconds`` per stage."""

    mesh: Mesh | None
    points: FusedModel | None
    report: MeshReport | None
    spacing: float
    input_points: int
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def merge_scans(
    scans: list[Scan],
    poses: list[np.ndarray],
    options: MergeOptions | None = None,
    names: list[str] | None = None,
    progress: Progress | None = None,
) -> MergeResult:
    """Merge ``scans`` (range maps or point clouds, each in its own frame) carried into the
    common frame by ``poses`` (4×4 each).

    Raises:
        RegistrationError: no scans, a pose count that differs, an empty scan (named), a
            method that needs range maps given point clouds, a volume too large for the
            memory allowed (with a voxel size that fits).
    """
    o = options or MergeOptions()
    names = names or [f"scan {k}" for k in range(len(scans))]
    if not scans:
        raise RegistrationError("nothing to merge: no scans given")
    if len(poses) != len(scans):
        raise RegistrationError(f"{len(scans)} scans but {len(poses)} poses")
    clouds = [
        s if isinstance(s, PointCloud) else PointCloud.from_rangemap(s, name=n)
        for s, n in zip(scans, names, strict=True)
    ]
    for c, n in zip(clouds, names, strict=True):
        if len(c) < 10:
            raise RegistrationError(f"{n} is empty ({len(c)} points): remove it or rescan")
    notes = _check_units_and_overlap(clouds, poses, names)
    for note in notes:
        warnings.warn(note, stacklevel=2)
    spacing = float(np.median([c.spacing for c in clouds]))
    total = sum(len(c) for c in clouds)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    fused = None
    if o.method in ("fusion", "poisson"):
        min_views = o.min_views if o.method == "fusion" else 1
        fused = fuse_points(clouds, poses, FusionOptions(min_views=min_views), progress)
        seconds["fusion"] = time.perf_counter() - t0
        if o.method == "fusion":
            return MergeResult(None, fused, None, spacing, total, seconds, notes)
        t1 = time.perf_counter()
        # Poisson solves on the fused points (fewer, averaged); the refined mesh is then
        # projected onto every input point, which keeps the detail the averaging blurs.
        every = np.concatenate([apply(P, c.points) for c, P in zip(clouds, poses, strict=True)])
        raw = screened_poisson(
            fused.points,
            fused.normals,
            fused.colors,
            spacing,
            o.depth,
            trim=o.trim,
            project_onto=every,
        )
        seconds["poisson"] = time.perf_counter() - t1
    else:
        maps = _require_rangemaps(scans, names, o.method)
        voxel = o.voxel * spacing
        if o.method == "tsdf":
            volume = integrate_all(maps, poses, voxel, o.truncation * voxel, o.max_bytes, progress)
            seconds["integrate"] = time.perf_counter() - t0
            t1 = time.perf_counter()
            raw = volume.extract()
            seconds["extract"] = time.perf_counter() - t1
        else:
            meshes = [_grid_mesh(m) for m in maps]
            raw = vcg_merge(meshes, poses, voxel)
            seconds["vcg"] = time.perf_counter() - t0
    t2 = time.perf_counter()
    mesh, report = clean_mesh(raw, o.min_component, o.target_faces)
    seconds["clean"] = time.perf_counter() - t2
    return MergeResult(mesh, fused, report, spacing, total, seconds, notes)


def _require_rangemaps(scans: list[Scan], names: list[str], method: str) -> list[RangeMap]:
    bad = [n for s, n in zip(scans, names, strict=True) if not isinstance(s, RangeMap)]
    if bad:
        raise RegistrationError(
            f"{method} needs range maps with their cameras (.npz from `slscan reconstruct --out "
            f"scan.npz`); these are point clouds: {', '.join(bad)} (use --method poisson or "
            "fusion for point clouds)"
        )
    return list(scans)  # type: ignore[arg-type]


def _grid_mesh(rangemap: RangeMap) -> Mesh:
    """A range map's pixel-grid mesh (camera frame)."""
    return Mesh(
        rangemap.points[rangemap.mask],
        rangemap.mesh_faces(),
        rangemap.normals[rangemap.mask],
        rangemap.colors[rangemap.mask],
    )


def _check_units_and_overlap(
    clouds: list[PointCloud], poses: list[np.ndarray], names: list[str]
) -> list[str]:
    """Warnings for scans whose point spacing differs from the others' by orders of
    magnitude (different length units?) and for scans that overlap no other at their poses
    (a wrong pose, or a view of something else)."""
    notes = spacing_outliers(clouds, names)
    median = float(np.median([c.spacing for c in clouds]))
    if len(clouds) < 2:
        return notes
    world = [
        apply(P, voxel_downsample(c, 4 * c.spacing).points)
        for c, P in zip(clouds, poses, strict=True)
    ]
    for i, w in enumerate(world):
        others = np.concatenate([x for j, x in enumerate(world) if j != i])
        d, _ = cKDTree(others).query(w, distance_upper_bound=4 * median)
        if np.mean(np.isfinite(d)) < 0.02:
            notes.append(
                f"{names[i]} overlaps none of the other scans at its pose (is its pose right?)"
            )
    return notes
