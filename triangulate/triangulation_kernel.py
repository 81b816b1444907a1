"""Compiled (Numba) kernel of the reprojection-optimal triangulation
(:func:`slscan.triangulate.triangulation.triangulate_optimal`): the midpoint start, the
Gauss–Newton steps along each camera ray and the uncertainty, one camera row per task, without
the gathers and two dozen N-sized temporaries of the NumPy version (which the tests hold it
equal to). Import fails cleanly where Numba is missing; the NumPy version is then used.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..compiled import deferring_interrupts


@njit(parallel=True, cache=True, error_model="numpy")
def optimal_points(
    rays, u, v, mask, sigma_u, sigma_v, has_sigma, xy, has_xy, K_inv, R, t, center,
    focal, iterations, sigma_floor,
):  # fmt: skip  # pragma: no cover - compiled
    """Points (H×W×3 float64 mm, NaN where invalid) and their σ along the camera ray (H×W).

    ``rays``: H×W×3 unit camera rays; ``u``, ``v``, ``mask``, ``sigma_u``, ``sigma_v``: the
    correspondence (σ used where ``has_sigma``); ``xy``: H×W×2 undistorted normalised
    projector coordinates where ``has_xy`` (a projector with lens distortion), else they come
    from ``K_inv`` (the projector's inverse intrinsics); ``R``, ``t``, ``center``: the rig;
    ``focal``: (fx, fy) of the projector."""
    H, W = mask.shape
    points = np.empty((H, W, 3), np.float64)
    sigma_out = np.empty((H, W), np.float64)
    nan = np.nan
    floor2 = sigma_floor * sigma_floor
    for y in prange(H):
        # Three passes over the row, each pixels inner and without branches (every pixel is
        # computed; the invalid ones are dropped at the end), so that each vectorises: the
        # start, the Gauss–Newton steps, the points. One pixel at a time, with a `continue`
        # and the steps' loop inside, ran scalar (30 divisions per pixel, one after another).
        ok = np.empty(W, np.bool_)
        depth = np.empty(W, np.float64)
        tx_row = np.empty(W, np.float64)
        ty_row = np.empty(W, np.float64)
        wx_row = np.empty(W, np.float64)
        wy_row = np.empty(W, np.float64)
        a0_row = np.empty(W, np.float64)
        a1_row = np.empty(W, np.float64)
        a2_row = np.empty(W, np.float64)
        for x in range(W):
            pu = np.float64(u[y, x])
            pv = np.float64(v[y, x])
            d0, d1, d2 = rays[y, x, 0], rays[y, x, 1], rays[y, x, 2]
            if has_xy:
                tx, ty = xy[y, x, 0], xy[y, x, 1]
            else:
                ty = K_inv[1, 1] * pv + K_inv[1, 2]
                tx = K_inv[0, 0] * pu + K_inv[0, 1] * pv + K_inv[0, 2]
            # Midpoint of the common perpendicular: the start.
            p0 = R[0, 0] * tx + R[1, 0] * ty + R[2, 0]  # Rᵀ (x, y, 1)
            p1 = R[0, 1] * tx + R[1, 1] * ty + R[2, 1]
            p2 = R[0, 2] * tx + R[1, 2] * ty + R[2, 2]
            a = d0 * d0 + d1 * d1 + d2 * d2
            b = d0 * p0 + d1 * p1 + d2 * p2
            e = p0 * p0 + p1 * p1 + p2 * p2
            dc = d0 * center[0] + d1 * center[1] + d2 * center[2]
            dp = p0 * center[0] + p1 * center[1] + p2 * center[2]
            den = a * e - b * b
            s = (dc * e - b * dp) / den
            q = (b * dc - a * dp) / den
            ok[x] = (
                mask[y, x]
                and np.isfinite(pu)
                and np.isfinite(pv)
                and np.isfinite(s)
                and s > 0
                and not den < 1e-12 * a * e
            )
            m0 = 0.5 * (s * d0 + center[0] + q * p0)
            m1 = 0.5 * (s * d1 + center[1] + q * p1)
            m2 = 0.5 * (s * d2 + center[2] + q * p2)
            depth[x] = m0 * d0 + m1 * d1 + m2 * d2
            wx, wy = focal[0], focal[1]
            if has_sigma:
                qu = np.sqrt(np.float64(sigma_u[y, x]) ** 2 + floor2)
                qv = np.sqrt(np.float64(sigma_v[y, x]) ** 2 + floor2)
                wx = wx / (qu if np.isfinite(qu) and qu > 0 else 1.0)
                wy = wy / (qv if np.isfinite(qv) and qv > 0 else 1.0)
            tx_row[x], ty_row[x], wx_row[x], wy_row[x] = tx, ty, wx, wy
            # The ray in the projector frame: P(s) = s·a + t.
            a0_row[x] = R[0, 0] * d0 + R[0, 1] * d1 + R[0, 2] * d2
            a1_row[x] = R[1, 0] * d0 + R[1, 1] * d1 + R[1, 2] * d2
            a2_row[x] = R[2, 0] * d0 + R[2, 1] * d1 + R[2, 2] * d2
        for _ in range(iterations):
            for x in range(W):
                a0, a1, a2, s = a0_row[x], a1_row[x], a2_row[x], depth[x]
                wx, wy = wx_row[x], wy_row[x]
                cx = a0 * t[2] - a2 * t[0]
                cy = a1 * t[2] - a2 * t[1]
                dn = a2 * s + t[2]
                rx = wx * ((a0 * s + t[0]) / dn - tx_row[x])
                ry = wy * ((a1 * s + t[1]) / dn - ty_row[x])
                jx = wx * cx / dn**2
                jy = wy * cy / dn**2
                depth[x] = s - (jx * rx + jy * ry) / (jx * jx + jy * jy)
        for x in range(W):
            a0, a1, a2, s = a0_row[x], a1_row[x], a2_row[x], depth[x]
            cx = a0 * t[2] - a2 * t[0]
            cy = a1 * t[2] - a2 * t[1]
            dn = a2 * s + t[2]
            sig = 1.0 / np.sqrt((wx_row[x] * cx / dn**2) ** 2 + (wy_row[x] * cy / dn**2) ** 2)
            good = ok[x] and np.isfinite(s) and s > 0 and np.isfinite(sig)
            points[y, x, 0] = s * rays[y, x, 0] if good else nan
            points[y, x, 1] = s * rays[y, x, 1] if good else nan
            points[y, x, 2] = s * rays[y, x, 2] if good else nan
            sigma_out[y, x] = sig if good else nan
    return points, sigma_out


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
optimal_points = deferring_interrupts(optimal_points)
