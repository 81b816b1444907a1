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
    # The rig's numbers as scalars: read from arrays inside the loops, they were reloaded at
    # every pixel (the stores to the row arrays might alias them).
    r00, r01, r02, r10, r11, r12 = R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    c0, c1, c2 = center[0], center[1], center[2]
    k00, k01, k02, k11, k12 = K_inv[0, 0], K_inv[0, 1], K_inv[0, 2], K_inv[1, 1], K_inv[1, 2]
    for y in prange(H):
        # Passes over the row, pixels inner and without branches (every pixel is computed;
        # the invalid ones are dropped at the end), so that each vectorises: the rays into
        # planes, the targets and weights, the start, the Gauss–Newton steps, the points.
        # The rays are read once, into planes: reading them interleaved (x, y, z per pixel),
        # the start's loop ran scalar and the kernel took twice as long (25 ms at 1.3 MP).
        d0_row = np.empty(W, np.float64)
        d1_row = np.empty(W, np.float64)
        d2_row = np.empty(W, np.float64)
        for x in range(W):
            d0_row[x] = rays[y, x, 0]
            d1_row[x] = rays[y, x, 1]
            d2_row[x] = rays[y, x, 2]
        tx_row = np.empty(W, np.float64)
        ty_row = np.empty(W, np.float64)
        if has_xy:
            for x in range(W):
                tx_row[x] = xy[y, x, 0]
                ty_row[x] = xy[y, x, 1]
        else:
            for x in range(W):
                pu = np.float64(u[y, x])
                pv = np.float64(v[y, x])
                ty_row[x] = k11 * pv + k12
                tx_row[x] = k00 * pu + k01 * pv + k02
        wx_row = np.full(W, focal[0])
        wy_row = np.full(W, focal[1])
        if has_sigma:
            for x in range(W):
                qu = np.sqrt(np.float64(sigma_u[y, x]) ** 2 + floor2)
                qv = np.sqrt(np.float64(sigma_v[y, x]) ** 2 + floor2)
                wx_row[x] = wx_row[x] / (qu if np.isfinite(qu) & (qu > 0) else 1.0)
                wy_row[x] = wy_row[x] / (qv if np.isfinite(qv) & (qv > 0) else 1.0)
        ok = np.empty(W, np.bool_)
        depth = np.empty(W, np.float64)
        a0_row = np.empty(W, np.float64)
        a1_row = np.empty(W, np.float64)
        a2_row = np.empty(W, np.float64)
        for x in range(W):
            d0, d1, d2 = d0_row[x], d1_row[x], d2_row[x]
            tx, ty = tx_row[x], ty_row[x]
            # Midpoint of the common perpendicular: the start.
            p0 = r00 * tx + r10 * ty + r20  # Rᵀ (x, y, 1)
            p1 = r01 * tx + r11 * ty + r21
            p2 = r02 * tx + r12 * ty + r22
            a = d0 * d0 + d1 * d1 + d2 * d2
            b = d0 * p0 + d1 * p1 + d2 * p2
            e = p0 * p0 + p1 * p1 + p2 * p2
            dc = d0 * c0 + d1 * c1 + d2 * c2
            dp = p0 * c0 + p1 * c1 + p2 * c2
            den = a * e - b * b
            s = (dc * e - b * dp) / den
            q = (b * dc - a * dp) / den
            ok[x] = (
                mask[y, x]
                & np.isfinite(np.float64(u[y, x]))
                & np.isfinite(np.float64(v[y, x]))
                & np.isfinite(s)
                & (s > 0)
                & (not den < 1e-12 * a * e)
            )
            m0 = 0.5 * (s * d0 + c0 + q * p0)
            m1 = 0.5 * (s * d1 + c1 + q * p1)
            m2 = 0.5 * (s * d2 + c2 + q * p2)
            depth[x] = m0 * d0 + m1 * d1 + m2 * d2
            # The ray in the projector frame: P(s) = s·a + t.
            a0_row[x] = r00 * d0 + r01 * d1 + r02 * d2
            a1_row[x] = r10 * d0 + r11 * d1 + r12 * d2
            a2_row[x] = r20 * d0 + r21 * d1 + r22 * d2
        for _ in range(iterations):
            for x in range(W):
                a0, a1, a2, s = a0_row[x], a1_row[x], a2_row[x], depth[x]
                wx, wy = wx_row[x], wy_row[x]
                cx = a0 * t2 - a2 * t0
                cy = a1 * t2 - a2 * t1
                dn = a2 * s + t2
                rx = wx * ((a0 * s + t0) / dn - tx_row[x])
                ry = wy * ((a1 * s + t1) / dn - ty_row[x])
                jx = wx * cx / dn**2
                jy = wy * cy / dn**2
                depth[x] = s - (jx * rx + jy * ry) / (jx * jx + jy * jy)
        for x in range(W):
            a0, a1, a2, s = a0_row[x], a1_row[x], a2_row[x], depth[x]
            cx = a0 * t2 - a2 * t0
            cy = a1 * t2 - a2 * t1
            dn = a2 * s + t2
            sig = 1.0 / np.sqrt((wx_row[x] * cx / dn**2) ** 2 + (wy_row[x] * cy / dn**2) ** 2)
            good = ok[x] & np.isfinite(s) & (s > 0) & np.isfinite(sig)
            depth[x] = s if good else nan
            sigma_out[y, x] = sig if good else nan
        for x in range(W):
            s = depth[x]  # (NaN where not good: so is the point)
            points[y, x, 0] = s * d0_row[x]
            points[y, x, 1] = s * d1_row[x]
            points[y, x, 2] = s * d2_row[x]
    return points, sigma_out


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
optimal_points = deferring_interrupts(optimal_points)
