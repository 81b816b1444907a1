"""Triangulation of camera pixels with their projector coordinates.

* ray–ray: camera pixel ray and projector ``(u, v)`` ray; the point is the midpoint of their
  common perpendicular (exact when the rays meet, as with exact correspondences).
* ray–plane: projector column ``u`` only. Without projector distortion a column is a plane
  through the projector centre and the point is solved in closed form; with distortion the
  depth along the camera ray is refined by Newton steps so that the point projects exactly to
  column ``u``.

Lens distortion of both devices is honoured (pixels are undistorted exactly, see
:mod:`slscan.triangulate.lens`).
"""

from __future__ import annotations

import numpy as np

from .lens import camera_rays, pixels_to_normalized, project
from .rig import Rig


class TriangulationError(ValueError):
    """Inputs that cannot be triangulated (wrong shapes, nothing valid, degenerate rig)."""


def _check(rig: Rig, u: np.ndarray, mask: np.ndarray) -> None:
    W, H = rig.camera.size
    if u.shape != (H, W):
        raise TriangulationError(
            f"the correspondence is {u.shape[1]}x{u.shape[0]} but the rig's camera is {W}x{H}; "
            "use the rig file that belongs to this capture"
        )
    if rig.baseline < 1e-6:
        raise TriangulationError("the rig has no baseline (projector centre = camera centre)")
    if not np.any(mask):
        raise TriangulationError("no valid correspondences to triangulate")


def triangulate_ray_ray(rig: Rig, u: np.ndarray, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Points (camera frame, mm, ``H×W×3``, NaN where invalid) from projector ``u`` and ``v``."""
    mask = mask & np.isfinite(u) & np.isfinite(v)
    _check(rig, u, mask)
    d_cam = camera_rays(rig.camera)[mask]
    uv = np.stack([u[mask], v[mask]], axis=-1).astype(np.float64)
    xy = pixels_to_normalized(uv, rig.projector)
    d_proj = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ rig.R  # = (Rᵀ r)ᵀ
    c = rig.projector_center
    # Closest points of X = s·d_cam and X = c + q·d_proj.
    a = np.einsum("ij,ij->i", d_cam, d_cam)
    b = np.einsum("ij,ij->i", d_cam, d_proj)
    e = np.einsum("ij,ij->i", d_proj, d_proj)
    dc = d_cam @ c
    dp = d_proj @ c
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (dc * e - b * dp) / den
        q = (b * dc - a * dp) / den
    pts = 0.5 * (s[:, None] * d_cam + (c + q[:, None] * d_proj))
    bad = ~np.isfinite(s) | (s <= 0) | (den < 1e-12 * a * e)
    pts[bad] = np.nan
    return _scatter(pts, mask)


def triangulate_ray_plane(
    rig: Rig, u: np.ndarray, mask: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """Points (camera frame, mm, ``H×W×3``, NaN where invalid) from projector column ``u``."""
    mask = mask & np.isfinite(u)
    _check(rig, u, mask)
    d_cam = camera_rays(rig.camera)[mask]
    col = u[mask].astype(np.float64)
    proj = rig.projector
    # Plane of column u in the projector frame, exact without distortion and skew: the points
    # with fx·x/z + cx = u, normal n_p = (fx, 0, cx - u). Newton below handles the rest.
    n_p = np.stack([np.full_like(col, proj.fx), np.zeros_like(col), proj.cx - col], axis=-1)
    # In the camera frame: n_p·(R X + t) = 0  →  (Rᵀ n_p)·X = -n_p·t.
    n_c = n_p @ rig.R
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -(n_p @ rig.t) / np.einsum("ij,ij->i", n_c, d_cam)
    if proj.has_distortion or proj.K[0, 1] != 0:
        s = _refine_depth(rig, d_cam, col, s, iterations)
    s[~np.isfinite(s) | (s <= 0)] = np.nan
    return _scatter(s[:, None] * d_cam, mask)


def _refine_depth(
    rig: Rig, d_cam: np.ndarray, col: np.ndarray, s: np.ndarray, iterations: int
) -> np.ndarray:
    """Newton on the ray parameter s so that project(s·d) has column ``col`` (with distortion)."""
    for _ in range(iterations):
        h = np.maximum(np.abs(s) * 1e-6, 1e-6)
        f0 = _column(rig, s[:, None] * d_cam) - col
        f1 = _column(rig, (s + h)[:, None] * d_cam) - col
        with np.errstate(divide="ignore", invalid="ignore"):
            step = f0 * h / (f1 - f0)
        s = s - np.where(np.isfinite(step), step, 0)
        if np.nanmax(np.abs(f0), initial=0) < 1e-9:
            break
    return s


def _column(rig: Rig, points: np.ndarray) -> np.ndarray:
    return project(points @ rig.R.T + rig.t, rig.projector)[:, 0]


def _scatter(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = np.full((*mask.shape, 3), np.nan)
    out[mask] = values
    return out
