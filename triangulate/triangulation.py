"""Triangulation of camera pixels with their projector coordinates.

* ray–ray, reprojection-optimal (:func:`triangulate_optimal`, the default): the point that
  minimises the reprojection error in both devices, the projector's coordinates weighted by
  the decoder's ``sigma_u``, ``sigma_v`` (the camera's pixel centre is exact, so the point lies
  on its ray); the fit's curvature gives each point's uncertainty along the ray.
* ray–ray midpoint (:func:`triangulate_ray_ray`): the midpoint of the rays' common
  perpendicular (exact when the rays meet, as with exact correspondences; not optimal when
  they do not, since it weighs both rays equally in millimetres, not in pixels).
* ray–plane: projector column ``u`` only. Without projector distortion a column is a plane
  through the projector centre and the point is solved in closed form; with distortion the
  depth along the camera ray is refined by Newton steps so that the point projects exactly to
  column ``u``.

Lens distortion of both devices is honoured (pixels are undistorted exactly, see
:mod:`slscan.triangulate.lens`).
"""

from __future__ import annotations

import numpy as np

from ..compiled import kernel, use_compiled
from ..errors import SlscanError
from .lens import cached_camera_rays, camera_rays, pixels_to_normalized, project
from .rig import Rig

# the compiled triangulation (the same points, several times faster); NumPy where None
_kernel = kernel("triangulate.triangulation_kernel", "optimal_points")


class TriangulationError(SlscanError):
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


def _rays(
    rig: Rig, u: np.ndarray, v: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid mask, the camera rays (N, 3, unit) and the projector's undistorted
    normalised coordinates (N, 2) of the valid pixels: the lens models' costly part, done
    once."""
    mask = mask & np.isfinite(u) & np.isfinite(v)
    _check(rig, u, mask)
    d_cam = camera_rays(rig.camera)[mask]
    uv = np.stack([u[mask], v[mask]], axis=-1).astype(np.float64)
    return mask, d_cam, pixels_to_normalized(uv, rig.projector)


def triangulate_ray_ray(rig: Rig, u: np.ndarray, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Points (camera frame, mm, ``H×W×3``, NaN where invalid) from projector ``u`` and ``v``."""
    mask, d_cam, xy = _rays(rig, u, v, mask)
    return _scatter(_midpoints(rig, d_cam, xy), mask)


def _midpoints(rig: Rig, d_cam: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Midpoints of the common perpendiculars of camera rays and projector rays (N, 3)."""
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
    return pts


def triangulate_optimal(
    rig: Rig,
    u: np.ndarray,
    v: np.ndarray,
    mask: np.ndarray,
    sigma_u: np.ndarray | None = None,
    sigma_v: np.ndarray | None = None,
    iterations: int = 4,
    sigma_floor: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection-optimal ray–ray triangulation with per-point uncertainty.

    The maximum-likelihood point given both devices' measurements. The camera coordinate is
    the pixel centre, exact (decoders measure at pixel centres), so the camera's reprojection
    error is zero on its ray and the optimum is the point ``X = s·d`` on the pixel's ray that
    minimises the projector's σ-weighted reprojection error
    ``(π_u(X) − u)²/σ_u² + (π_v(X) − v)²/σ_v²``. Solved by Gauss–Newton in ``s`` from the
    midpoint, in the projector's undistorted normalised coordinates scaled by its focal
    lengths (pixels up to the lens distortion's local scale), so that the minimum is the exact
    intersection whenever the rays meet, distortion or not. Unlike the midpoint, which weighs
    both rays equally in millimetres, a noisy row coordinate cannot pull the point off the
    camera pixel's ray.

    Args:
        u, v, mask: ``H×W`` projector coordinates and validity.
        sigma_u, sigma_v: ``H×W`` standard deviations of u and v, projector pixels (the
            decoder's prediction); None weighs both axes equally at 1 px (the uncertainty is
            then relative, not calibrated).
        sigma_floor: added in quadrature to the decoder's σ (projector px): the error a
            decoder does not model (edge interpolation, projector pixel structure). Without
            it, an over-confident σ on one axis pulls the point: sub-pixel Gray code through
            an ideal pixelated projector triangulates 2× worse than the midpoint (σ floor
            0.02 px: within 2 % of it; phase shift unaffected).

    Returns:
        points ``H×W×3`` (camera frame, mm, NaN where invalid) and the standard deviation of
        each point along its camera ray, ``H×W`` mm (NaN where invalid).
    """
    if use_compiled(_kernel):
        return _optimal_compiled(rig, u, v, mask, sigma_u, sigma_v, iterations, sigma_floor)
    mask, d, target = _rays(rig, u, v, mask)
    s = np.einsum("ij,ij->i", _midpoints(rig, d, target), d)

    def weight(sig: np.ndarray | None, focal: float) -> np.ndarray:
        if sig is None:
            return np.full(len(s), focal)
        q = np.asarray(sig, dtype=np.float64)[mask]
        q = np.sqrt(q * q + sigma_floor**2)
        return focal / np.where(np.isfinite(q) & (q > 0), q, 1.0)

    wx, wy = weight(sigma_u, rig.projector.fx), weight(sigma_v, rig.projector.fy)
    # The ray in the projector frame: P(s) = s·a + t; normalised x = P0/P2, y = P1/P2.
    a = d @ rig.R.T
    t = rig.t
    cx = a[:, 0] * t[2] - a[:, 2] * t[0]  # numerators of dx/ds and dy/ds
    cy = a[:, 1] * t[2] - a[:, 2] * t[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(iterations):
            den = a[:, 2] * s + t[2]
            rx = wx * ((a[:, 0] * s + t[0]) / den - target[:, 0])
            ry = wy * ((a[:, 1] * s + t[1]) / den - target[:, 1])
            jx, jy = wx * cx / den**2, wy * cy / den**2
            s = s - (jx * rx + jy * ry) / (jx * jx + jy * jy)
        den = a[:, 2] * s + t[2]
        sigma = 1.0 / np.sqrt((wx * cx / den**2) ** 2 + (wy * cy / den**2) ** 2)
    bad = ~np.isfinite(s) | (s <= 0) | ~np.isfinite(sigma)
    s[bad] = np.nan
    sigma[bad] = np.nan
    sig_map = np.full(mask.shape, np.nan)
    sig_map[mask] = sigma
    return _scatter(s[:, None] * d, mask), sig_map


def _optimal_compiled(
    rig: Rig,
    u: np.ndarray,
    v: np.ndarray,
    mask: np.ndarray,
    sigma_u: np.ndarray | None,
    sigma_v: np.ndarray | None,
    iterations: int,
    sigma_floor: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangulate_optimal` by the compiled kernel (the NumPy code is its reference)."""
    valid = mask & np.isfinite(u) & np.isfinite(v)
    _check(rig, u, valid)
    proj = rig.projector
    has_xy = proj.has_distortion
    xy = np.zeros((1, 1, 2))
    if has_xy:  # the iterative undistortion, for the valid pixels only
        xy = np.zeros((*u.shape, 2))
        uv = np.stack([u[valid], v[valid]], axis=-1).astype(np.float64)
        xy[valid] = pixels_to_normalized(uv, proj)
    has_sigma = sigma_u is not None and sigma_v is not None
    dummy = np.zeros((1, 1), np.float32)
    return _kernel(
        cached_camera_rays(rig.camera), u, v, np.ascontiguousarray(valid),
        sigma_u if has_sigma else dummy, sigma_v if has_sigma else dummy, has_sigma,
        xy, has_xy, np.linalg.inv(proj.K), np.ascontiguousarray(rig.R, dtype=np.float64),
        np.asarray(rig.t, np.float64), np.asarray(rig.projector_center, np.float64),
        np.array([proj.fx, proj.fy], np.float64), iterations, float(sigma_floor),
    )  # fmt: skip


def ray_plane_sigma(
    rig: Rig, u: np.ndarray, mask: np.ndarray, points: np.ndarray, sigma_u: np.ndarray | None
) -> np.ndarray:
    """Standard deviation along the camera ray (mm, ``H×W``) of ray–plane points, from the
    column's: ``|∂X/∂u| σ_u`` by a finite difference of the triangulation."""
    du = 0.05
    shifted = triangulate_ray_plane(rig, u + du, mask)
    derivative = np.linalg.norm(shifted - points, axis=-1) / du
    s = np.ones(u.shape) if sigma_u is None else np.where(np.isfinite(sigma_u), sigma_u, 1.0)
    return np.where(np.all(np.isfinite(points), axis=-1), derivative * s, np.nan)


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
