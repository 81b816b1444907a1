"""Joint refinement of a projector-camera calibration (a small bundle adjustment), and the
projector's initial estimate that it starts from.

Why not OpenCV's ``calibrateCamera`` for the projector: its closed-form start assumes the
principal point at the image centre, and a projector's is usually near or beyond the bottom
edge; from some sets of board poses it then converges to a wrong minimum (a principal point
hundreds of pixels off, k1 ≈ −1), and with an initial guess it refuses principal points
outside the image altogether. Here the camera's board poses place every corner in 3-D, so
the projector's full projection matrix follows linearly (DLT over all views, non-planar) and is
decomposed into intrinsics and extrinsics; then all parameters are refined together by
Levenberg–Marquardt with a Jacobian by grouped central differences (the views' pose
parameters are perturbed together: their residuals are disjoint).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..errors import SlscanError

# Which of OpenCV's (k1, k2, p1, p2, k3) each distortion model estimates.
FREE_DISTORTION = {
    "none": (),
    "k1": (0,),
    "k1k2": (0, 1),
    "k1k2p": (0, 1, 2, 3),
    "full": (0, 1, 2, 3, 4),
}


@dataclass
class BundleView:
    """One view's data: board corners (N, 3) mm, camera pixels (N, 2), projector pixels (M, 2)
    of the corners ``projector_index`` (M,)."""

    object_points: np.ndarray
    camera_points: np.ndarray
    projector_points: np.ndarray
    projector_index: np.ndarray


@dataclass
class BundleResult:
    """Refined parameters: intrinsics ``K``, ``dist`` (5) of both devices, projector
    extrinsics ``R``, ``t`` (X_proj = R X_cam + t) and each view's board pose (rvec, tvec)."""

    Kc: np.ndarray
    dc: np.ndarray
    Kp: np.ndarray
    dp: np.ndarray
    R: np.ndarray
    t: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    std: dict[str, np.ndarray] | None = None


def _std_from_jacobian(
    J: np.ndarray, sigma: float, n_int: int, free: tuple[int, ...], refine_camera: bool
) -> dict[str, np.ndarray]:
    """One-sigma standard deviations of the parameters: ``σ²(JᵀJ)⁻¹`` with ``σ`` the
    residual standard deviation, px. Keys: ``camera`` and ``projector`` (fx, fy, cx, cy, then
    the estimated distortion terms), ``rotation_deg`` (3), ``translation_mm`` (3)."""
    cov = np.linalg.pinv(J.T @ J) * sigma**2
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    names = ["fx", "fy", "cx", "cy"] + [("k1", "k2", "p1", "p2", "k3")[i] for i in free]
    out: dict[str, np.ndarray] = {"names": np.array(names)}
    offset = 0
    if refine_camera:
        out["camera"] = sd[:n_int]
        offset = n_int
    out["projector"] = sd[offset : offset + n_int]
    ext = sd[offset + n_int : offset + n_int + 6]
    out["rotation_deg"] = np.degrees(ext[:3])
    out["translation_mm"] = ext[3:]
    return out


def projector_from_dlt(points_cam: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, ...]:
    """Projector ``K``, ``R``, ``t`` from 3-D points in the camera frame (non-coplanar: the
    corners of several board poses) and their projector pixels, by the normalised DLT.

    Raises:
        ValueError: fewer than 6 points or a degenerate (coplanar) set.
    """
    if len(points_cam) < 6:
        raise SlscanError("the projector DLT needs at least 6 corners")
    # Hartley normalisation of both point sets.
    mx, mu = points_cam.mean(axis=0), pixels.mean(axis=0)
    sx = np.sqrt(3) / np.mean(np.linalg.norm(points_cam - mx, axis=1))
    su = np.sqrt(2) / np.mean(np.linalg.norm(pixels - mu, axis=1))
    X = (points_cam - mx) * sx
    x = (pixels - mu) * su
    n = len(X)
    Xh = np.hstack([X, np.ones((n, 1))])
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -x[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -x[:, 1:2] * Xh
    _, sing, vt = np.linalg.svd(A)
    if sing[-2] < 1e-9 * sing[0]:
        raise SlscanError("the projector DLT is degenerate (all corners coplanar?)")
    Pn = vt[-1].reshape(3, 4)
    T2 = np.array([[su, 0, -su * mu[0]], [0, su, -su * mu[1]], [0, 0, 1]])
    T3 = np.diag([sx, sx, sx, 1.0])
    T3[:3, 3] = -sx * mx
    P = np.linalg.inv(T2) @ Pn @ T3
    if np.median(P[2] @ np.hstack([points_cam, np.ones((n, 1))]).T) < 0:
        P = -P  # points in front of the projector
    K, R, c, *_ = cv2.decomposeProjectionMatrix(P)
    K = K / K[2, 2]
    # decomposeProjectionMatrix may return negative focal lengths with a flipped R.
    flip = np.diag(np.sign(np.diag(K)))
    K, R = K @ flip, flip @ R
    if np.linalg.det(R) < 0:
        R = -R
    center = (c[:3] / c[3]).ravel()
    K[0, 1] = 0.0  # OpenCV's model has no skew
    return K, R, -R @ center


def _pack(K: np.ndarray, dist: np.ndarray, free: tuple[int, ...]) -> np.ndarray:
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dist[list(free)]])


def _unpack(p: np.ndarray, free: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
    dist = np.zeros(5)
    dist[list(free)] = p[4 : 4 + len(free)]
    return K, dist


def refine(
    views: list[BundleView],
    start: BundleResult,
    distortion: str,
    refine_camera: bool = True,
    noise: float | None = None,
):
    """Minimise the reprojection error of all corners in both devices over all parameters
    (with ``refine_camera`` False the camera's intrinsics and the board poses stay fixed).

    Returns the refined :class:`BundleResult` with the parameters' standard deviations in
    ``std``; with ``noise`` (px), instead only the standard deviations that corner noise of
    that size would give at ``start`` (for planning views), as a dict."""
    free = FREE_DISTORTION[distortion]
    n_int = 4 + len(free)
    cam0 = _pack(start.Kc, start.dc, free)
    proj0 = _pack(start.Kp, start.dp, free)
    ext0 = np.concatenate([cv2.Rodrigues(start.R)[0].ravel(), start.t])
    poses0 = np.concatenate(
        [
            np.concatenate([r.ravel(), t.ravel()])
            for r, t in zip(start.rvecs, start.tvecs, strict=True)
        ]
    )
    fixed_cam = np.concatenate([cam0, poses0])

    def split(x: np.ndarray):
        if refine_camera:
            cam, proj, ext, poses = (
                x[:n_int],
                x[n_int : 2 * n_int],
                x[2 * n_int : 2 * n_int + 6],
                x[2 * n_int + 6 :],
            )
        else:
            cam, poses = fixed_cam[:n_int], fixed_cam[n_int:]
            proj, ext = x[:n_int], x[n_int:]
        return cam, proj, ext, poses.reshape(-1, 6)

    def residuals(x: np.ndarray) -> np.ndarray:
        cam, proj, ext, poses = split(x)
        Kc, dc = _unpack(cam, free)
        Kp, dp = _unpack(proj, free)
        Rx = cv2.Rodrigues(ext[:3])[0]
        out = []
        for v, pose in zip(views, poses, strict=True):
            Rb = cv2.Rodrigues(pose[:3])[0]
            pc, _ = cv2.projectPoints(v.object_points, pose[:3], pose[3:], Kc, dc)
            out.append((pc.reshape(-1, 2) - v.camera_points).ravel())
            obj = v.object_points[v.projector_index]
            rp = cv2.Rodrigues(Rx @ Rb)[0]
            tp = Rx @ pose[3:] + ext[3:]
            pp, _ = cv2.projectPoints(obj, rp, tp, Kp, dp)
            out.append((pp.reshape(-1, 2) - v.projector_points).ravel())
        return np.concatenate(out)

    x0 = (
        np.concatenate([cam0, proj0, ext0, poses0])
        if refine_camera
        else np.concatenate([proj0, ext0])
    )
    pattern = _sparsity(views, n_int, refine_camera)
    groups = _column_groups(len(views), n_int, refine_camera)

    def jacobian(x: np.ndarray) -> np.ndarray:
        """Central differences, perturbing at once the columns whose residuals are disjoint
        (the same pose parameter of every view): 2·(2·n_int + 12) evaluations."""
        J = np.zeros((len(pattern), len(x)))
        for cols in groups:
            h = 1e-6 * np.maximum(1.0, np.abs(x[cols]))
            step = np.zeros_like(x)
            step[cols] = h
            diff = residuals(x + step) - residuals(x - step)
            for c, hc in zip(cols, h, strict=True):
                rows = pattern[:, c]
                J[rows, c] = diff[rows] / (2 * hc)
        return J

    if noise is not None:  # predict the uncertainty at the start, no fitting
        return _std_from_jacobian(jacobian(x0), noise, n_int, free, refine_camera)
    sol = least_squares(
        residuals, x0, jac=jacobian, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=100
    )
    dof = max(len(sol.fun) - len(sol.x), 1)
    sigma = float(np.sqrt(2 * sol.cost / dof))
    std = _std_from_jacobian(jacobian(sol.x), sigma, n_int, free, refine_camera)
    cam, proj, ext, poses = split(sol.x)
    Kc, dc = _unpack(cam, free)
    Kp, dp = _unpack(proj, free)
    return BundleResult(
        Kc,
        dc,
        Kp,
        dp,
        cv2.Rodrigues(ext[:3])[0],
        ext[3:].copy(),
        [p[:3].reshape(3, 1) for p in poses],
        [p[3:].reshape(3, 1) for p in poses],
        std,
    )


def _column_groups(n_views: int, n_int: int, refine_camera: bool) -> list[list[int]]:
    if not refine_camera:
        return [[c] for c in range(n_int + 6)]
    groups = [[c] for c in range(2 * n_int + 6)]
    first_pose = 2 * n_int + 6
    groups += [[first_pose + 6 * i + k for i in range(n_views)] for k in range(6)]
    return groups


def _sparsity(views: list[BundleView], n_int: int, refine_camera: bool) -> np.ndarray:
    """Which parameters each residual depends on (camera residuals: camera intrinsics and the
    view's pose; projector residuals: projector intrinsics, extrinsics and the view's pose)."""
    rows = sum(2 * (len(v.camera_points) + len(v.projector_points)) for v in views)
    cols = (2 * n_int + 6 + 6 * len(views)) if refine_camera else n_int + 6
    S = np.zeros((rows, cols), dtype=bool)
    r = 0
    for i, v in enumerate(views):
        nc, npj = 2 * len(v.camera_points), 2 * len(v.projector_points)
        if refine_camera:
            pose = slice(2 * n_int + 6 + 6 * i, 2 * n_int + 12 + 6 * i)
            S[r : r + nc, 0:n_int] = 1
            S[r : r + nc, pose] = 1
            S[r + nc : r + nc + npj, n_int : 2 * n_int + 6] = 1
            S[r + nc : r + nc + npj, pose] = 1
        else:
            S[r + nc : r + nc + npj, 0 : n_int + 6] = 1
        r += nc + npj
    return S
