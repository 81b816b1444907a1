"""OpenCV's pinhole + Brown–Conrady lens model, vectorised over points.

Normalised coordinates are ``(X/Z, Y/Z)`` before distortion; pixels are ``K @ distort(x, y)``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from .rig import Device


def distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply (k1, k2, p1, p2, k3) distortion to normalised coordinates of shape (..., 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort(xy_distorted: np.ndarray, dist: np.ndarray, iterations: int = 30) -> np.ndarray:
    """Invert :func:`distort` by Gauss–Newton on each point (converges to ~1e-12 for the
    distortion of real lenses; OpenCV's fixed-point ``undistortPoints`` stops near 1e-6).

    Args:
        xy_distorted: distorted normalised coordinates, shape (..., 2).
    """
    if not np.any(dist):
        return np.array(xy_distorted, dtype=np.float64, copy=True)
    target = np.asarray(xy_distorted, dtype=np.float64)
    xy = target.copy()
    eps = 1e-7
    ex, ey = np.array([eps, 0.0]), np.array([0.0, eps])
    for _ in range(iterations):
        residual = distort(xy, dist) - target
        if np.nanmax(np.abs(residual), initial=0.0) < 1e-14:
            break
        # 2×2 Jacobian by central differences (the model is cheap; this keeps it exact to
        # the model whatever coefficients are used).
        jx = (distort(xy + ex, dist) - distort(xy - ex, dist)) / (2 * eps)
        jy = (distort(xy + ey, dist) - distort(xy - ey, dist)) / (2 * eps)
        a, b, c, d = jx[..., 0], jy[..., 0], jx[..., 1], jy[..., 1]
        det = a * d - b * c
        dx = (d * residual[..., 0] - b * residual[..., 1]) / det
        dy = (-c * residual[..., 0] + a * residual[..., 1]) / det
        xy[..., 0] -= dx
        xy[..., 1] -= dy
    return xy


def pixels_to_normalized(pixels: np.ndarray, device: Device) -> np.ndarray:
    """Undistorted normalised coordinates of pixel positions, shape (..., 2) → (..., 2)."""
    K = device.K
    p = np.asarray(pixels, dtype=np.float64)
    y = (p[..., 1] - K[1, 2]) / K[1, 1]
    x = (p[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return undistort(np.stack([x, y], axis=-1), device.dist)


def normalized_to_pixels(xy: np.ndarray, device: Device) -> np.ndarray:
    """Pixels of undistorted normalised coordinates (applies the lens distortion)."""
    xy = np.asarray(xy, dtype=np.float64)
    xd = distort(xy, device.dist) if device.has_distortion else xy
    K = device.K
    u = K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2]
    v = K[1, 1] * xd[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def project(points: np.ndarray, device: Device) -> np.ndarray:
    """Pixels of 3-D points given in the device frame, shape (..., 3) → (..., 2); NaN behind it."""
    P = np.asarray(points, dtype=np.float64)
    z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = P[..., :2] / np.where(z > 0, z, np.nan)[..., None]
    return normalized_to_pixels(xy, device)


def pixel_grid(width: int, height: int) -> np.ndarray:
    """Pixel-centre coordinates (x, y) of an image, shape (height, width, 2)."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([xs, ys], axis=-1)


def camera_rays(device: Device) -> np.ndarray:
    """Unit ray directions through every pixel centre, camera frame, shape (H, W, 3)."""
    xy = pixels_to_normalized(pixel_grid(*device.size), device)
    d = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


_RAY_CACHE: dict[tuple, np.ndarray] = {}
_keep_rays = True  # (False within camera_rays_not_kept)


def cached_camera_rays(device: Device) -> np.ndarray:
    """:func:`camera_rays`, kept for the last few devices (the iterative undistortion of a
    lens costs far more than the triangulation itself). Read-only."""
    key = (device.size, device.K.tobytes(), np.asarray(device.dist, np.float64).tobytes())
    rays = _RAY_CACHE.get(key)
    if rays is None:
        rays = camera_rays(device)
        rays.setflags(write=False)
        if not _keep_rays:
            return rays
        if len(_RAY_CACHE) >= 4:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = rays
    return rays


@contextmanager
def camera_rays_not_kept() -> Iterator[None]:
    """Within it, :func:`cached_camera_rays` computes rays it has not kept and keeps none:
    for a program that triangulates once (a 12-megapixel camera's rays, 295 MB, then go
    as soon as the triangulation is done)."""
    global _keep_rays
    before, _keep_rays = _keep_rays, False
    try:
        yield
    finally:
        _keep_rays = before
