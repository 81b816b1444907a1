"""``slscan merge``: aligned scans (range-map .npz or PLY) and their poses.json → one model."""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..registration.merge import MergeOptions, MergeResult, Scan, merge_scans
from ..registration.pointcloud import PointCloud, RegistrationError
from ..registration.poses import load_poses
from ..triangulate.ply import write_ply
from ..triangulate.rangemap import RangeMap
from .register import require_unique

Progress = Callable[[str, int, int], None]


@dataclass
class MergeOutcome:
    result: MergeResult
    out: Path
    names: list[str]
    seconds: float


def load_merge_inputs(paths: list[str | Path]) -> tuple[list[Scan], list[str]]:
    """Range maps stay organised (TSDF and VCG need their cameras); PLY files are point
    clouds. Names (poses are keyed by them) must be unique."""
    if not paths:
        raise RegistrationError("give the scans to merge")
    names = [Path(p).name for p in paths]
    require_unique(names, "scan file")
    scans: list[Scan] = []
    for p in map(Path, paths):
        if p.is_dir():
            raise RegistrationError(f"{p} is a folder: give the scan files (e.g. {p}/*.npz)")
        if not p.is_file():
            raise RegistrationError(f"scan not found: {p}")
        if p.suffix.lower() == ".npz":
            scans.append(RangeMap.load_npz(p))
        elif p.suffix.lower() == ".ply":
            scans.append(PointCloud.from_ply(p))
        else:
            raise RegistrationError(f"{p}: scans are range-map .npz or .ply files")
    return scans, names


def poses_for(path: str | Path, names: list[str]) -> list[np.ndarray]:
    poses = load_poses(path)
    missing = [n for n in names if n not in poses]
    if missing:
        raise RegistrationError(
            f"{path} has no pose for {', '.join(missing)} (register them with `slscan register`"
            " first, or give the poses.json that covers them)"
        )
    return [poses[n] for n in names]


def check_output(out: str | Path) -> Path:
    out = Path(out)
    if out.suffix.lower() != ".ply":
        raise RegistrationError(f"--out {out}: the model is written as PLY (model.ply)")
    if not out.parent.is_dir():
        raise RegistrationError(f"--out {out}: folder {out.parent} does not exist")
    return out


def save_model(result: MergeResult, out: Path) -> None:
    """The mesh, or for fusion the fused points with ``confidence`` (accumulated weight) and
    ``views`` (confirming views) properties; written to a temporary file and renamed."""
    if result.mesh is not None:
        result.mesh.save(out)
        return
    fused = result.points
    assert fused is not None
    write_ply(
        out,
        fused.points,
        fused.normals,
        fused.colors,
        {"confidence": fused.weights, "views": fused.views.astype(np.float32)},
    )


def merge_files(
    paths: list[str | Path],
    poses_path: str | Path,
    out: str | Path,
    options: MergeOptions | None = None,
    progress: Progress | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> MergeOutcome:
    out = check_output(out)
    scans, names = load_merge_inputs(paths)
    poses = poses_for(poses_path, names)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = merge_scans(scans, poses, options, names, progress)
    for w in caught:
        log(f"warning: {w.message}")
    save_model(result, out)
    return MergeOutcome(result, out, names, time.perf_counter() - t0)


def describe(outcome: MergeOutcome, method: str) -> list[str]:
    """What the user reads after a merge."""
    r = outcome.result
    lines = []
    if r.points is not None:
        lines.append(
            f"fused {r.input_points} points of {len(outcome.names)} scans into "
            f"{len(r.points.points)} (compression {r.points.compression:.2f}; "
            f"{r.points.dropped} seen by one view only dropped)"
        )
    if r.mesh is not None and r.report is not None:
        rep = r.report
        lines.append(
            f"{method}: {len(r.mesh.vertices)} vertices, {rep.faces} faces; "
            f"{rep.removed} small pieces removed; "
            + ("watertight" if rep.watertight else f"{rep.holes} holes")
        )
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in r.seconds.items())
    lines.append(f"wrote {outcome.out} in {outcome.seconds:.1f} s ({stages})")
    return lines
