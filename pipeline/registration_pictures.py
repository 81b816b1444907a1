"""Pictures of a multi-view registration: each scan coloured by its distance to the others."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..registration.pointcloud import PointCloud, voxel_downsample
from ..registration.transforms import apply
from .pictures import save_map


def residual_maps(
    clouds: list[PointCloud], poses: list[np.ndarray], gate: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per scan, the distance of each of its points to the nearest point of every other scan
    at the registered poses (NaN beyond ``gate``: no overlap there), laid out on the scan's
    grid where it has one, else projected orthographically on its two principal axes.

    Returns ``(values, mask)`` images, one per scan.
    """
    world = [apply(T, c.points) for c, T in zip(clouds, poses, strict=True)]
    others_small = [
        apply(T, voxel_downsample(c, c.spacing).points) for c, T in zip(clouds, poses, strict=True)
    ]
    out = []
    for i, c in enumerate(clouds):
        rest = np.concatenate([p for j, p in enumerate(others_small) if j != i])
        d, _ = cKDTree(rest).query(world[i], distance_upper_bound=gate)
        d = np.where(np.isfinite(d), d, np.nan)
        out.append(_layout(c, d))
    return out


def _layout(cloud: PointCloud, values: np.ndarray, max_side: int = 800) -> tuple:
    if cloud.pixels is not None and cloud.grid_shape is not None:
        img = np.full(cloud.grid_shape, np.nan)
        img[cloud.pixels[:, 0], cloud.pixels[:, 1]] = values
        return img, np.isfinite(img)
    centred = cloud.points - cloud.points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 20000)], full_matrices=False)
    uv = centred @ vt[:2].T
    lo = uv.min(axis=0)
    size = max(2 * cloud.spacing, float(np.max(np.ptp(uv, axis=0))) / max_side)
    ij = np.floor((uv - lo) / size).astype(int)
    shape = tuple(ij.max(axis=0)[::-1] + 1)
    img = np.full(shape, np.nan)
    img[ij[:, 1], ij[:, 0]] = values
    return img, np.isfinite(img)


def save_registration_pictures(
    folder: str | Path,
    clouds: list[PointCloud],
    poses: list[np.ndarray],
    unit: str,
) -> list[Path]:
    """``residual_NAME.png`` per scan: its distance to the other scans (0 to 4 spacings;
    blank where no other scan covers it)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    spacing = float(np.median([c.spacing for c in clouds]))
    written = []
    for c, (img, mask) in zip(clouds, residual_maps(clouds, poses, 4 * spacing), strict=True):
        path = folder / f"residual_{Path(c.name).stem}.png"
        save_map(path, img, mask, f"{c.name}: distance to the other scans", unit, 0, 2 * spacing)
        written.append(path)
    return written
