"""Pose files: slscan's ``poses.json``, MeshLab projects (``.mlp``) and Stanford ``.conf``.

A pose is the 4×4 rigid transform carrying a scan's points into the common frame.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np
from scipy.spatial.transform import Rotation

from ..whole_file import whole_file
from .pointcloud import PointCloud, RegistrationError
from .transforms import rotation_angle

POSES_FORMAT = "slscan-poses-1"


def _atomic_write_text(path: Path, text: str) -> None:
    with whole_file(path) as tmp:
        tmp.write_text(text)


def save_poses(
    path: str | Path,
    poses: dict[str, np.ndarray],
    anchor: str,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write ``poses.json``: ``{"format", "anchor", "poses": {file name: 4×4 row-major}, …}``
    plus any ``extra`` entries (edges with their residuals and overlaps)."""
    data: dict[str, Any] = {
        "format": POSES_FORMAT,
        "anchor": anchor,
        "poses": {name: np.asarray(T, float).round(12).tolist() for name, T in poses.items()},
    }
    data.update(extra or {})
    text = json.dumps(data, indent=1)
    # One matrix row per line: collapse the innermost lists of numbers.
    text = re.sub(
        r"\[\s*([-0-9.eE+,\s]+?)\s*\]", lambda m: "[" + " ".join(m[1].split()) + "]", text
    )
    _atomic_write_text(Path(path), text)


def load_poses(path: str | Path) -> dict[str, np.ndarray]:
    """The ``"poses"`` of a ``poses.json`` (file name → 4×4), or of a Stanford ``.conf``.

    Raises:
        RegistrationError: missing file, malformed JSON, or a pose that is not a rigid 4×4.
    """
    path = Path(path)
    if not path.is_file():
        raise RegistrationError(f"pose file not found: {path}")
    if path.suffix == ".conf":
        return read_stanford_conf(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RegistrationError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("poses"), dict):
        raise RegistrationError(f'{path}: expected an object with a "poses" object')
    out = {}
    for name, value in data["poses"].items():
        try:
            T = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise RegistrationError(f"{path}: pose of {name} is not a 4×4 matrix") from None
        out[name] = check_rigid(T, f"{path}: pose of {name}")
    return out


def check_rigid(T: np.ndarray, where: str) -> np.ndarray:
    """``T`` if it is a finite 4×4 rigid transform (orthonormal rotation, last row 0 0 0 1)."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RegistrationError(f"{where} is not a finite 4×4 matrix")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-4
        or np.linalg.det(R) < 0
        or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9
    ):
        raise RegistrationError(f"{where} is not a rigid transform (rotation and translation)")
    return T


def read_stanford_conf(path: str | Path) -> dict[str, np.ndarray]:
    """Poses of a Stanford 3D Scanning Repository ``.conf`` (``bmesh FILE tx ty tz qx qy qz
    qw``), as transforms carrying each scan into the common frame: ``p_w = R(q)ᵀ p + t`` with
    q in (x, y, z, w) order — the convention that makes the scans overlap (the obvious
    ``R(q) p + t`` leaves them centimetres apart)."""
    poses = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) == 9 and parts[0] == "bmesh":
            t = np.array([float(x) for x in parts[2:5]])
            q = np.array([float(x) for x in parts[5:9]])
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(q).as_matrix().T
            T[:3, 3] = t
            poses[parts[1]] = T
    if not poses:
        raise RegistrationError(f"{path}: no 'bmesh FILE tx ty tz qx qy qz qw' lines")
    return poses


def load_stanford_scans(
    folder: str | Path, scale: float = 1.0
) -> tuple[dict[str, PointCloud], dict[str, np.ndarray]]:
    """Every scan of a Stanford ``.conf`` folder (``bun.conf`` and its PLYs) and its pose, keyed
    by file stem, lengths multiplied by ``scale`` (1000: the bunny's metres to mm)."""
    folder = Path(folder)
    confs = sorted(folder.glob("*.conf"))
    if not confs:
        raise RegistrationError(f"{folder}: no Stanford .conf file")
    clouds, poses = {}, {}
    for name, T in read_stanford_conf(confs[0]).items():
        cloud = PointCloud.from_ply(folder / name)
        cloud.points *= scale
        cloud.spacing *= scale
        T = T.copy()
        T[:3, 3] *= scale
        clouds[Path(name).stem] = cloud
        poses[Path(name).stem] = T
    return clouds, poses


def save_meshlab_project(path: str | Path, poses: dict[str, np.ndarray]) -> None:
    """A MeshLab project (``.mlp``) that opens each scan file (named relative to the project's
    folder) with its pose, so the aligned scans can be inspected in MeshLab."""
    path = Path(path)
    lines = ["<!DOCTYPE MeshLabDocument>", "<MeshLabProject>", " <MeshGroup>"]
    for name, T in poses.items():
        label = Path(name).name
        lines.append(f"  <MLMesh label={quoteattr(label)} filename={quoteattr(name)}>")
        rows = " ".join(f"{v:.12g}" for v in np.asarray(T, float).ravel())
        lines.append(f"   <MLMatrix44>\n{rows} \n</MLMatrix44>")
        lines.append("  </MLMesh>")
    lines += [" </MeshGroup>", " <RasterGroup/>", "</MeshLabProject>"]
    _atomic_write_text(path, "\n".join(lines) + "\n")


def relative_pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and translation (length unit) of ``T_est⁻¹ T_ref``."""
    D = np.linalg.inv(T_est) @ T_ref
    angle = math.degrees(rotation_angle(D[:3, :3]))
    return angle, float(np.linalg.norm(D[:3, 3]))
