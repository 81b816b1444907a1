"""Projector coordinates of board corners: the projector sees the board as an inverse camera,
so each corner seen by the camera needs its position in the projector image.

The decoder gives projector ``(u, v)`` per camera pixel. Around each corner the board is a
plane, so camera pixels map to projector pixels by a homography; fitting one robustly (RANSAC,
then least squares on the inliers) to the decoded pixels in a window around the corner and
applying it to the corner's sub-pixel camera position gives a sub-pixel projector corner that
no single noisy or wrongly decoded pixel can move.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ProjectorCorners:
    """Projector positions of camera corners.

    Attributes:
        pixels: (N, 2) projector (u, v), NaN where no reliable fit was possible.
        residual: (N,) RMS residual of the local fit's inliers, projector pixels (NaN where
            none).
        inlier_fraction: (N,) share of the window's decoded pixels the fit kept.
    """

    pixels: np.ndarray
    residual: np.ndarray
    inlier_fraction: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.pixels), axis=1)


def corner_spacing(pixels: np.ndarray) -> float:
    """Median distance from each corner to its nearest neighbour, pixels."""
    from scipy.spatial import cKDTree

    if len(pixels) < 2:
        return float("nan")
    d, _ = cKDTree(pixels).query(pixels, k=2)
    return float(np.median(d[:, 1]))


def fit_projector_corners(
    u: np.ndarray,
    v: np.ndarray,
    mask: np.ndarray,
    corners: np.ndarray,
    half_window: int,
    ransac_threshold: float = 1.0,
    min_inlier_fraction: float = 0.5,
) -> ProjectorCorners:
    """Fit a local homography camera → projector around each corner.

    Args:
        u, v: ``H×W`` decoded projector coordinates (NaN where invalid); mask: ``H×W`` bool.
        corners: (N, 2) camera corner positions (x, y), pixels.
        half_window: the window is ``(2·half_window + 1)²`` camera pixels around the corner.
        ransac_threshold: inlier distance in projector pixels.
        min_inlier_fraction: a corner whose window has fewer decoded inliers than this share
            of its pixels (occluded, outside the projector image, badly decoded) gets NaN.
    """
    H, W = mask.shape
    good = mask & np.isfinite(u) & np.isfinite(v)
    out = np.full((len(corners), 2), np.nan)
    residual = np.full(len(corners), np.nan)
    fraction = np.zeros(len(corners))
    offsets = np.arange(-half_window, half_window + 1)
    area = len(offsets) ** 2
    for i, (cx, cy) in enumerate(np.asarray(corners, dtype=np.float64)):
        xi, yi = round(cx), round(cy)
        xs, ys = xi + offsets, yi + offsets
        xs, ys = xs[(xs >= 0) & (xs < W)], ys[(ys >= 0) & (ys < H)]
        if len(xs) < 3 or len(ys) < 3:
            continue
        win = good[np.ix_(ys, xs)]
        if win.sum() < max(12, min_inlier_fraction * area):
            continue
        gy, gx = np.meshgrid(ys, xs, indexing="ij")
        # Coordinates relative to the corner keep the homography well conditioned.
        src = np.stack([gx[win] - cx, gy[win] - cy], axis=-1)
        dst = np.stack([u[np.ix_(ys, xs)][win], v[np.ix_(ys, xs)][win]], axis=-1)
        centre = np.median(dst, axis=0)
        dst_c = dst - centre
        Hm, inl = cv2.findHomography(
            src.astype(np.float64), dst_c, cv2.RANSAC, ransac_threshold, maxIters=500
        )
        if Hm is None:
            continue
        inl = inl.ravel().astype(bool)
        if inl.sum() < max(12, min_inlier_fraction * area):
            continue
        Hm, _ = cv2.findHomography(src[inl], dst_c[inl], 0)
        if Hm is None:
            continue
        mapped = cv2.perspectiveTransform(src[inl].reshape(-1, 1, 2), Hm).reshape(-1, 2)
        residual[i] = float(np.sqrt(np.mean(np.sum((mapped - dst_c[inl]) ** 2, axis=1))))
        p = Hm @ np.array([0.0, 0.0, 1.0])
        out[i] = p[:2] / p[2] + centre
        fraction[i] = inl.sum() / win.sum()
    return ProjectorCorners(out, residual, fraction)
