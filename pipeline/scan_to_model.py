"""``slscan scan-to-model``: capture folders of one object → decode → triangulate → register
→ merge → one model, in the first view's camera frame."""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..acquisition.capture_folder import Capture, read_capture
from ..decode import Correspondence
from ..registration.merge import MergeOptions, MergeResult, merge_scans
from ..registration.multiview import MultiviewOptions, MultiviewResult, register_all
from ..registration.pointcloud import PointCloud, RegistrationError
from ..registration.poses import save_meshlab_project, save_poses
from ..simulate.views import turntable_motion, view_pose
from ..triangulate.ply import write_ply
from ..triangulate.rangemap import RangeMap
from .jobs import reconstruct
from .merge import check_output, save_model
from .register import require_unique

Progress = Callable[[str, int, int], None]


@dataclass
class ScanToModelOutcome:
    """Everything made on the way: the range maps, registration, merge, where files went and
    the seconds per stage."""

    rangemaps: list[RangeMap]
    correspondences: list[Correspondence]
    captures: list[Capture]
    names: list[str]
    registration: MultiviewResult
    merge: MergeResult
    out: Path
    work: Path
    started_from_turntable: bool
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def turntable_start(captures: list[Capture]) -> list[np.ndarray] | None:
    """Initial poses (each view into the first view's frame) from the turntable angles the
    manifests record, when every capture has one; else None."""
    tables = [c.turntable for c in captures]
    if any(t is None for t in tables):
        return None
    poses = []
    for t in tables:
        assert t is not None
        motion = turntable_motion(
            np.asarray(t["axis"], float),
            np.asarray(t["center_mm"], float),
            np.radians(float(t["angle_deg"]) - float(tables[0]["angle_deg"])),  # type: ignore[index]
        )
        poses.append(view_pose(motion))
    return poses


def scan_to_model(
    folders: list[str | Path],
    out: str | Path,
    rig: str | Path | None = None,
    merge: MergeOptions | None = None,
    register: MultiviewOptions | None = None,
    work: str | Path | None = None,
    use_turntable: bool = True,
    progress: Progress | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> ScanToModelOutcome:
    """Decode and triangulate every capture folder, register the range maps (from the
    turntable angles of the manifests where present, else from no guess at all; ground-truth
    poses are never read), merge them, and write ``out`` (PLY) plus, in ``work`` (default
    ``<out stem>_scans`` beside it), each range map (.npz), ``poses.json`` and a MeshLab
    project of the aligned scans (``scans.mlp``)."""
    out = check_output(out)
    if len(folders) < 2:
        raise RegistrationError("scan-to-model needs at least two capture folders (views)")
    names = [Path(f).name for f in folders]
    require_unique(names, "capture folder")
    work = Path(work) if work is not None else out.parent / f"{out.stem}_scans"
    work.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    captures, rangemaps, corrs = [], [], []
    for k, folder in enumerate(folders):
        capture = read_capture(folder)
        rangemap, corr, _ = reconstruct(capture, rig)
        if rangemap.count < 100:
            raise RegistrationError(
                f"{folder}: only {rangemap.count} points triangulated: check the capture "
                "(exposure, focus) and the rig"
            )
        rangemap.save_npz(work / f"{names[k]}.npz")
        captures.append(capture)
        rangemaps.append(rangemap)
        corrs.append(corr)
        if progress:
            progress("decode + triangulate", k + 1, len(folders))
    seconds["decode_triangulate"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    clouds = [PointCloud.from_rangemap(r, name=n) for r, n in zip(rangemaps, names, strict=True)]
    start = turntable_start(captures) if use_turntable else None
    log(
        "registration starts from the turntable angles in the manifests"
        if start is not None
        else "registration starts from no initial guess (coarse alignment of every pair)"
    )
    result = register_all(clouds, start, 0, register, progress)
    seconds["register"] = time.perf_counter() - t1
    poses = {f"{n}.npz": T for n, T in zip(names, result.poses, strict=True)}
    save_poses(work / "poses.json", poses, f"{names[0]}.npz", {"source": "slscan scan-to-model"})
    for c, n in zip(clouds, names, strict=True):
        write_ply(work / f"{n}.ply", c.points, c.normals, c.colors)
    save_meshlab_project(
        work / "scans.mlp", {f"{n}.ply": T for n, T in zip(names, result.poses, strict=True)}
    )

    t2 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        merged = merge_scans(rangemaps, result.poses, merge, names, progress)
    notes = [str(w.message) for w in caught]
    for n in notes:
        log(f"warning: {n}")
    save_model(merged, out)
    seconds["merge"] = time.perf_counter() - t2
    return ScanToModelOutcome(
        rangemaps,
        corrs,
        captures,
        names,
        result,
        merged,
        out,
        work,
        start is not None,
        seconds,
        notes,
    )
