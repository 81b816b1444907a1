"""``slscan track``: a moving scanner's sequence of one-shot captures (or range maps) → the
trajectory and the fused model."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..acquisition.capture_folder import is_capture_folder
from ..registration.pointcloud import PointCloud, RegistrationError
from ..registration.poses import save_poses
from ..registration.tracking import TrackingOptions, TrackingResult, track
from ..triangulate.ply import write_ply
from ..triangulate.rangemap import RangeMap
from .jobs import reconstruct
from .merge import check_output
from .register import require_unique

Progress = Callable[[str, int, int], None]


@dataclass
class TrackOutcome:
    result: TrackingResult
    names: list[str]
    out: Path
    trajectory: Path | None
    seconds: float


def load_frames(
    inputs: list[str | Path], rig: str | Path | None = None, progress: Progress | None = None
) -> tuple[list[PointCloud], list[str]]:
    """Each input a capture folder (decoded and triangulated) or a range-map ``.npz``, in
    the order given (the order of capture)."""
    clouds, names = [], []
    for k, item in enumerate(map(Path, inputs)):
        if item.is_dir():
            if not is_capture_folder(item):
                raise RegistrationError(f"{item} is a folder but not a capture folder")
            rangemap = reconstruct(item, rig)[0]
        elif item.suffix.lower() == ".npz":
            rangemap = RangeMap.load_npz(item)
        else:
            raise RegistrationError(f"{item}: frames are capture folders or range-map .npz files")
        if rangemap.count < 100:
            raise RegistrationError(f"{item}: only {rangemap.count} points: nothing to track")
        name = item.name
        clouds.append(PointCloud.from_rangemap(rangemap, name=name))
        names.append(name)
        if progress:
            progress("decode + triangulate", k + 1, len(inputs))
    require_unique(names, "frame")
    return clouds, names


def track_files(
    inputs: list[str | Path],
    out: str | Path,
    trajectory: str | Path | None = None,
    rig: str | Path | None = None,
    options: TrackingOptions | None = None,
    progress: Progress | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> TrackOutcome:
    """Track the frames, write the fused model (PLY points with normals, ``confidence`` and
    ``views``) and, if asked, the trajectory (poses.json: each frame into frame 0's frame)."""
    out = check_output(out)
    if trajectory is not None and Path(trajectory).suffix.lower() != ".json":
        raise RegistrationError(f"--trajectory-out {trajectory}: the poses are written as JSON")
    if len(inputs) < 2:
        raise RegistrationError("give at least two frames to track")
    clouds, names = load_frames(inputs, rig, progress)
    t0 = time.perf_counter()
    result = track(clouds, options, progress)
    model = result.model
    write_ply(
        out,
        model.points,
        model.normals,
        model.colors,
        {"confidence": model.weights, "views": model.views.astype("float32")},
    )
    if trajectory is not None:
        edges = [
            {"frame": n, "fitness": round(f, 4), "point_to_plane_rmse": round(r, 6)}
            for n, f, r in zip(names, result.fitness, result.rmse, strict=True)
        ]
        save_poses(
            trajectory,
            dict(zip(names, result.poses, strict=True)),
            names[0],
            {"source": f"slscan track ({result.mode})", "frames": edges},
        )
    return TrackOutcome(
        result, names, out, Path(trajectory) if trajectory else None, time.perf_counter() - t0
    )
