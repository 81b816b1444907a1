"""Triangulation against OpenCV: reprojection-optimal (slscan default), midpoint, and OpenCV's
``triangulatePoints`` (linear DLT) on 1280×1024 correspondences of the default rig (no lens
distortion, which OpenCV's function does not model) with noisier rows than columns
(σ_u = 0.05 px, σ_v = 0.5 px): time and 3-D error against the exact surface.
"""

from __future__ import annotations

import cv2
import numpy as np
from harness import Row, median_time
from slscan.triangulate import default_rig
from slscan.triangulate.lens import camera_rays, project
from slscan.triangulate.triangulation import triangulate_optimal, triangulate_ray_ray


def _surface(rig) -> np.ndarray:
    rays = camera_rays(rig.camera)
    s = 500 / rays[..., 2]
    for _ in range(30):
        p = s[..., None] * rays
        s = (500 + 20 * np.sin(p[..., 0] / 30)) / rays[..., 2]
    return s[..., None] * rays


def triangulation_rows(quick: bool) -> list[Row]:
    rig = default_rig()
    truth = _surface(rig)
    uv = project(truth @ rig.R.T + rig.t, rig.projector)
    rng = np.random.default_rng(0)
    u = uv[..., 0] + rng.normal(0, 0.05, uv.shape[:2])
    v = uv[..., 1] + rng.normal(0, 0.5, uv.shape[:2])
    mask = np.ones(u.shape, bool)
    su, sv = np.full(u.shape, 0.05), np.full(u.shape, 0.5)
    P1 = rig.camera.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = rig.projector.K @ np.hstack([rig.R, rig.t[:, None]])
    H, W = u.shape
    cam_px = np.stack(np.meshgrid(np.arange(W), np.arange(H)), axis=-1).reshape(-1, 2).T

    def opencv() -> np.ndarray:
        X = cv2.triangulatePoints(
            P1, P2, cam_px.astype(np.float64), np.stack([u.ravel(), v.ravel()])
        )
        return (X[:3] / X[3]).T.reshape(H, W, 3)

    methods = {
        "slscan ray-ray, reprojection-optimal (default)": lambda: triangulate_optimal(
            rig, u, v, mask, su, sv
        )[0],
        "slscan midpoint": lambda: triangulate_ray_ray(rig, u, v, mask),
        "OpenCV triangulatePoints (DLT)": opencv,
    }
    reps = 2 if quick else 5
    rows = []
    base = "slscan ray-ray, reprojection-optimal (default)"
    for name, fn in methods.items():
        pts = fn()
        err = np.sqrt(np.nanmean(np.sum((pts - truth) ** 2, axis=-1)))
        rows.append(
            Row(
                "triangulate 1280×1024",
                name,
                median_time(fn, reps),
                reps,
                baseline=None if name == base else base,
                note=f"3-D RMS error {err:.4f} mm (σ_u 0.05 px, σ_v 0.5 px)",
            )
        )
    return rows


def run(quick: bool = False) -> list[Row]:
    return triangulation_rows(quick)
