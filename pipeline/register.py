"""``slscan register``: align scans (PLY or range-map .npz) into one frame, write poses.json and
a MeshLab project."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..registration.icp import ICPOptions
from ..registration.multiview import MultiviewOptions, MultiviewResult, chain_poses, register_all
from ..registration.pointcloud import PointCloud, RegistrationError, spacing_outliers
from ..registration.poses import load_poses, save_meshlab_project, save_poses
from ..registration.transforms import fit_rigid
from ..triangulate.ply import write_ply


@dataclass
class RegisterOutcome:
    result: MultiviewResult
    clouds: list[PointCloud]
    names: list[str]
    poses_path: Path
    project_path: Path | None
    warnings: list[str]


def require_unique(names: list[str], what: str) -> None:
    """Poses, scans and frames are keyed by name: refuse duplicates, naming them."""
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RegistrationError(f"{what} names must be unique: {', '.join(dup)}")


def load_scans(paths: list[str | Path]) -> list[PointCloud]:
    """Read every scan; names must be unique (poses are keyed by file name)."""
    if len(paths) < 2:
        raise RegistrationError("give at least two scans to register")
    require_unique([Path(p).name for p in paths], "scan file (poses are keyed by them)")
    clouds = [PointCloud.load(p) for p in paths]
    for c in clouds:
        c.require(100, "registration")
    return clouds


def unit_warnings(clouds: list[PointCloud]) -> list[str]:
    """Scans whose point spacing is 20× off the median, with what that means here."""
    return [f"{w} (registration is rigid: it cannot fix a scale)" for w in spacing_outliers(clouds)]


def initial_poses_from_file(path: str | Path, names: list[str]) -> list[np.ndarray]:
    poses = load_poses(path)
    missing = [n for n in names if n not in poses]
    if missing:
        raise RegistrationError(f"{path} has no pose for {', '.join(missing)}")
    return [poses[n] for n in names]


def initial_poses_from_pairs(path: str | Path, names: list[str], anchor: int) -> list[np.ndarray]:
    """Poses from picked point pairs (as in MeshLab's manual alignment): ``{"pairs": [{"source":
    FILE, "target": FILE, "points": [[[xs, ys, zs], [xt, yt, zt]], …]}]}``, at least three
    pairs of points per scan pair; scans are chained from the anchor."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        entries = data["pairs"]
        links = []
        for k, e in enumerate(entries):
            pts = np.asarray(e["points"], dtype=float)
            if pts.ndim != 3 or pts.shape[1:] != (2, 3) or len(pts) < 3:
                raise RegistrationError(
                    f"{path}: pairs[{k}].points needs at least three [[x, y, z], [x, y, z]] "
                    "point pairs (source point, then target point)"
                )
            for key in ("source", "target"):
                if e[key] not in names:
                    raise RegistrationError(f"{path}: pairs[{k}].{key} {e[key]!r} is not a scan")
            T, _ = fit_rigid(pts[:, 0], pts[:, 1])
            links.append((names.index(e["source"]), names.index(e["target"]), T))
    except FileNotFoundError:
        raise RegistrationError(f"pairs file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, RegistrationError):
            raise
        raise RegistrationError(
            f'{path}: expected {{"pairs": [{{"source", "target", "points"}}]}} ({exc})'
        ) from None
    poses, unconnected = chain_poses(len(names), links, anchor)
    if unconnected:
        missing = ", ".join(names[i] for i in unconnected)
        raise RegistrationError(f"{path}: no picked pairs connect {missing}")
    return poses


def register_scans(
    paths: list[str | Path],
    out: str | Path,
    init: str | Path | None = None,
    pairs: str | Path | None = None,
    anchor: str | None = None,
    icp_options: ICPOptions | None = None,
    strategy: str = "pose-graph",
    coarse: str = "ransac",
    meshlab: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> RegisterOutcome:
    """Register the scans at ``paths`` and write ``out`` (poses.json) and, with ``meshlab``,
    a MeshLab project beside it (``.mlp``; range maps get a PLY copy there to open)."""
    out = Path(out)
    if out.suffix.lower() != ".json":
        raise RegistrationError(f"--out {out}: the poses are written as JSON (poses.json)")
    if not out.parent.is_dir():
        raise RegistrationError(f"--out {out}: folder {out.parent} does not exist")
    if init is not None and pairs is not None:
        raise RegistrationError("give --init or --pairs, not both")
    clouds = load_scans(paths)
    names = [c.name for c in clouds]
    a = 0
    if anchor is not None:
        if anchor not in names:
            raise RegistrationError(
                f"--anchor {anchor} is not one of the scans ({', '.join(names)})"
            )
        a = names.index(anchor)
    warnings = unit_warnings(clouds)
    warnings += [
        f"{c.name} has no normals: estimated from its 12 nearest neighbours, oriented towards "
        "the origin (the sensor of a scan in its own frame)"
        for c in clouds
        if c.normals is None
    ]
    for w in warnings:
        log(f"warning: {w}")
    start = None
    if init is not None:
        start = initial_poses_from_file(init, names)
    elif pairs is not None:
        start = initial_poses_from_pairs(pairs, names, a)
    options = MultiviewOptions(strategy=strategy, coarse=coarse)
    if icp_options is not None:
        options = MultiviewOptions(strategy=strategy, coarse=coarse, icp=icp_options)
    result = register_all(clouds, start, a, options, progress)
    poses = {n: T for n, T in zip(names, result.poses, strict=True)}
    edges = [
        {
            "source": names[e.source],
            "target": names[e.target],
            "kept": e.kept,
            "reason": e.reason,
            "fitness": round(e.result.fitness, 4),
            "point_to_plane_rmse": _finite(e.result.point_to_plane_rmse),
            "overlap": _finite(e.overlap),
            "median_residual": _finite(e.residual),
            "unconstrained": e.result.unconstrained,
        }
        for e in result.edges
    ]
    save_poses(out, poses, names[a], {"strategy": strategy, "edges": edges})
    project = None
    if meshlab:
        project = out.with_suffix(".mlp")
        save_meshlab_project(project, _meshlab_files(paths, clouds, project, poses))
    return RegisterOutcome(result, clouds, names, out, project, warnings)


def _finite(x: float) -> float | None:
    return round(float(x), 6) if np.isfinite(x) else None


def _meshlab_files(
    paths: list[str | Path], clouds: list[PointCloud], project: Path, poses: dict
) -> dict[str, np.ndarray]:
    """Project entries: PLY inputs by their path relative to the project; range maps as a
    PLY point cloud written beside the project (MeshLab cannot read .npz)."""
    entries = {}
    for p, c in zip(paths, clouds, strict=True):
        p = Path(p)
        if p.suffix.lower() == ".npz":
            ply = project.parent / f"{p.stem}.ply"
            write_ply(ply, c.points, normals=c.normals, colors=c.colors)
            p = ply
        rel = os.path.relpath(p.resolve(), project.parent.resolve())
        entries[rel] = poses[c.name]
    return entries
